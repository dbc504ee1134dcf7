"""Estimator stage: ground-truth passthrough from the simulator's ODOMETRY (the default).

Produces the cascade's measurement vector: NED position [m], NED velocity [m/s], Euler angles
(ZYX) [rad] from the attitude quaternion, body rates [rad/s].
"""
from __future__ import annotations

import math

import numpy as np


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi


class GroundTruthEstimator:
    def __init__(self):
        self.measurement: np.ndarray | None = None

    def on_odometry(self, msg) -> np.ndarray:
        q = msg.q
        phi, theta, psi = quaternion_to_euler(q[0], q[1], q[2], q[3])
        self.measurement = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, phi, theta, psi,
                                     msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        return self.measurement
