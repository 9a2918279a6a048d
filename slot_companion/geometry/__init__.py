"""Rotations, quaternions (w, x, y, z) and the frame conversions of slot-companion."""

from .frames import (
    GIMBAL_AXES,
    R_CV_C,
    T_FRD_FLU,
    T_NED_ENU,
    cam_to_cv,
    cv_to_cam,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    gimbal_rotation,
    look_at_w_c,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    rot_enu_flu_to_ned_frd,
    rot_ned_frd_to_enu_flu,
    view_vector,
)
from .rotations import (
    euler_to_quat,
    euler_to_rot,
    is_rotation,
    quat_conj,
    quat_from_axis_angle,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_euler,
    quat_to_rot,
    rot_to_euler,
    rot_to_quat,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle,
    skew,
)

__all__ = [
    "GIMBAL_AXES", "R_CV_C", "T_FRD_FLU", "T_NED_ENU", "cam_to_cv", "cv_to_cam", "enu_to_ned",
    "flu_to_frd", "frd_to_flu", "gimbal_rotation", "look_at_w_c", "ned_to_enu", "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu", "rot_enu_flu_to_ned_frd", "rot_ned_frd_to_enu_flu", "view_vector",
    "euler_to_quat", "euler_to_rot", "is_rotation", "quat_conj", "quat_from_axis_angle", "quat_mul",
    "quat_normalize", "quat_rotate", "quat_to_euler", "quat_to_rot", "rot_to_euler", "rot_to_quat",
    "rot_x", "rot_y", "rot_z", "rotation_angle", "skew",
]
