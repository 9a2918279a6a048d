"""ODOMETRY / VISION_POSITION_ESTIMATE from a VO estimate: frames, covariance order, packed round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from slot_companion.geometry import (
    euler_to_rot,
    gimbal_rotation,
    quat_from_axis_angle,
    quat_to_rot,
    rot_to_quat,
)
from slot_companion.localization.state_source import (
    COAST_MAX_S,
    COAST_MAX_STD_M,
    AutopilotTrack,
    NavState,
    select_nav_state,
)
from slot_companion.localization.visual_odometry import VoEstimate
from slot_companion.mavlink.vision_messages import (
    from_upper_triangle,
    odometry_message,
    pose_to_ned_frd,
    upper_triangle,
    vision_position_estimate_message,
    vo_messages,
)


def _round_trip(msg):
    """Pack with one MAVLink instance, parse the bytes with another."""
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    rx = mavlink2.MAVLink(None)
    buf = msg.pack(tx)
    out = rx.parse_buffer(buf)
    assert out is not None and len(out) == 1
    return out[0]


def _cov(rng):
    A = rng.normal(size=(6, 6)) * np.array([0.05, 0.05, 0.05, 0.01, 0.01, 0.02])
    return A @ A.T + 1e-6 * np.eye(6)


S = math.sqrt(0.5)
# Hand-derived attitudes. ENU yaw psi is measured from east, counter-clockwise; NED yaw from north,
# clockwise: yaw_ned = 90 deg - psi. A FLU roll (about forward, left wing up) is the same bank as a FRD
# roll (right wing down); a FLU pitch (about the left axis) is nose-down positive, a FRD pitch nose-up
# positive: pitch_frd = -pitch_flu. The NED/FRD quaternion of (roll, pitch, yaw) is then read off by hand:
# a pure yaw Y is (cos Y/2, 0, 0, sin Y/2), a pure roll R (cos R/2, sin R/2, 0, 0), a pure pitch P
# (cos P/2, 0, sin P/2, 0).
# (ENU/FLU roll, pitch, yaw) rad -> (NED/FRD q w x y z, NED/FRD roll, pitch, yaw rad)
ATTITUDES = [
    ((0.0, 0.0, 0.0), (S, 0.0, 0.0, S), (0.0, 0.0, math.pi / 2)),  # nose east: NED yaw +90 deg
    ((0.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # nose north: NED yaw 0
    ((0.0, 0.0, math.pi), (S, 0.0, 0.0, -S), (0.0, 0.0, -math.pi / 2)),  # nose west: NED yaw -90 deg
    # nose north, banked 30 deg right wing down: NED roll +30 deg, q = (cos 15, sin 15, 0, 0)
    ((math.radians(30), 0.0, math.pi / 2), (0.9659258262890683, 0.25881904510252074, 0.0, 0.0),
     (math.radians(30), 0.0, 0.0)),
    # nose north, FLU pitch +20 deg = nose 20 deg down: NED pitch -20 deg, q = (cos 10, 0, -sin 10, 0)
    ((0.0, math.radians(20), math.pi / 2), (0.984807753012208, 0.0, -0.17364817766693033, 0.0),
     (0.0, math.radians(-20), 0.0)),
    # general: (roll, -pitch, 90 deg - yaw) = (0.1, 0.2, pi/2 - 0.7)
    ((0.1, -0.2, 0.7), None, (0.1, 0.2, 0.8707963267948966)),
]


def _same_rotation(q, q_expected) -> bool:
    return np.allclose(q, q_expected, atol=1e-6) or np.allclose(q, -np.asarray(q_expected), atol=1e-6)


@pytest.mark.parametrize(("rpy_enu", "q_ned", "rpy_ned"), ATTITUDES)
def test_odometry_and_vision_attitudes_against_hand_derived_values(rpy_enu, q_ned, rpy_ned):
    R_w_b = euler_to_rot(*rpy_enu)
    odo = _round_trip(odometry_message(0, np.zeros(3), R_w_b, 1e-4 * np.eye(6)))
    vpe = _round_trip(vision_position_estimate_message(0, np.zeros(3), R_w_b, 1e-4 * np.eye(6)))
    assert np.allclose([vpe.roll, vpe.pitch, vpe.yaw], rpy_ned, atol=1e-6)
    if q_ned is not None:
        assert _same_rotation(odo.q, q_ned)
    else:  # the quaternion of the expected Euler angles, built from three hand-checked axis rotations
        r, p, y = rpy_ned
        qz, qy = (np.cos(y / 2), 0, 0, np.sin(y / 2)), (np.cos(p / 2), 0, np.sin(p / 2), 0)
        qx = (np.cos(r / 2), np.sin(r / 2), 0, 0)
        assert _same_rotation(odo.q, _qmul(_qmul(qz, qy), qx))


def _qmul(a, b):
    """Hamilton product (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)  # fmt: skip


def test_odometry_round_trip_enu_flu_to_ned_frd():
    rng = np.random.default_rng(0)
    p_enu = np.array([1.0, 2.0, 1.5])
    # nose east, level (R = I): body forward = east, left = north, up = up
    v_enu = np.array([2.0, 1.0, 0.5])  # 2 m/s east, 1 m/s north, 0.5 m/s up
    cov = _cov(rng)
    cov[:3, :3] = [[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]]  # ENU position covariance, m^2
    msg = _round_trip(odometry_message(123456789, p_enu, np.eye(3), cov, v_enu, 0.01 * np.eye(3), 3, 80))
    assert msg.get_type() == "ODOMETRY"
    assert msg.frame_id == mavlink2.MAV_FRAME_LOCAL_NED and msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
    assert np.allclose([msg.x, msg.y, msg.z], [2.0, 1.0, -1.5], atol=1e-6)  # NED = (north, east, down)
    assert _same_rotation(msg.q, (S, 0.0, 0.0, S))  # NED yaw +90 deg
    # FRD velocity: forward 2 (east), right -1 (north is to the left), down -0.5 (climbing)
    assert np.allclose([msg.vx, msg.vy, msg.vz], [2.0, -1.0, -0.5], atol=1e-6)
    assert all(math.isnan(x) for x in (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    assert msg.reset_counter == 3 and msg.quality == 80
    assert msg.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_VIO
    # position covariance in NED (n = y_enu, e = x_enu, d = -z_enu), by hand:
    # var n = 2, var e = 1, var d = 3, cov(n, e) = 0.1, cov(n, d) = -0.3, cov(e, d) = -0.2
    c = from_upper_triangle(msg.pose_covariance)
    assert np.allclose(c[:3, :3], [[2.0, 0.1, -0.3], [0.1, 1.0, -0.2], [-0.3, -0.2, 3.0]], rtol=1e-6)
    assert np.allclose(from_upper_triangle(upper_triangle(cov)), cov)
    assert np.allclose(from_upper_triangle(msg.velocity_covariance)[:3, :3].trace(), 0.03, rtol=1e-5)
    # with the nose north (ENU yaw 90 deg), flying north is flying forward
    msg = _round_trip(odometry_message(0, p_enu, euler_to_rot(0, 0, math.pi / 2), cov, np.array([0.0, 1.0, 0.0])))
    assert np.allclose([msg.vx, msg.vy, msg.vz], [1.0, 0.0, 0.0], atol=1e-6)


def test_attitude_covariance_maps_world_small_angles_to_euler_angles():
    """Perturb R_w_b by small world-frame angles: the Euler angles of R_NED^FRD move by J dtheta."""
    R_w_b = euler_to_rot(0.2, 0.3, -1.0)
    eps = 1e-6
    _, _, rpy0, _ = pose_to_ned_frd(np.zeros(3), R_w_b, np.eye(6))
    J = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        Rp = quat_to_rot(quat_from_axis_angle(d, eps)) @ R_w_b
        _, _, rpy, _ = pose_to_ned_frd(np.zeros(3), Rp, np.eye(6))
        J[:, i] = (rpy - rpy0) / eps
    S_ = np.diag([1e-4, 4e-4, 9e-4])
    cov = np.zeros((6, 6))
    cov[3:, 3:] = S_
    _, _, _, c = pose_to_ned_frd(np.zeros(3), R_w_b, cov)
    assert np.allclose(c[3:, 3:], J @ S_ @ J.T, rtol=1e-4, atol=1e-12)
    # a pure yaw uncertainty about world up is a pure MAVLink yaw uncertainty (NED down axis)
    cov[3:, 3:] = np.diag([0, 0, 1e-4])
    _, _, _, c = pose_to_ned_frd(np.zeros(3), euler_to_rot(0, 0, 0.4), cov)
    assert c[5, 5] == pytest.approx(1e-4) and abs(c[3, 3]) < 1e-12 and abs(c[4, 4]) < 1e-12
    # nose north and level, by hand: turning about world east (ENU x) lifts the nose (NED pitch), turning
    # about world north (ENU y) lowers the right wing (NED roll), about up turns the heading (NED yaw)
    cov[3:, 3:] = np.diag([1e-4, 4e-4, 9e-4])
    _, _, _, c = pose_to_ned_frd(np.zeros(3), euler_to_rot(0, 0, math.pi / 2), cov)
    assert np.allclose(c[3:, 3:], np.diag([4e-4, 1e-4, 9e-4]), atol=1e-12)


def test_vision_position_estimate_round_trip():
    rng = np.random.default_rng(1)
    R_w_b = euler_to_rot(-0.05, 0.1, 2.0)
    cov = _cov(rng)
    msg = _round_trip(vision_position_estimate_message(42, np.array([-1.0, 0.5, 2.0]), R_w_b, cov, 7))
    assert msg.get_type() == "VISION_POSITION_ESTIMATE"
    assert np.allclose([msg.x, msg.y, msg.z], [0.5, -1.0, -2.0], atol=1e-6)
    # by the rule above: (roll, -pitch, 90 deg - yaw)
    assert np.allclose([msg.roll, msg.pitch, msg.yaw], [-0.05, -0.1, math.pi / 2 - 2.0], atol=1e-6)
    assert msg.reset_counter == 7 and len(msg.covariance) == 21
    with pytest.raises(ValueError, match="finite"):
        vision_position_estimate_message(0, np.array([np.nan, 0, 0]), R_w_b, cov)


def _vo(lost=False, t_s=1.0, v=(0.2, 0.0, 0.0), inertial=False, pos_var=1e-4, coast_s=0.0):
    R_w_c = euler_to_rot(0, 0, 0.3) @ gimbal_rotation([0.6], ["tilt"])
    return VoEstimate(
        t_s=t_s, p_w_m=np.array([1.0, 1.0, 1.5]), R_w_c=R_w_c, v_w_m_s=None if v is None else np.array(v),
        cov_6=np.diag([pos_var] * 3 + [1e-4] * 3), cov_v=1e-3 * np.eye(3), n_inliers=120, n_tracked=150,
        lost=lost, reset_counter=2, keyframe_id=4, quality_pct=75, points_w_m=np.zeros((0, 3)), inertial=inertial,
        coast_s=coast_s,
    )  # fmt: skip


def test_vo_messages_use_the_body_attitude_and_skip_lost_estimates():
    odo, vpe = vo_messages(_vo(), 1_000_000, [0.6], ["tilt"])
    # the body's attitude (ENU yaw 0.3 rad, level), not the tilted camera's: NED yaw pi/2 - 0.3, level
    y = math.pi / 2 - 0.3
    assert _same_rotation(_round_trip(odo).q, (math.cos(y / 2), 0.0, 0.0, math.sin(y / 2)))
    assert _round_trip(vpe).reset_counter == 2
    assert vo_messages(_vo(lost=True), 1_000_000, [0.6], ["tilt"]) == ()
    msg = _round_trip(odometry_message(0, np.zeros(3), np.eye(3), np.eye(6) * 1e-4))
    assert math.isnan(msg.vx) and math.isnan(msg.velocity_covariance[0])  # unknown velocity


def test_state_source_selection():
    ap = NavState(1.0, np.zeros(3), np.array([0.1, 0.0, 0.0]), rot_to_quat(euler_to_rot(0, 0, 0.3)))
    s = select_nav_state("autopilot", 1.05, ap)
    assert s.valid and s.source == "autopilot" and np.allclose(s.p_w_m, 0)
    assert not select_nav_state("autopilot", 2.0, ap).valid  # stale
    s = select_nav_state("vision", 1.1, ap, _vo())
    assert s.valid and s.source == "vision"
    assert np.allclose(s.p_w_m, [1.0 + 0.2 * 0.1, 1.0, 1.5])  # predicted to the control time
    assert np.allclose(s.q_wb, ap.q_wb)  # attitude stays the autopilot's
    assert not select_nav_state("vision", 1.1, ap, _vo(lost=True)).valid
    # a VIO estimate lost to vision coasts on the IMU: flown on while its position std is within COAST_MAX_STD_M
    s = select_nav_state("vision", 1.1, ap, _vo(lost=True, inertial=True, pos_var=(0.9 * COAST_MAX_STD_M) ** 2))
    assert s.valid and s.coasting
    assert not select_nav_state("vision", 1.1, ap, _vo(lost=True, inertial=True,
                                                      pos_var=(1.1 * COAST_MAX_STD_M) ** 2)).valid  # fmt: skip
    assert not select_nav_state("vision", 1.1, ap, _vo(lost=True, inertial=True, pos_var=math.nan)).valid
    # ... and for at most COAST_MAX_S, however small the covariance says its error is
    assert select_nav_state("vision", 1.1, ap, _vo(lost=True, inertial=True, coast_s=0.9 * COAST_MAX_S)).coasting
    assert not select_nav_state("vision", 1.1, ap, _vo(lost=True, inertial=True, coast_s=1.1 * COAST_MAX_S)).valid
    assert not select_nav_state("vision", 1.1, ap, _vo(inertial=True)).coasting  # tracked: not coasting
    assert not select_nav_state("vision", 1.1, ap, None).valid
    assert not select_nav_state("vision", 3.0, ap, _vo()).valid
    assert np.allclose(select_nav_state("vision", 1.1, ap, _vo(v=None)).v_w_m_s, ap.v_w_m_s)
    with pytest.raises(ValueError):
        select_nav_state("gps", 1.0, ap)


def test_an_old_vision_estimate_is_carried_to_now_by_the_autopilots_displacement():
    """A perception process behind its camera delivers an estimate 0.4 s old while the vehicle brakes a 2 m/s
    climb at 5 m/s^2: carried by the autopilot's displacement since the estimate's time, the flown position is
    the estimate's own (0.03 m off the truth) moved with the vehicle; carried by the estimate's velocity it
    overshot by 0.5 a age^2 = 0.4 m (in a starved daemon flight the altitude loop on such states swung from 1.1 to
    3.8 m). A stale autopilot state is not trusted for it: the velocity carries it, as before."""
    q = rot_to_quat(np.eye(3))

    def truth(t):
        return NavState(t, np.array([0.0, 0.0, 1.5 + 2.0 * t - 2.5 * t * t]), np.array([0.0, 0.0, 2.0 - 5.0 * t]), q)

    track = AutopilotTrack(span_s=1.0)
    for k in range(51):  # the autopilot's state at 100 Hz up to now (0.5 s)
        track.add(truth(0.01 * k))
    t_vo, now = 0.103, 0.5  # between two autopilot states
    old = truth(t_vo)
    vo = VoEstimate(t_s=t_vo, p_w_m=old.p_w_m + [0.0, 0.0, 0.03], R_w_c=np.eye(3), v_w_m_s=old.v_w_m_s,
                    cov_6=np.eye(6) * 1e-4, cov_v=np.eye(3) * 1e-4, n_inliers=100, n_tracked=100, lost=False,
                    reset_counter=0, keyframe_id=1, quality_pct=100, points_w_m=np.zeros((0, 3)))  # fmt: skip
    nav = select_nav_state("vision", now, truth(now), vo, 0.5, track)
    assert nav.valid
    np.testing.assert_allclose(nav.p_w_m, truth(now).p_w_m + [0.0, 0.0, 0.03], atol=1e-4)  # interpolation: 1e-4
    np.testing.assert_allclose(nav.v_w_m_s, truth(now).v_w_m_s, atol=1e-9)
    by_velocity = select_nav_state("vision", now, truth(now), vo, 0.5)  # no track
    assert by_velocity.p_w_m[2] - truth(now).p_w_m[2] > 0.39
    stale = select_nav_state("vision", now, truth(now - 0.6), vo, 0.5, track)  # the autopilot's state 0.6 s old
    np.testing.assert_allclose(stale.p_w_m, by_velocity.p_w_m)
    assert track.at(-0.1) is None and track.at(0.6) is None  # outside the states it holds
