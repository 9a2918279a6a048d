"""Seeded noisy IMU (body FLU): gyro = omega_b + b_g + n_g, accel = R_wb^T (a_w + g e3) + b_a + n_a.

White noise std per sample = density * sqrt(rate); biases follow a random walk, advanced exactly over
the time since the previous reading (std walk * sqrt(elapsed)), so readings may be taken at any rate.
Randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.airframe import ImuSpec

GYRO_RANGE_RAD_S = math.radians(2000.0)  # rad/s, a BMI088-class gyro's range
ACCEL_RANGE_M_S2 = 16.0 * 9.80665  # m/s^2, its accelerometer's (16 g)


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading, body FLU."""

    t_s: float
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray  # specific force (reads +g on body z at rest, level)


class Imu:
    def __init__(self, spec: ImuSpec, rng: np.random.Generator, gravity_m_s2: float = 9.81) -> None:
        self.spec = spec
        self.rng = rng
        self.g = float(gravity_m_s2)
        self.gyro_bias_rad_s = np.zeros(3)
        self.accel_bias_m_s2 = np.zeros(3)
        self._t_last = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.spec.rate_hz

    def sample(self, t_s: float, R_wb: np.ndarray, accel_w_m_s2: np.ndarray, omega_b_rad_s: np.ndarray) -> ImuSample:
        """Reading at ``t_s`` for the true attitude, world acceleration and body rates; advances the biases."""
        s = self.spec
        rt = np.sqrt(s.rate_hz)
        dt = max(float(t_s) - self._t_last, 0.0)
        self._t_last = max(float(t_s), self._t_last)
        n = self.rng.standard_normal((4, 3))
        self.gyro_bias_rad_s = self.gyro_bias_rad_s + s.gyro_bias_walk_rad_s2_rthz * np.sqrt(dt) * n[0]
        self.accel_bias_m_s2 = self.accel_bias_m_s2 + s.accel_bias_walk_m_s3_rthz * np.sqrt(dt) * n[1]
        f_b = np.asarray(R_wb).T @ (np.asarray(accel_w_m_s2, dtype=float) + np.array([0.0, 0.0, self.g]))
        gyro = np.asarray(omega_b_rad_s, dtype=float) + self.gyro_bias_rad_s
        gyro = gyro + s.gyro_noise_density_rad_s_rthz * rt * n[2]
        accel = f_b + self.accel_bias_m_s2 + s.accel_noise_density_m_s2_rthz * rt * n[3]
        # a real sensor saturates at its range (the contact model's touchdown impulses read 40 g here)
        gyro = np.clip(gyro, -GYRO_RANGE_RAD_S, GYRO_RANGE_RAD_S)
        accel = np.clip(accel, -ACCEL_RANGE_M_S2, ACCEL_RANGE_M_S2)
        return ImuSample(float(t_s), gyro, accel)
