"""The one place where MAVLink's NED/FRD meets slot-companion's ENU/FLU, for telemetry and setpoints.

Telemetry (decoded pymavlink messages -> pieces of ``runtime.pipeline.VehicleState``):
- LOCAL_POSITION_NED: p_w = T p_ned, v_w = T v_ned (T: (x, y, z) -> (y, x, -z)).
- ATTITUDE_QUATERNION: q (w, x, y, z) of R_NED^FRD -> q_wb of R_W^B = T R_NED^FRD T_FRD_FLU; rates FRD -> FLU.
- ODOMETRY (frame LOCAL_NED, child BODY_FRD or LOCAL_NED): pose, velocity (rotated to the world), rates.
- HIGHRES_IMU: time_usec (autopilot clock), gyro and specific force FRD -> FLU (the visual-inertial input).
- GIMBAL_DEVICE_ATTITUDE_STATUS: camera attitude relative to the vehicle (FRD axes, or earth axes when
  the YAW_IN_EARTH_FRAME flag is set) -> joint angles (tilt positive down, pan positive left) and rates.

Setpoints (``runtime.pipeline.Setpoint`` -> message fields):
- SET_ATTITUDE_TARGET, type_mask 7 (attitude + thrust, ``runtime.setpoint_type: attitude``) or 128
  (body rates + thrust, ``body_rate``): q NED/FRD, rates FRD rad/s, thrust 0..1.
- GIMBAL_MANAGER_SET_PITCHYAW / GIMBAL_MANAGER_SET_ATTITUDE: pitch = -tilt, yaw = -pan (vehicle frame).

Nothing non-finite or out of bounds is encoded: ``SetpointRejected`` says which field and why.
Telemetry that is not finite raises ``TelemetryRejected``. Both are ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mav

from ..geometry import (
    T_FRD_FLU,
    flu_to_frd,
    frd_to_flu,
    gimbal_rotation,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    quat_to_rot,
    rot_to_quat,
)

TYPE_MASK_ATTITUDE = 7  # ignore the three body rates: attitude + thrust
TYPE_MASK_BODY_RATE = 128  # ignore the attitude: body rates + thrust
_UNIT_Q_TOL = 1e-3  # |q| must be 1 within this
_BOUND_TOL = 1e-6  # numeric slack on every bound
GIMBAL_FLAGS = mav.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | mav.GIMBAL_MANAGER_FLAGS_PITCH_LOCK  # yaw in the vehicle frame


class SetpointRejected(ValueError):
    """A setpoint that must not go on the wire (non-finite or out of bounds)."""


class TelemetryRejected(ValueError):
    """A telemetry message with non-finite or unusable values."""


def _finite(name: str, values, exc: type[ValueError]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise exc(f"{name} is not finite: {a.tolist()}")
    return a


def _unit_quat(name: str, q, exc: type[ValueError]) -> np.ndarray:
    q = _finite(name, q, exc).reshape(-1)
    if q.shape != (4,):
        raise exc(f"{name} must have 4 elements, got {q.shape[0]}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > _UNIT_Q_TOL:
        raise exc(f"{name} is not a unit quaternion (|q| = {n:.6f})")
    return q / n


# ------------------------------------------------------------------------------------------ telemetry
def local_position_ned(msg) -> tuple[np.ndarray, np.ndarray]:
    """LOCAL_POSITION_NED -> (pos_w_m, vel_w_m_s), world ENU."""
    p = _finite("LOCAL_POSITION_NED position", (msg.x, msg.y, msg.z), TelemetryRejected)
    v = _finite("LOCAL_POSITION_NED velocity", (msg.vx, msg.vy, msg.vz), TelemetryRejected)
    return ned_to_enu(p), ned_to_enu(v)


def home_position(msg) -> tuple[np.ndarray, float]:
    """HOME_POSITION -> (home_w_m in the local frame, world ENU; altitude m AMSL)."""
    p = _finite("HOME_POSITION local position", (msg.x, msg.y, msg.z), TelemetryRejected)
    alt = _finite("HOME_POSITION altitude", (msg.altitude * 1e-3,), TelemetryRejected)
    return ned_to_enu(p), float(alt[0])


def attitude_quaternion(msg) -> tuple[np.ndarray, np.ndarray]:
    """ATTITUDE_QUATERNION -> (q_wb ENU/FLU, omega_b_rad_s FLU)."""
    q = _unit_quat("ATTITUDE_QUATERNION q", (msg.q1, msg.q2, msg.q3, msg.q4), TelemetryRejected)
    w = _finite("ATTITUDE_QUATERNION rates", (msg.rollspeed, msg.pitchspeed, msg.yawspeed), TelemetryRejected)
    return quat_ned_frd_to_enu_flu(q), frd_to_flu(w)


#: |body rate| (gyro, or the attitude estimate's rates) and |specific force| beyond these are corrupt: above a
#: 2000 deg/s gyro's and a 16 g accelerometer's range
MAX_RATE_RAD_S = 40.0
IMU_MAX_ACCEL_M_S2 = 20.0 * 9.80665


class ImuReading(NamedTuple):
    """One IMU reading, body FLU: ``t_s`` (s, autopilot clock as sent), gyro (rad/s), specific force (m/s^2)."""

    t_s: float
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray


def highres_imu(msg) -> ImuReading:
    """HIGHRES_IMU -> :class:`ImuReading` (FRD -> FLU); non-finite or beyond a sensor's range is refused."""
    g = _finite("HIGHRES_IMU gyro", (msg.xgyro, msg.ygyro, msg.zgyro), TelemetryRejected)
    a = _finite("HIGHRES_IMU accel", (msg.xacc, msg.yacc, msg.zacc), TelemetryRejected)
    if np.max(np.abs(g)) > MAX_RATE_RAD_S or np.max(np.abs(a)) > IMU_MAX_ACCEL_M_S2:
        raise TelemetryRejected(f"HIGHRES_IMU beyond a sensor's range: gyro {g.tolist()}, accel {a.tolist()}")
    return ImuReading(msg.time_usec * 1e-6, frd_to_flu(g), frd_to_flu(a))


class Odometry(NamedTuple):
    pos_w_m: np.ndarray
    vel_w_m_s: np.ndarray
    q_wb: np.ndarray
    omega_b_rad_s: np.ndarray


def odometry(msg) -> Odometry:
    """ODOMETRY in MAV_FRAME_LOCAL_NED with velocity in BODY_FRD (PX4's) or LOCAL_NED -> world ENU / body FLU."""
    if msg.frame_id != mav.MAV_FRAME_LOCAL_NED:
        raise TelemetryRejected(f"ODOMETRY frame_id {msg.frame_id} is not MAV_FRAME_LOCAL_NED")
    p = _finite("ODOMETRY position", (msg.x, msg.y, msg.z), TelemetryRejected)
    q_nf = _unit_quat("ODOMETRY q", msg.q, TelemetryRejected)
    v = _finite("ODOMETRY velocity", (msg.vx, msg.vy, msg.vz), TelemetryRejected)
    w = _finite("ODOMETRY rates", (msg.rollspeed, msg.pitchspeed, msg.yawspeed), TelemetryRejected)
    if msg.child_frame_id == mav.MAV_FRAME_BODY_FRD:
        v_ned = quat_to_rot(q_nf) @ v
    elif msg.child_frame_id == mav.MAV_FRAME_LOCAL_NED:
        v_ned = v
    else:
        raise TelemetryRejected(f"ODOMETRY child_frame_id {msg.child_frame_id} is not BODY_FRD or LOCAL_NED")
    return Odometry(ned_to_enu(p), ned_to_enu(v_ned), quat_ned_frd_to_enu_flu(q_nf), frd_to_flu(w))


def joint_angles_from_rotation(R_b_c: np.ndarray, axes: Sequence[str]) -> np.ndarray:
    """Invert ``geometry.gimbal_rotation``: joint angles (rad) from R_C^b (FLU) for 1 or 2 joints."""
    R = np.asarray(R_b_c, dtype=float)
    axes = tuple(axes)
    if axes == ("tilt",):  # R_y(t)
        return np.array([math.atan2(R[0, 2], R[2, 2])])
    if axes == ("pan",):  # R_z(p)
        return np.array([math.atan2(R[1, 0], R[0, 0])])
    if axes == ("pan", "tilt"):  # R_z(p) R_y(t)
        return np.array([math.atan2(-R[0, 1], R[1, 1]), math.atan2(-R[2, 0], R[2, 2])])
    if axes == ("tilt", "pan"):  # R_y(t) R_z(p)
        return np.array([math.atan2(R[0, 2], R[2, 2]), math.atan2(R[1, 0], R[1, 1])])
    raise ValueError(f"unsupported gimbal axes {axes}")


def gimbal_device_attitude(msg, axes: Sequence[str], q_wb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """GIMBAL_DEVICE_ATTITUDE_STATUS -> (joint angles rad, joint rates rad/s) for ``axes`` (body outward).

    q is the camera attitude in vehicle FRD axes, or in NED (earth) when YAW_IN_EARTH_FRAME is set; then
    ``q_wb`` (the vehicle's ENU/FLU attitude) is needed. Unknown (NaN) rates read as 0.
    """
    q = _unit_quat("GIMBAL_DEVICE_ATTITUDE_STATUS q", msg.q, TelemetryRejected)
    R_f_c = quat_to_rot(q)  # camera (FRD-like axes) -> vehicle FRD, or -> NED
    if msg.flags & mav.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME:
        if q_wb is None:
            raise TelemetryRejected("GIMBAL_DEVICE_ATTITUDE_STATUS in the earth frame needs the vehicle attitude")
        R_nf = quat_to_rot(quat_enu_flu_to_ned_frd(q_wb))
        R_f_c = R_nf.T @ R_f_c
    R_b_c = T_FRD_FLU @ R_f_c @ T_FRD_FLU
    angles = joint_angles_from_rotation(R_b_c, axes)
    w = np.array([msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z], dtype=float)
    w = np.where(np.isfinite(w), w, 0.0)
    rates = np.array([-w[1] if a == "tilt" else -w[2] for a in axes])  # FRD pitch rate = -tilt rate, yaw = -pan
    return angles, rates


# ------------------------------------------------------------------------------------------ setpoints
class AttitudeTarget(NamedTuple):
    """Fields of SET_ATTITUDE_TARGET (without time and targets)."""

    type_mask: int
    q: list[float]  # w, x, y, z of R_NED^FRD
    body_roll_rate: float  # rad/s FRD
    body_pitch_rate: float
    body_yaw_rate: float
    thrust: float  # 0..1


def tilt_of(q_wb: np.ndarray) -> float:
    """Angle (rad) between the body z axis and the world vertical."""
    R = quat_to_rot(q_wb)
    return math.acos(max(-1.0, min(1.0, float(R[2, 2]))))


def attitude_target(
    setpoint,
    setpoint_type: str,
    max_tilt_rad: float,
    body_rate_max_rad_s: Sequence[float],
) -> AttitudeTarget:
    """``Setpoint`` -> SET_ATTITUDE_TARGET fields, type_mask 7 (``attitude``) or 128 (``body_rate``).

    Raises ``SetpointRejected`` if thrust is outside [0, 1], the attitude is not a finite unit quaternion
    or tilts beyond ``max_tilt_rad``, or a body rate is non-finite or beyond ``body_rate_max_rad_s`` (FLU).
    """
    thrust = float(setpoint.thrust_norm)
    if not (math.isfinite(thrust) and -_BOUND_TOL <= thrust <= 1.0 + _BOUND_TOL):
        raise SetpointRejected(f"thrust {thrust} outside [0, 1]")
    thrust = min(max(thrust, 0.0), 1.0)
    if setpoint_type == "attitude":
        q = _unit_quat("attitude setpoint q_wb", setpoint.q_wb, SetpointRejected)
        tilt = tilt_of(q)
        if tilt > max_tilt_rad + _BOUND_TOL:
            raise SetpointRejected(f"attitude setpoint tilts {tilt:.3f} rad > max_tilt_rad {max_tilt_rad}")
        q_nf = quat_enu_flu_to_ned_frd(q)
        return AttitudeTarget(TYPE_MASK_ATTITUDE, [float(v) for v in q_nf], 0.0, 0.0, 0.0, thrust)
    if setpoint_type == "body_rate":
        w = _finite("body-rate setpoint", setpoint.body_rates_b_rad_s, SetpointRejected).reshape(-1)
        if w.shape != (3,):
            raise SetpointRejected(f"body-rate setpoint must have 3 elements, got {w.shape[0]}")
        lim = np.asarray(body_rate_max_rad_s, dtype=float)
        if np.any(np.abs(w) > lim + _BOUND_TOL):
            raise SetpointRejected(f"body rates {w.tolist()} rad/s exceed {lim.tolist()}")
        w_frd = flu_to_frd(w)
        return AttitudeTarget(TYPE_MASK_BODY_RATE, [1.0, 0.0, 0.0, 0.0], *(float(v) for v in w_frd), thrust)
    raise SetpointRejected(f"unknown setpoint_type {setpoint_type!r}")


def attitude_target_to_setpoint(fields: AttitudeTarget) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """Inverse of :func:`attitude_target` (for tests and logs): (q_wb or None, body rates FLU or None, thrust)."""
    q = None if fields.type_mask & 128 else quat_ned_frd_to_enu_flu(np.asarray(fields.q, dtype=float))
    rates = None
    if not fields.type_mask & 7:
        rates = frd_to_flu(np.array([fields.body_roll_rate, fields.body_pitch_rate, fields.body_yaw_rate]))
    return q, rates, float(fields.thrust)


class GimbalPitchYaw(NamedTuple):
    """Fields of GIMBAL_MANAGER_SET_PITCHYAW (without targets and device id); NaN = axis not present."""

    flags: int
    pitch: float  # rad, positive up = -tilt
    yaw: float  # rad, positive right (FRD) = -pan, vehicle frame
    pitch_rate: float  # rad/s
    yaw_rate: float  # rad/s


def _check_gimbal(angles_rad, rates_rad_s, joints) -> tuple[np.ndarray, np.ndarray]:
    angles = _finite("gimbal angle setpoint", angles_rad, SetpointRejected).reshape(-1)
    rates = _finite("gimbal rate setpoint", rates_rad_s, SetpointRejected).reshape(-1)
    if angles.shape[0] != len(joints) or rates.shape[0] != len(joints):
        raise SetpointRejected(f"gimbal setpoint has {angles.shape[0]} angles / {rates.shape[0]} rates "
                               f"for {len(joints)} joints")  # fmt: skip
    for a, r, j in zip(angles, rates, joints):
        if not j.min_rad - _BOUND_TOL <= a <= j.max_rad + _BOUND_TOL:
            raise SetpointRejected(f"gimbal {j.axis} {a:.3f} rad outside [{j.min_rad}, {j.max_rad}]")
        if abs(r) > j.rate_max_rad_s + _BOUND_TOL:
            raise SetpointRejected(f"gimbal {j.axis} rate {r:.3f} rad/s beyond {j.rate_max_rad_s}")
    return angles, rates


def gimbal_pitchyaw(angles_rad, rates_rad_s, joints) -> GimbalPitchYaw:
    """Joint angle/rate setpoints -> GIMBAL_MANAGER_SET_PITCHYAW fields. ``joints``: ``cfg.gimbal.joints``."""
    angles, rates = _check_gimbal(angles_rad, rates_rad_s, joints)
    out = {"tilt": (math.nan, math.nan), "pan": (math.nan, math.nan)}
    for a, r, j in zip(angles, rates, joints):
        out[j.axis] = (-float(a), -float(r))
    (pitch, pitch_rate), (yaw, yaw_rate) = out["tilt"], out["pan"]
    return GimbalPitchYaw(GIMBAL_FLAGS, pitch, yaw, pitch_rate, yaw_rate)


def gimbal_pitchyaw_to_angles(fields: GimbalPitchYaw, axes: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`gimbal_pitchyaw`: (joint angles, joint rates)."""
    by_axis = {"tilt": (-fields.pitch, -fields.pitch_rate), "pan": (-fields.yaw, -fields.yaw_rate)}
    return np.array([by_axis[a][0] for a in axes]), np.array([by_axis[a][1] for a in axes])


class GimbalAttitude(NamedTuple):
    """Fields of GIMBAL_MANAGER_SET_ATTITUDE (without targets and device id)."""

    flags: int
    q: list[float]  # w, x, y, z: camera attitude in vehicle FRD axes
    angular_velocity_x: float  # rad/s FRD, NaN = ignore
    angular_velocity_y: float
    angular_velocity_z: float


def gimbal_attitude(angles_rad, rates_rad_s, joints) -> GimbalAttitude:
    """Joint angle setpoints -> GIMBAL_MANAGER_SET_ATTITUDE fields (q = FRD conjugate of R_C^b; rates ignored)."""
    angles, _ = _check_gimbal(angles_rad, rates_rad_s, joints)
    R_b_c = gimbal_rotation(angles, [j.axis for j in joints])
    q = rot_to_quat(T_FRD_FLU @ R_b_c @ T_FRD_FLU)
    return GimbalAttitude(GIMBAL_FLAGS, [float(v) for v in q], math.nan, math.nan, math.nan)


__all__ = [
    "AttitudeTarget", "GimbalAttitude", "GimbalPitchYaw", "Odometry", "SetpointRejected", "TelemetryRejected",
    "TYPE_MASK_ATTITUDE", "TYPE_MASK_BODY_RATE", "attitude_quaternion", "attitude_target",
    "attitude_target_to_setpoint", "gimbal_attitude", "gimbal_device_attitude", "gimbal_pitchyaw",
    "gimbal_pitchyaw_to_angles", "home_position", "joint_angles_from_rotation", "local_position_ned", "odometry",
    "tilt_of",
]
