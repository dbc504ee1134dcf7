"""Sensor models: IMU (gyro, accelerometer), barometer, sonar. Optional seeded noise and bias.

All outputs are for the state at the frame time; noise is white Gaussian (std given per sensor)
and bias a constant drawn once from N(0, bias_std) with the same seeded generator, so a given seed
always yields the same sensor stream.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .rigid_body import rotation_body_to_ned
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
    gyro_rad_s: np.ndarray        # body rates measured, FRD
    accel_m_s2: np.ndarray        # specific force, FRD (reads -g on z at rest)
    pressure_hpa: float
    baro_alt_m: float
    sonar_m: float | None         # None when out of range (below 0.44 m or above 4 m)


class Sensors:
    def __init__(self, noise: SensorNoise = SensorNoise(), seed: int = 0):
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.gyro_bias = self.rng.normal(0.0, 1.0, 3) * noise.gyro_bias_std_rad_s
        self.accel_bias = self.rng.normal(0.0, 1.0, 3) * noise.accel_bias_std_m_s2

    def _noise(self, std: float, n: int | None = None):
        if std <= 0.0:
            return np.zeros(n) if n else 0.0
        return self.rng.normal(0.0, std, n) if n else float(self.rng.normal(0.0, std))

    def sample(self, state: np.ndarray, accel_ned_m_s2: np.ndarray) -> SensorFrame:
        """Sensor frame for state x (rigid_body layout) and its NED acceleration."""
        n = self.noise
        r = rotation_body_to_ned(state[6], state[7], state[8])
        specific_force = r.T @ (accel_ned_m_s2 - np.array([0.0, 0.0, GRAVITY_M_S2]))
        gyro = state[9:12] + self.gyro_bias + self._noise(n.gyro_std_rad_s, 3)
        accel = specific_force + self.accel_bias + self._noise(n.accel_std_m_s2, 3)
        alt = -state[2] + self._noise(n.baro_std_m)
        pressure_pa = SEA_LEVEL_PA * (1.0 - 2.25577e-5 * alt) ** 5.25588
        tilt = math.cos(state[6]) * math.cos(state[7])
        sonar = -state[2] / tilt if tilt > 0.5 else math.inf
        sonar += self._noise(n.sonar_std_m)
        sonar_m = sonar if SONAR_MIN_RANGE_M <= sonar <= SONAR_MAX_RANGE_M else None
        return SensorFrame(gyro, accel, pressure_pa / 100.0, alt, sonar_m)
