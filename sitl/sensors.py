"""Sensor models: IMU (gyro, accelerometer), barometer, sonar. Optional seeded noise and bias.

All outputs are for the state at the frame time; noise is white Gaussian (std given per sensor)
and bias a constant drawn once from N(0, bias_std) with the same seeded generator, so a given seed
always yields the same sensor stream.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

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


# The sensor vector (spider_link.hil_codec packs it into HIL_SENSOR / DISTANCE_SENSOR):
# gyro [rad/s] x3, accelerometer [m/s^2] x3, pressure [hPa], baro altitude [m], sonar [m] (NaN: out of range)
SENSOR_LEN = 9


@njit(cache=True)
def sensor_values(state, accel_ned_m_s2, bias, noise, out):
    """The sensor vector for state x (rigid_body layout) and its NED acceleration, into out.

    bias = (gyro x3, accel x3), noise = (gyro x3, accel x3, baro, sonar): additive, drawn by the caller.
    """
    phi, theta, psi = state[6], state[7], state[8]
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    ax, ay, az = accel_ned_m_s2[0], accel_ned_m_s2[1], accel_ned_m_s2[2] - GRAVITY_M_S2
    # specific force in FRD = R_e^T (a - g e_z), R_e of eq. 2
    out[3] = ct * cp * ax + ct * sp * ay - st * az + bias[3] + noise[3]
    out[4] = (cp * st * sf - cf * sp) * ax + (cf * cp + st * sf * sp) * ay + ct * sf * az + bias[4] + noise[4]
    out[5] = (sf * sp + cf * cp * st) * ax + (cf * st * sp - cp * sf) * ay + ct * cf * az + bias[5] + noise[5]
    for k in range(3):
        out[k] = state[9 + k] + bias[k] + noise[k]
    alt = -state[2] + noise[6]
    out[6] = SEA_LEVEL_PA * (1.0 - 2.25577e-5 * alt) ** 5.25588 / 100.0
    out[7] = alt
    tilt = cf * ct
    sonar = (-state[2] / tilt if tilt > 0.5 else math.inf) + noise[7]
    out[8] = sonar if SONAR_MIN_RANGE_M <= sonar <= SONAR_MAX_RANGE_M else math.nan


class Sensors:
    def __init__(self, noise: SensorNoise = SensorNoise(), seed: int = 0):
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.bias = np.concatenate([self.rng.normal(0.0, 1.0, 3) * noise.gyro_bias_std_rad_s,
                                    self.rng.normal(0.0, 1.0, 3) * noise.accel_bias_std_m_s2])
        self._std = np.array([noise.gyro_std_rad_s] * 3 + [noise.accel_std_m_s2] * 3 +
                             [noise.baro_std_m, noise.sonar_std_m])
        self._noisy = bool(np.any(self._std > 0.0))
        self._draw = np.zeros(8)

    def sample_into(self, state: np.ndarray, accel_ned_m_s2: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The sensor vector (layout above) for state x and its NED acceleration, into out (hot path)."""
        if self._noisy:
            self._draw = self.rng.normal(0.0, 1.0, 8) * self._std
        sensor_values(state, accel_ned_m_s2, self.bias, self._draw, out)
        return out

    def sample(self, state: np.ndarray, accel_ned_m_s2: np.ndarray) -> SensorFrame:
        v = self.sample_into(state, accel_ned_m_s2, np.empty(SENSOR_LEN)).tolist()
        return SensorFrame(tuple(v[0:3]), tuple(v[3:6]), v[6], v[7], None if math.isnan(v[8]) else v[8])
