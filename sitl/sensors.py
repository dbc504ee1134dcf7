"""Sensor models: IMU (gyro, accelerometer), barometer, sonar. Optional seeded noise and bias.

All outputs are for the state at the frame time; noise is white Gaussian (std given per sensor)
and bias a constant drawn once from N(0, bias_std) with the same seeded generator, so a given seed
always yields the same sensor stream.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .vehicle_params import GRAVITY_M_S2

SEA_LEVEL_PA = 101325.0
SONAR_MIN_RANGE_M = 0.44      # the Rolling Spider's ultrasonic sensor
SONAR_MAX_RANGE_M = 4.0


@dataclass(frozen=True)
class SensorNoise:
    gyro_std_rad_s: float = 0.0
    gyro_bias_std_rad_s: float = 0.0
    accel_std_m_s2: float = 0.0
    accel_bias_std_m_s2: float = 0.0
    baro_std_m: float = 0.0
    sonar_std_m: float = 0.0


@dataclass(frozen=True)
class SensorFrame:
    gyro_rad_s: tuple             # body rates measured, FRD [rad/s]
    accel_m_s2: tuple             # specific force, FRD [m/s^2] (reads -g on z at rest)
    pressure_hpa: float
    baro_alt_m: float
    sonar_m: float | None         # None when out of range (below 0.44 m or above 4 m)


class Sensors:
    def __init__(self, noise: SensorNoise = SensorNoise(), seed: int = 0):
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.gyro_bias = (self.rng.normal(0.0, 1.0, 3) * noise.gyro_bias_std_rad_s).tolist()
        self.accel_bias = (self.rng.normal(0.0, 1.0, 3) * noise.accel_bias_std_m_s2).tolist()

    def _noise(self, std: float) -> float:
        return float(self.rng.normal(0.0, std)) if std > 0.0 else 0.0

    def sample(self, state: np.ndarray, accel_ned_m_s2: np.ndarray) -> SensorFrame:
        """Sensor frame for state x (rigid_body layout) and its NED acceleration (plain floats: hot path)."""
        n = self.noise
        phi, theta, psi = state[6], state[7], state[8]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        ax, ay, az = accel_ned_m_s2[0], accel_ned_m_s2[1], accel_ned_m_s2[2] - GRAVITY_M_S2
        # specific force in FRD = R_e^T (a - g e_z), R_e of eq. 2
        fx = ct * cp * ax + ct * sp * ay - st * az
        fy = (cp * st * sf - cf * sp) * ax + (cf * cp + st * sf * sp) * ay + ct * sf * az
        fz = (sf * sp + cf * cp * st) * ax + (cf * st * sp - cp * sf) * ay + ct * cf * az
        gyro = (state[9] + self.gyro_bias[0], state[10] + self.gyro_bias[1], state[11] + self.gyro_bias[2])
        accel = (fx + self.accel_bias[0], fy + self.accel_bias[1], fz + self.accel_bias[2])
        if n.gyro_std_rad_s > 0:
            gyro = tuple(np.add(gyro, self.rng.normal(0.0, n.gyro_std_rad_s, 3)))
        if n.accel_std_m_s2 > 0:
            accel = tuple(np.add(accel, self.rng.normal(0.0, n.accel_std_m_s2, 3)))
        alt = -state[2] + self._noise(n.baro_std_m)
        pressure_pa = SEA_LEVEL_PA * (1.0 - 2.25577e-5 * alt) ** 5.25588
        tilt = cf * ct
        sonar = -state[2] / tilt if tilt > 0.5 else math.inf
        sonar += self._noise(n.sonar_std_m)
        sonar_m = sonar if SONAR_MIN_RANGE_M <= sonar <= SONAR_MAX_RANGE_M else None
        return SensorFrame(gyro, accel, pressure_pa / 100.0, alt, sonar_m)
