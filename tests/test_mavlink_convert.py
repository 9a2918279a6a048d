"""NED/FRD <-> ENU/FLU conversions of slot_companion.mavlink.convert.

Messages are built the way the SITL's vehicle side builds them (its own, independent conversion code) and
packed to bytes and parsed again, so a round trip checks both the frames and the wire fields.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl import mavlink_server as sitl_mav
from sitl.rotations import matrix_to_quat
from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, gimbal_rotation, quat_to_rot, rot_y, rot_z
from slot_companion.mavlink import convert

CFG = load_config([])


def _wire(msg):
    """Pack and parse a message (the bytes an autopilot sends)."""
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    out = m.parse_buffer(msg.pack(m))
    assert out and len(out) == 1
    return out[0]


def _random_attitudes(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    qs = rng.normal(size=(n, 4))
    return [q / np.linalg.norm(q) for q in qs]


def _same_rotation(qa, qb, tol=1e-5) -> bool:
    return np.allclose(quat_to_rot(qa), quat_to_rot(qb), atol=tol)


def test_local_position_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, v = rng.normal(size=3) * 10, rng.normal(size=3)
        msg = _wire(mav.MAVLink_local_position_ned_message(0, *sitl_mav.enu_to_ned(p), *sitl_mav.enu_to_ned(v)))
        p2, v2 = convert.local_position_ned(msg)
        np.testing.assert_allclose(p2, p, atol=1e-5)
        np.testing.assert_allclose(v2, v, atol=1e-5)
    # a vehicle 2 m north, 1 m east, 3 m up is at NED (2, 1, -3)
    p2, _ = convert.local_position_ned(SimpleNamespace(x=2.0, y=1.0, z=-3.0, vx=0.0, vy=0.0, vz=0.0))
    np.testing.assert_allclose(p2, [1.0, 2.0, 3.0])


def test_attitude_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for q in _random_attitudes(rng, 30):
        w = rng.normal(size=3)
        q_nf = sitl_mav.quat_enu_flu_to_ned_frd(q)
        w_frd = sitl_mav.flu_to_frd(w)
        msg = _wire(mav.MAVLink_attitude_quaternion_message(0, *q_nf, *w_frd, [0.0] * 4))
        q2, w2 = convert.attitude_quaternion(msg)
        assert _same_rotation(q2, q)
        np.testing.assert_allclose(w2, w, atol=1e-5)
    # heading east in ENU (yaw 0) is yaw +90 deg in NED
    q2, _ = convert.attitude_quaternion(SimpleNamespace(
        q1=math.sqrt(0.5), q2=0.0, q3=0.0, q4=math.sqrt(0.5), rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0))
    assert _same_rotation(q2, [1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("child", [mav.MAV_FRAME_BODY_FRD, mav.MAV_FRAME_LOCAL_NED])
def test_odometry_round_trip(child):
    rng = np.random.default_rng(2)
    nan21 = [math.nan] + [0.0] * 20
    for q in _random_attitudes(rng, 20):
        p, v, w = rng.normal(size=3) * 5, rng.normal(size=3), rng.normal(size=3)
        q_nf = sitl_mav.quat_enu_flu_to_ned_frd(q)
        v_ned = sitl_mav.enu_to_ned(v)
        v_child = quat_to_rot(q_nf).T @ v_ned if child == mav.MAV_FRAME_BODY_FRD else v_ned
        msg = _wire(mav.MAVLink_odometry_message(
            0, mav.MAV_FRAME_LOCAL_NED, child, *sitl_mav.enu_to_ned(p), list(q_nf), *v_child,
            *sitl_mav.flu_to_frd(w), nan21, nan21, 0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100))  # fmt: skip
        odo = convert.odometry(msg)
        np.testing.assert_allclose(odo.pos_w_m, p, atol=1e-5)
        np.testing.assert_allclose(odo.vel_w_m_s, v, atol=1e-5)
        np.testing.assert_allclose(odo.omega_b_rad_s, w, atol=1e-5)
        assert _same_rotation(odo.q_wb, q)


def _gimbal_status(R_b_c, rates_frd, flags=mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME):
    q = sitl_mav.quat_body_flu_to_frd(matrix_to_quat(R_b_c))
    return _wire(mav.MAVLink_gimbal_device_attitude_status_message(
        0, 0, 0, flags, list(q), *rates_frd, 0, math.nan, math.nan, 1))  # fmt: skip


@pytest.mark.parametrize("axes", [("tilt",), ("pan",), ("pan", "tilt"), ("tilt", "pan")])
def test_gimbal_device_attitude_round_trip(axes):
    rng = np.random.default_rng(3)
    for _ in range(20):
        theta = rng.uniform(-1.2, 1.2, size=len(axes))
        rate = rng.uniform(-1, 1, size=len(axes))
        frd = np.zeros(3)
        for a, r in zip(axes, rate):
            frd[1 if a == "tilt" else 2] = -r
        angles, rates = convert.gimbal_device_attitude(_gimbal_status(gimbal_rotation(theta, axes), frd), axes)
        np.testing.assert_allclose(angles, theta, atol=1e-5)
        np.testing.assert_allclose(rates, rate, atol=1e-5)


def test_gimbal_tilt_down_is_negative_pitch():
    # the SITL's own status for a camera tilted 0.5 rad down: MAVLink pitch -0.5
    R = rot_y(0.5)
    angles, _ = convert.gimbal_device_attitude(_gimbal_status(R, [0.0, 0.0, 0.0]), ("tilt",))
    assert angles[0] == pytest.approx(0.5, abs=1e-6)
    fields = convert.gimbal_pitchyaw([0.5], [0.0], CFG.gimbal.joints)
    assert fields.pitch == pytest.approx(-0.5)
    assert math.isnan(fields.yaw)


def test_gimbal_earth_frame_status():
    q_wb = euler_to_quat(0.1, -0.05, 0.7)  # roll, pitch, yaw (ZYX)
    R_b_c = rot_z(0.3) @ rot_y(0.4)
    R_nf = quat_to_rot(sitl_mav.quat_enu_flu_to_ned_frd(q_wb))
    R_frd_cam = np.diag([1.0, -1.0, -1.0]) @ R_b_c @ np.diag([1.0, -1.0, -1.0])
    q_earth = matrix_to_quat(R_nf @ R_frd_cam)
    msg = _wire(mav.MAVLink_gimbal_device_attitude_status_message(
        0, 0, 0, mav.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME, list(q_earth), 0.0, 0.0, 0.0, 0, math.nan, math.nan, 1))
    angles, _ = convert.gimbal_device_attitude(msg, ("pan", "tilt"), q_wb)
    np.testing.assert_allclose(angles, [0.3, 0.4], atol=1e-5)
    with pytest.raises(convert.TelemetryRejected):
        convert.gimbal_device_attitude(msg, ("pan", "tilt"))


def _sp(q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust=0.45, g=(0.3,), gr=(0.0,)):
    return SimpleNamespace(q_wb=np.asarray(q, float), body_rates_b_rad_s=np.asarray(rates, float),
                           thrust_norm=thrust, gimbal_angles_rad=np.asarray(g, float),
                           gimbal_rates_rad_s=np.asarray(gr, float))  # fmt: skip


def _encode(sp, kind="attitude"):
    return convert.attitude_target(sp, kind, CFG.failsafe.max_tilt_rad, CFG.sl_mpc.body_rate_max_rad_s)


def test_attitude_target_round_trip_through_sitl_decoding():
    rng = np.random.default_rng(4)
    n = 0
    for q in _random_attitudes(rng, 200):
        if convert.tilt_of(q) > CFG.failsafe.max_tilt_rad:
            continue
        n += 1
        f = _encode(_sp(q=q, thrust=0.6))
        assert f.type_mask == convert.TYPE_MASK_ATTITUDE
        msg = _wire(mav.MAVLink_set_attitude_target_message(0, 1, 1, f.type_mask, f.q, *f[2:5], f.thrust))
        q_back = sitl_mav.quat_ned_frd_to_enu_flu(np.asarray(msg.q, float))  # what the SITL autopilot flies
        assert _same_rotation(q_back, q)
        q_inv, rates, thrust = convert.attitude_target_to_setpoint(f)
        assert _same_rotation(q_inv, q) and rates is None and thrust == pytest.approx(0.6)
    assert n > 10


def test_body_rate_target_round_trip():
    w = np.array([0.5, -1.0, 1.5])
    f = _encode(_sp(rates=w, thrust=0.3), "body_rate")
    assert f.type_mask == convert.TYPE_MASK_BODY_RATE
    np.testing.assert_allclose([f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate], [0.5, 1.0, -1.5])
    q, rates, thrust = convert.attitude_target_to_setpoint(f)
    assert q is None
    np.testing.assert_allclose(rates, w)
    assert thrust == pytest.approx(0.3)


@pytest.mark.parametrize(
    "sp, kind",
    [
        (_sp(thrust=math.nan), "attitude"),
        (_sp(thrust=1.2), "attitude"),
        (_sp(thrust=-0.1), "attitude"),
        (_sp(q=(math.nan, 0, 0, 0)), "attitude"),
        (_sp(q=(2.0, 0, 0, 0)), "attitude"),
        (_sp(q=(math.cos(0.5), math.sin(0.5), 0, 0)), "attitude"),  # 1 rad of roll > max_tilt_rad 0.7
        (_sp(rates=(math.inf, 0, 0)), "body_rate"),
        (_sp(rates=(0, 0, 5.0)), "body_rate"),
        (_sp(rates=(0.0, 0.0)), "body_rate"),  # wrong shape: refused, not a bare ValueError from reshape
        (_sp(), "velocity"),
    ],
)
def test_bad_setpoints_refused(sp, kind):
    with pytest.raises(convert.SetpointRejected):
        _encode(sp, kind)


def test_gimbal_setpoint_round_trip_and_bounds():
    joints = CFG.gimbal.joints
    f = convert.gimbal_pitchyaw([0.8], [0.5], joints)
    angles, rates = convert.gimbal_pitchyaw_to_angles(f, CFG.gimbal.axes)
    np.testing.assert_allclose(angles, [0.8])
    np.testing.assert_allclose(rates, [0.5])
    att = convert.gimbal_attitude([0.8], [0.0], joints)
    # what the SITL's manager reads out of GIMBAL_MANAGER_SET_ATTITUDE: pitch of the ZYX Euler angles
    _, pitch, _ = sitl_mav.matrix_to_euler_zyx(sitl_mav.quat_to_rot(np.asarray(att.q)))
    assert -pitch == pytest.approx(0.8, abs=1e-6)
    for bad in ([2.0], [-0.5], [math.nan], [0.1, 0.2]):
        with pytest.raises(convert.SetpointRejected):
            convert.gimbal_pitchyaw(bad, [0.0] * len(bad), joints)
    with pytest.raises(convert.SetpointRejected):
        convert.gimbal_pitchyaw([0.5], [9.0], joints)


def test_non_finite_telemetry_rejected():
    with pytest.raises(convert.TelemetryRejected):
        convert.local_position_ned(SimpleNamespace(x=math.nan, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0))
    with pytest.raises(convert.TelemetryRejected):
        convert.attitude_quaternion(SimpleNamespace(q1=0.0, q2=0.0, q3=0.0, q4=0.0,
                                                    rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0))
