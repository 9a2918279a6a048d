"""External-vision messages for the autopilot: ODOMETRY (331) and VISION_POSITION_ESTIMATE (102).

PX4's EKF2 fuses either as its external-vision input. Our pose is world ENU / body FLU; MAVLink
wants local NED / body FRD:

- position: p_ned = T_NED_ENU p_enu; covariance T Sigma T^T.
- attitude: q = quaternion of R_NED^FRD = T_NED_ENU R_W^B T_FRD_FLU (FRD -> NED), w first.
- velocity (ODOMETRY, ``child_frame_id = MAV_FRAME_BODY_FRD``): v_frd = R_NED^FRD^T v_ned.
- attitude covariance: our rotation uncertainty is small angles about the world (ENU) axes,
  R = exp(dtheta) R_hat. It maps to NED as -T dtheta (a pseudo-vector under the reflection T),
  to body FRD angles as R_NED^FRD^T (.), and to ZYX Euler angle errors (roll, pitch, yaw, what
  MAVLink's covariances are over) through W^-1, W being the Euler-rate matrix.
- covariances are sent as the row-major upper triangle (21 values) of the 6x6 matrix over
  (x, y, z, roll, pitch, yaw); unknown velocity is NaN in the first element, as MAVLink says.

``reset_counter`` must change whenever the estimate jumps (a VO reset), so the EKF re-aligns.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ..geometry import T_FRD_FLU, T_NED_ENU, rot_to_euler, rot_to_quat

_IU = np.triu_indices(6)
_MAX_PITCH_RAD = np.deg2rad(89.0)


def upper_triangle(cov: np.ndarray) -> list[float]:
    """Row-major upper triangle (21 values) of a symmetric 6x6 matrix."""
    c = np.asarray(cov, float)
    return [float(v) for v in (0.5 * (c + c.T))[_IU]]


def from_upper_triangle(tri: Sequence[float]) -> np.ndarray:
    """Symmetric 6x6 matrix from its row-major upper triangle (21 values)."""
    m = np.zeros((6, 6))
    m[_IU] = np.asarray(tri, float)
    return m + np.triu(m, 1).T


def _euler_rate_matrix(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """W with omega_body = W (roll_dot, pitch_dot, yaw_dot) for ZYX Euler angles."""
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    return np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])


def pose_to_ned_frd(
    p_w_m: np.ndarray, R_w_b: np.ndarray, cov_6: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(p_ned_m, R_ned_frd, euler_rpy_rad, cov over (x, y, z, roll, pitch, yaw) in NED/FRD)."""
    p_ned = T_NED_ENU @ np.asarray(p_w_m, float)
    R_nf = T_NED_ENU @ np.asarray(R_w_b, float) @ T_FRD_FLU
    rpy = rot_to_euler(R_nf)
    pitch = float(np.clip(rpy[1], -_MAX_PITCH_RAD, _MAX_PITCH_RAD))  # keep W invertible near gimbal lock
    J = np.zeros((6, 6))
    J[:3, :3] = T_NED_ENU
    J[3:, 3:] = np.linalg.solve(_euler_rate_matrix(rpy[0], pitch), R_nf.T @ (-T_NED_ENU))
    return p_ned, R_nf, rpy, J @ np.asarray(cov_6, float) @ J.T


def odometry_message(
    time_usec: int,
    p_w_m: np.ndarray,
    R_w_b: np.ndarray,
    cov_6: np.ndarray,
    v_w_m_s: np.ndarray | None = None,
    cov_v: np.ndarray | None = None,
    reset_counter: int = 0,
    quality_pct: int = 100,
) -> mavlink2.MAVLink_odometry_message:
    """ODOMETRY: pose in MAV_FRAME_LOCAL_NED, velocity in MAV_FRAME_BODY_FRD (NaN if unknown).

    ``cov_6``: [position m, world rotation rad] covariance in ENU; ``cov_v``: 3x3 world (ENU)
    velocity covariance. Angular rates are not estimated by VO and are sent as NaN.
    """
    _check_finite(p_w_m, R_w_b, cov_6)
    p_ned, R_nf, _, cov = pose_to_ned_frd(p_w_m, R_w_b, cov_6)
    vel_cov = [float("nan")] + [0.0] * 20
    v_frd = np.full(3, np.nan)
    if v_w_m_s is not None and np.all(np.isfinite(v_w_m_s)):
        v_frd = R_nf.T @ (T_NED_ENU @ np.asarray(v_w_m_s, float))
        if cov_v is not None and np.all(np.isfinite(cov_v)):
            Rv = R_nf.T @ T_NED_ENU
            cv = np.full((6, 6), 0.0)
            cv[:3, :3] = Rv @ np.asarray(cov_v, float) @ Rv.T
            cv[3:, 3:] = np.diag([np.nan] * 3)  # angular rates unknown
            vel_cov = upper_triangle(cv)
    return mavlink2.MAVLink_odometry_message(
        int(time_usec), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
        float(p_ned[0]), float(p_ned[1]), float(p_ned[2]), [float(v) for v in rot_to_quat(R_nf)],
        float(v_frd[0]), float(v_frd[1]), float(v_frd[2]), float("nan"), float("nan"), float("nan"),
        upper_triangle(cov), vel_cov, int(reset_counter) & 0xFF, mavlink2.MAV_ESTIMATOR_TYPE_VIO,
        int(np.clip(quality_pct, 0, 100)),
    )  # fmt: skip


def vision_position_estimate_message(
    time_usec: int, p_w_m: np.ndarray, R_w_b: np.ndarray, cov_6: np.ndarray, reset_counter: int = 0
) -> mavlink2.MAVLink_vision_position_estimate_message:
    """VISION_POSITION_ESTIMATE: NED position, ZYX Euler angles of R_NED^FRD, 21-value covariance."""
    _check_finite(p_w_m, R_w_b, cov_6)
    p_ned, _, rpy, cov = pose_to_ned_frd(p_w_m, R_w_b, cov_6)
    return mavlink2.MAVLink_vision_position_estimate_message(
        int(time_usec), float(p_ned[0]), float(p_ned[1]), float(p_ned[2]),
        float(rpy[0]), float(rpy[1]), float(rpy[2]), upper_triangle(cov), int(reset_counter) & 0xFF,
    )  # fmt: skip


def vo_messages(vo, time_usec: int, gimbal_theta_rad: Sequence[float], axes: Sequence[str]) -> tuple:
    """(ODOMETRY, VISION_POSITION_ESTIMATE) of a VO estimate taken at gimbal angles ``gimbal_theta_rad``.

    Returns () when the estimate is lost: a held position must not be fed to the EKF as vision.
    """
    if vo.lost:
        return ()
    R_w_b = vo.R_w_b(gimbal_theta_rad, axes)
    return (
        odometry_message(time_usec, vo.p_w_m, R_w_b, vo.cov_6, vo.v_w_m_s, vo.cov_v, vo.reset_counter, vo.quality_pct),
        vision_position_estimate_message(time_usec, vo.p_w_m, R_w_b, vo.cov_6, vo.reset_counter),
    )


def _check_finite(*arrays: np.ndarray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(np.asarray(a, float))):
            raise ValueError("vision pose, attitude and covariance must be finite")
