"""Frame conversions used by slot-companion.

Frames (see README, "Frames"):
- ``W``  world, ENU-like: x east, y north, z up (the paper's world frame, gravity -g e3).
- ``NED`` MAVLink local frame: x north, y east, z down.
- ``B``  body FLU: x forward, y left, z up.  ``FRD``: MAVLink body, x forward, y right, z down.
- ``C``  paper camera frame: optical axis +x, y left, z up (equals B at zero gimbal angles).
- ``CV`` OpenCV camera frame: x right, y down, optical axis +z.

Gimbal joints are listed from the body outward; joint i rotates about its own axis (``tilt``:
+y, ``pan``: +z) of the frame before it, so ``R_C^b = R_1(theta_1) R_2(theta_2) ...``. A
positive tilt turns the optical axis down, a positive pan turns it left (right hand about FLU).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .rotations import quat_to_rot, rot_to_quat, rot_y, rot_z

#: ENU <-> NED (self-inverse): (x, y, z) -> (y, x, -z).
T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU <-> FRD (self-inverse): (x, y, z) -> (x, -y, -z).
T_FRD_FLU = np.diag([1.0, -1.0, -1.0])
#: Paper camera frame -> OpenCV camera frame: p_cv = R_CV_C @ p_c.
R_CV_C = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

GIMBAL_AXES = ("tilt", "pan")


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Vector (position, velocity, ...) from ENU to NED; works on (..., 3) arrays."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the map is its own inverse


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vector (rates, forces) from FLU to FRD; works on (..., 3) arrays."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd  # the map is its own inverse


def rot_enu_flu_to_ned_frd(R_w_b: np.ndarray) -> np.ndarray:
    """Attitude matrix R_W^B (ENU <- FLU) to MAVLink's R_NED^FRD."""
    return T_NED_ENU @ np.asarray(R_w_b, dtype=float) @ T_FRD_FLU


rot_ned_frd_to_enu_flu = rot_enu_flu_to_ned_frd  # both factors are self-inverse


def quat_enu_flu_to_ned_frd(q_w_b: np.ndarray) -> np.ndarray:
    """Attitude quaternion (w, x, y, z) from ENU/FLU to NED/FRD (as SET_ATTITUDE_TARGET.q)."""
    return rot_to_quat(rot_enu_flu_to_ned_frd(quat_to_rot(q_w_b)))


quat_ned_frd_to_enu_flu = quat_enu_flu_to_ned_frd


def cam_to_cv(p_c: np.ndarray) -> np.ndarray:
    """Points (..., 3) from the paper camera frame to the OpenCV camera frame."""
    return np.asarray(p_c, dtype=float) @ R_CV_C.T


def cv_to_cam(p_cv: np.ndarray) -> np.ndarray:
    """Points (..., 3) from the OpenCV camera frame to the paper camera frame."""
    return np.asarray(p_cv, dtype=float) @ R_CV_C


def gimbal_rotation(theta_rad: Sequence[float], axes: Sequence[str]) -> np.ndarray:
    """R_C^b: camera-to-body rotation for joint angles ``theta_rad`` about ``axes``."""
    if len(theta_rad) != len(axes):
        raise ValueError(f"{len(theta_rad)} gimbal angles for {len(axes)} joints")
    R = np.eye(3)
    for angle, axis in zip(theta_rad, axes, strict=True):
        if axis == "tilt":
            R = R @ rot_y(angle)
        elif axis == "pan":
            R = R @ rot_z(angle)
        else:
            raise ValueError(f"unknown gimbal axis {axis!r}; expected one of {GIMBAL_AXES}")
    return R


def view_vector(R_w_b: np.ndarray, theta_rad: Sequence[float], axes: Sequence[str]) -> np.ndarray:
    """Camera view direction in the world, c = R_W^b R_C^b(theta) e1, eq. (2)."""
    return np.asarray(R_w_b, dtype=float) @ gimbal_rotation(theta_rad, axes)[:, 0]


def look_at_w_c(p_c_w: np.ndarray, p_t_w: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation R_w_c of a paper camera (optical axis +x, z up-ish) at ``p_c_w`` (m, world)
    looking at ``p_t_w`` (m, world); the camera's y axis is horizontal (no roll about the optical axis)."""
    c = p_t_w - p_c_w
    c = c / max(np.linalg.norm(c), 1e-9)
    y = np.cross([0.0, 0.0, 1.0], c)
    if np.linalg.norm(y) < 1e-6:
        y = np.array([0.0, 1.0, 0.0])
    y = y / np.linalg.norm(y)
    return np.column_stack([c, y, np.cross(c, y)])
