"""Estimator stage: ground-truth passthrough from the simulator's ODOMETRY (the default).

Produces the cascade's measurement vector: NED position [m], NED velocity [m/s], Euler angles
(ZYX) [rad] from the attitude quaternion, body rates [rad/s].
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from spider_link.hil_codec import O_POS, O_Q, O_RATES, O_VEL, ODOMETRY_VEC_LEN

MEASUREMENT_LEN = 12


@njit(cache=True)
def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z), body -> NED, to ZYX Euler angles (phi, theta, psi) [rad]."""
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi


@njit(cache=True)
def measurement_from_odometry(odometry: np.ndarray) -> np.ndarray:
    """The measurement vector from an odometry vector (spider_link.hil_codec O_* layout)."""
    m = np.empty(MEASUREMENT_LEN)
    for k in range(3):
        m[k] = odometry[O_POS + k]
        m[3 + k] = odometry[O_VEL + k]
        m[9 + k] = odometry[O_RATES + k]
    m[6], m[7], m[8] = quaternion_to_euler(odometry[O_Q], odometry[O_Q + 1], odometry[O_Q + 2], odometry[O_Q + 3])
    return m


def odometry_vector(msg) -> np.ndarray:
    """The odometry vector of a decoded ODOMETRY message (the general parser's path)."""
    v = np.full(ODOMETRY_VEC_LEN, np.nan)
    v[O_POS:O_POS + 3] = (msg.x, msg.y, msg.z)
    v[O_Q:O_Q + 4] = msg.q
    v[O_VEL:O_VEL + 3] = (msg.vx, msg.vy, msg.vz)
    v[O_RATES:O_RATES + 3] = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
    return v


class GroundTruthEstimator:
    def __init__(self):
        self.measurement: np.ndarray | None = None

    def on_odometry_vector(self, odometry: np.ndarray) -> np.ndarray:
        self.measurement = measurement_from_odometry(odometry)
        return self.measurement

    def on_odometry(self, msg) -> np.ndarray:
        return self.on_odometry_vector(odometry_vector(msg))
