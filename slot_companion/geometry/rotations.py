"""Rotations: quaternions (w, x, y, z), rotation matrices, ZYX Euler angles, skew matrices.

Conventions: a quaternion ``q_ab`` (or matrix ``R_ab``) maps vectors expressed in frame b into
frame a: ``v_a = R_ab @ v_b``. Hamilton product, scalar first. Euler angles are intrinsic
Z-Y-X (yaw, pitch, roll): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, angles in rad.
All functions are pure numpy and accept a single value (shape (4,), (3, 3), (3,)).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v]_x`` with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation about +x by ``angle_rad`` (right hand)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about +y by ``angle_rad`` (right hand)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation about +z by ``angle_rad`` (right hand)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part; raises ValueError for a zero or non-finite q."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < _EPS:
        raise ValueError(f"cannot normalize quaternion {q}")
    q = q / n
    return -q if q[0] < 0.0 else q


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse for a unit quaternion)."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array([w, -x, -y, -z])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b first, then a)."""
    aw, ax, ay, az = np.asarray(a, dtype=float)
    bw, bx, by, bz = np.asarray(b, dtype=float)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Quaternion of a rotation by ``angle_rad`` about ``axis`` (normalized here)."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if n < _EPS:
        return np.array([1.0, 0.0, 0.0, 0.0])
    half = 0.5 * angle_rad
    return np.concatenate([[np.cos(half)], np.sin(half) * axis / n])


def quat_turned_by_body_rate(q: np.ndarray, omega_b_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
    """``q`` (body to world) turned for ``dt_s`` (s, either sign) at the constant body rate ``omega_b_rad_s``."""
    w = np.asarray(omega_b_rad_s, dtype=float)
    rate = float(np.linalg.norm(w))
    if dt_s == 0.0 or rate == 0.0:
        return np.asarray(q, dtype=float)
    return quat_normalize(quat_mul(q, quat_from_axis_angle(w / rate, rate * dt_s)))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector ``v`` by unit quaternion ``q`` (``R(q) @ v``)."""
    return quat_to_rot(q) @ np.asarray(v, dtype=float)


def euler_to_rot(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles to rotation matrix ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def rot_to_euler(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to ZYX Euler angles [roll, pitch, yaw] in rad; pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles to unit quaternion (w >= 0)."""
    return rot_to_quat(euler_to_rot(roll_rad, pitch_rad, yaw_rad))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Unit quaternion to ZYX Euler angles [roll, pitch, yaw] in rad."""
    return rot_to_euler(quat_to_rot(q))


def rotation_angle(R: np.ndarray) -> float:
    """Angle in rad of the rotation R, in [0, pi]."""
    c = 0.5 * (np.trace(np.asarray(R, dtype=float)) - 1.0)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def is_rotation(R: np.ndarray, tol: float = 1e-9) -> bool:
    """True when R is orthonormal with determinant +1 within ``tol``."""
    R = np.asarray(R, dtype=float)
    return bool(
        R.shape == (3, 3)
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
    )
