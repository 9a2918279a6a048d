"""Gimbal joints (n_g = 1 tilt, or 2) with angle and rate limits and a second-order response, and the
camera pose of eq. (2).

Joints are listed from the body outward: R_C^b(theta) = R_1(theta_1) R_2(theta_2), with ``tilt`` a
rotation about +y (positive turns the optical axis +x down) and ``pan`` about +z (positive left).
The camera frame C (optical axis +x, y left, z up) equals the body frame at zero angles;
R_w_c = R_w_b R_b_c(theta) and the camera position is the body position (eq. (2)).

Response per joint, in the linear range a second-order system with natural frequency omega_n and
damping zeta:
  angle target:  omega_ref = omega_n / (2 zeta) (theta_t - theta), limited to the joint rate limit and to
                 sqrt(2 BRAKE_FRACTION a_max |theta_t - theta|), so that the joint brakes in time without
                 overshoot (a margin of 30 % of the acceleration limit for the rate loop's lag);
  rate target:   omega_ref = rate target (limited);
  then alpha = 2 zeta omega_n (omega_ref - omega), limited to +-accel_max; the angle stays in its limits.
Pure; clocked by the caller through ``step(dt_s)``.
"""

from __future__ import annotations

import math

import numpy as np

from sitl.airframe import GimbalSpec

BRAKE_FRACTION = 0.7  # fraction of the acceleration limit the braking profile plans with


def axis_rotation(axis: str, angle_rad: float) -> np.ndarray:
    """R_y(angle) for ``tilt``, R_z(angle) for ``pan``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    if axis == "tilt":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    if axis == "pan":
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    raise ValueError(f"unknown gimbal axis {axis!r}")


def camera_rotation_body(theta_rad, axes) -> np.ndarray:
    """R_b_c(theta): camera-to-body rotation, joints from the body outward."""
    R = np.eye(3)
    for angle, axis in zip(theta_rad, axes, strict=True):
        R = R @ axis_rotation(axis, float(angle))
    return R


class Gimbal:
    """State (angles, rates) of the gimbal joints and their targets."""

    def __init__(self, spec: GimbalSpec, theta0_rad=None) -> None:
        self.spec = spec
        n = spec.n_g
        self.lo = np.array([j.min_rad for j in spec.joints])
        self.hi = np.array([j.max_rad for j in spec.joints])
        self.rate_max = np.array([j.rate_max_rad_s for j in spec.joints])
        self.accel_max = np.array([j.accel_max_rad_s2 for j in spec.joints])
        th = np.zeros(n) if theta0_rad is None else np.asarray(theta0_rad, dtype=float).reshape(n)
        self.theta_rad = np.clip(th, self.lo, self.hi)
        self.rate_rad_s = np.zeros(n)
        self.angle_target_rad = self.theta_rad.copy()
        self.rate_target_rad_s = np.zeros(n)
        self.rate_mode = np.zeros(n, dtype=bool)  # per joint: following a rate target instead of an angle

    @property
    def axes(self) -> tuple[str, ...]:
        return self.spec.axes

    def joint_index(self, axis: str) -> int | None:
        return self.axes.index(axis) if axis in self.axes else None

    def set_angle_target(self, theta_rad) -> None:
        """Angle targets (rad) per joint; NaN leaves a joint's target as it is. Clipped to the limits."""
        t = np.asarray(theta_rad, dtype=float).reshape(self.spec.n_g)
        ok = np.isfinite(t)
        self.angle_target_rad[ok] = np.clip(t[ok], self.lo[ok], self.hi[ok])
        self.rate_mode[ok] = False

    def set_rate_target(self, rate_rad_s) -> None:
        """Rate targets (rad/s) per joint; NaN leaves a joint as it is. Clipped to the rate limits."""
        r = np.asarray(rate_rad_s, dtype=float).reshape(self.spec.n_g)
        ok = np.isfinite(r)
        self.rate_target_rad_s[ok] = np.clip(r[ok], -self.rate_max[ok], self.rate_max[ok])
        self.rate_mode[ok] = True

    def step(self, dt_s: float) -> None:
        wn, zeta = self.spec.natural_freq_rad_s, self.spec.damping_ratio
        for i in range(self.spec.n_g):  # scalar loop: n_g <= 2, faster than numpy on tiny arrays
            th, w = float(self.theta_rad[i]), float(self.rate_rad_s[i])
            lo, hi, wmax, amax = self.lo[i], self.hi[i], self.rate_max[i], self.accel_max[i]
            if self.rate_mode[i]:
                ref = float(self.rate_target_rad_s[i])
            else:
                err = float(self.angle_target_rad[i]) - th
                lim = min(wmax, math.sqrt(2.0 * BRAKE_FRACTION * amax * abs(err)))
                ref = min(max(wn / (2.0 * zeta) * err, -lim), lim)
            alpha = min(max(2.0 * zeta * wn * (ref - w), -amax), amax)
            w = min(max(w + alpha * dt_s, -wmax), wmax)
            th += w * dt_s
            if th <= lo or th >= hi:
                th, w = min(max(th, lo), hi), 0.0
            self.theta_rad[i], self.rate_rad_s[i] = th, w

    def R_b_c(self) -> np.ndarray:
        """Camera-to-body rotation R_C^b(theta) of eq. (2)."""
        return camera_rotation_body(self.theta_rad, self.axes)

    def R_w_c(self, R_w_b: np.ndarray) -> np.ndarray:
        """Camera-to-world rotation R_C^W = R_b^W R_C^b(theta) of eq. (2)."""
        return np.asarray(R_w_b, dtype=float) @ self.R_b_c()
