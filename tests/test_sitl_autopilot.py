"""SITL autopilot (PX4-like modes, arming, offboard logic, controllers), flown in-process through SimVehicle."""

import math

import numpy as np
import pytest

from sitl.autopilot import MODES, CommandResult, LandedState, mode_from_main_sub, px4_custom_mode
from sitl.rotations import euler_zyx, matrix_to_euler_zyx, matrix_to_quat, quat_to_rot
from sitl.vehicle import SimVehicle

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _air(z=2.0, **kw):
    return SimVehicle(rng=np.random.default_rng(0), start_pos_w_m=(0.0, 0.0, z), in_air=True, **kw)


def _fly(v, seconds, setpoint=None, dt=0.01):
    for _ in range(round(seconds / dt)):
        if setpoint is not None:
            setpoint(v)
        v.step(dt)


def test_px4_custom_mode_encoding():
    assert px4_custom_mode("POSCTL") == 3 << 16
    assert px4_custom_mode("OFFBOARD") == 6 << 16
    assert px4_custom_mode("AUTO.TAKEOFF") == (4 << 16) | (2 << 24)
    assert px4_custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert px4_custom_mode("AUTO.LAND") == (4 << 16) | (6 << 24)
    for name, (main, sub) in MODES.items():
        assert mode_from_main_sub(main, sub) == name
    assert mode_from_main_sub(4, 4) is None  # AUTO.MISSION is not flown
    assert mode_from_main_sub(7, 0) is None


def test_arming_rules_and_takeoff_to_mis_takeoff_alt():
    v = SimVehicle(rng=np.random.default_rng(0))
    assert v.landed and not v.armed
    assert v.takeoff() == CommandResult.DENIED  # not armed
    v.autopilot.set_param("MIS_TAKEOFF_ALT", 1.5)
    assert v.arm() == CommandResult.ACCEPTED and v.arm() == CommandResult.ACCEPTED  # idempotent
    assert v.takeoff() == CommandResult.ACCEPTED and v.mode == "AUTO.TAKEOFF"
    _fly(v, 1.0)
    assert v.autopilot.landed_state == LandedState.TAKEOFF
    assert v.disarm() == CommandResult.DENIED  # in the air
    _fly(v, 4.0)
    home_z = v.autopilot.home_pos_w_m[2]
    assert v.mode == "AUTO.LOITER" and v.autopilot.landed_state == LandedState.IN_AIR
    assert v.pos_w_m[2] - home_z == pytest.approx(1.5, abs=0.05)
    assert np.linalg.norm(v.pos_w_m[:2]) < 0.02 and np.linalg.norm(v.vel_w_m_s) < 0.05


def test_land_then_auto_disarm_after_com_disarm_land():
    v = _air(1.5)
    assert v.land() == CommandResult.ACCEPTED
    _fly(v, 1.0)
    assert v.autopilot.landed_state == LandedState.LANDING
    vz = v.vel_w_m_s[2]
    assert vz == pytest.approx(-v.autopilot.params["MPC_LAND_SPEED"], abs=0.1)
    _fly(v, 2.5)
    assert v.landed and v.armed
    _fly(v, v.autopilot.params["COM_DISARM_LAND"] + 0.5)
    assert not v.armed and v.in_contact and v.pos_w_m[2] == pytest.approx(v.af.ground_clearance_m)


def test_preflight_auto_disarm():
    v = SimVehicle(rng=np.random.default_rng(0))
    v.autopilot.set_param("COM_DISARM_PRFLT", 2.0)
    v.arm()
    _fly(v, 1.5)
    assert v.armed
    _fly(v, 1.0)
    assert not v.armed


def test_offboard_entry_needs_a_live_setpoint_stream():
    v = _air()
    assert v.set_mode("OFFBOARD") == CommandResult.DENIED
    v.set_attitude_target(LEVEL, 0.45)
    _fly(v, 0.6)  # setpoint now 0.6 s old: the stream is not alive
    assert v.set_mode("OFFBOARD") == CommandResult.DENIED
    v.set_attitude_target(LEVEL, 0.45)
    assert v.set_mode("OFFBOARD") == CommandResult.ACCEPTED and v.mode == "OFFBOARD"


def test_offboard_hover_needs_normalized_hover_thrust():
    v = _air(2.0)
    v.set_attitude_target(LEVEL, v.af.hover_thrust)
    v.set_mode("OFFBOARD")
    _fly(v, 5.0, lambda v: v.set_attitude_target(LEVEL, v.af.hover_thrust))
    assert v.mode == "OFFBOARD"
    assert v.pos_w_m[2] == pytest.approx(2.0, abs=0.02) and abs(v.vel_w_m_s[2]) < 0.01
    rotor_thrust = v.af.kf_n_s2_rad2 * v.rotor_omega_rad_s**2
    assert rotor_thrust.sum() == pytest.approx(v.af.weight_n, rel=1e-3)  # hover thrust = m g
    v2 = _air(2.0)
    v2.set_attitude_target(LEVEL, 0.5)
    v2.set_mode("OFFBOARD")
    _fly(v2, 1.0, lambda v: v.set_attitude_target(LEVEL, 0.5))
    assert v2.vel_w_m_s[2] > 0.3  # more than hover thrust climbs


@pytest.mark.parametrize("action,mode", [(0, "POSCTL"), (5, "AUTO.LOITER"), (4, "AUTO.LAND")])
def test_offboard_loss_runs_com_obl_rc_act(action, mode):
    v = _air(2.0)
    v.autopilot.set_param("COM_OBL_RC_ACT", action)
    v.set_attitude_target(LEVEL, v.af.hover_thrust)
    v.set_mode("OFFBOARD")
    _fly(v, 1.0, lambda v: v.set_attitude_target(LEVEL, v.af.hover_thrust))
    t_stop, z_stop = v.autopilot.last_setpoint_t_s, v.pos_w_m[2]
    loss = v.autopilot.params["COM_OF_LOSS_T"]
    zs = []
    while v.mode == "OFFBOARD":
        v.step(0.004)
        zs.append(v.pos_w_m[2])
    assert loss < v.t_s - t_stop <= loss + 0.01
    assert v.mode == mode and v.autopilot.failsafe_count == 1
    if mode != "AUTO.LAND":
        _fly(v, 3.0, lambda v: zs.append(v.pos_w_m[2]))
        assert max(abs(z - z_stop) for z in zs) < 0.3


def test_invalid_setpoints_are_rejected():
    v = _air()
    assert not v.set_attitude_target([math.nan, 0, 0, 0], 0.5)
    assert not v.set_attitude_target([0, 0, 0, 0], 0.5)
    assert not v.set_attitude_target(LEVEL, 1.5)
    assert not v.set_attitude_target(LEVEL, -0.1)
    assert not v.set_rate_target([math.inf, 0, 0], 0.5)
    assert not v.set_rate_target([100.0, 0, 0], 0.5)
    assert v.autopilot.setpoint is None
    assert v.set_mode("OFFBOARD") == CommandResult.DENIED
    assert v.set_mode("ACRO") == CommandResult.UNSUPPORTED


def _attitude_step(axis, amp):
    """Offboard attitude step from level; returns (rise 10-90 % s, overshoot %, settle 2 % s)."""
    v = _air(3.0)
    e = [0.0, 0.0, 0.0]
    e[axis] = amp
    q = matrix_to_quat(euler_zyx(*e))
    thrust = v.af.hover_thrust / (math.cos(amp) if axis < 2 else 1.0)
    v.set_attitude_target(LEVEL, thrust)
    v.set_mode("OFFBOARD")
    ts, ys = [], []
    for _ in range(500):
        v.set_attitude_target(q, thrust)
        v.step(0.004)
        ts.append(v.t_s)
        ys.append(matrix_to_euler_zyx(quat_to_rot(v.q_wb))[axis])
    ts, ys = np.array(ts) - ts[0] + 0.004, np.array(ys)
    rise = ts[np.argmax(ys >= 0.9 * amp)] - ts[np.argmax(ys >= 0.1 * amp)]
    out = np.nonzero(np.abs(ys - amp) > 0.02 * amp)[0]
    return rise, (ys.max() - amp) / amp * 100.0, ts[out.max() + 1]


@pytest.mark.parametrize("axis,amp,rise_max,settle_max", [(0, 0.2, 0.25, 0.6), (1, 0.2, 0.25, 0.6), (2, 0.5, 0.7, 1.2)])
def test_attitude_step_responses_settle(axis, amp, rise_max, settle_max):
    rise, over, settle = _attitude_step(axis, amp)
    # measured (default airframe): roll/pitch 0.2 rad: rise 0.20 s, overshoot 0 %, settle (2 %) 0.44 s;
    # yaw 0.5 rad: rise 0.48 s, overshoot 0.2 %, settle 0.82 s
    assert rise < rise_max and over < 10.0 and settle < settle_max


def test_body_rate_setpoints_are_tracked():
    v = _air(3.0)
    thrust = v.af.hover_thrust
    v.set_rate_target([0.0, 0.0, 1.0], thrust)
    v.set_mode("OFFBOARD")
    _fly(v, 0.3, lambda v: v.set_rate_target([0.0, 0.0, 1.0], thrust), dt=0.004)
    assert v.omega_b_rad_s[2] == pytest.approx(1.0, abs=0.05)
    v.set_rate_target([0.8, 0.0, 0.0], thrust)
    _fly(v, 0.1, lambda v: v.set_rate_target([0.8, 0.0, 0.0], thrust), dt=0.004)
    assert v.omega_b_rad_s[0] == pytest.approx(0.8, abs=0.1)


def test_gimbal_targets_through_the_vehicle_and_camera_pose():
    v = _air(2.0)
    v.set_gimbal_angles([0.6])
    _fly(v, 1.0)
    assert v.gimbal_angles_rad[0] == pytest.approx(0.6, abs=1e-3)
    c = v.R_w_c[:, 0]
    assert c[2] == pytest.approx(-math.sin(0.6), abs=0.01)  # looks down
    assert np.array_equal(v.cam_pos_w_m, v.pos_w_m)


def test_step_keeps_a_fixed_physics_rate_and_carries_remainders():
    v = _air(2.0)
    for _ in range(7):
        v.step(0.003)
    assert v.t_s == pytest.approx(0.02)  # 10 steps of 2 ms; 1 ms carried
    v.step(0.001)
    assert v.t_s == pytest.approx(0.022)
    with pytest.raises(ValueError):
        v.step(math.nan)


def test_wrench_setpoints_reach_the_rotors_through_the_mixer():
    v = _air(3.0)
    assert not v.set_wrench_target(-1.0, [0, 0, 0]) and not v.set_wrench_target(v.af.weight_n, [math.nan, 0, 0])
    m = np.array([0.02, -0.01, 0.005])
    assert v.set_wrench_target(v.af.weight_n, m)
    v.set_mode("OFFBOARD")
    _fly(v, 0.3, lambda v: v.set_wrench_target(v.af.weight_n, m), dt=0.004)  # > 5 motor time constants
    f, moment = v.dyn.wrench(v.x)
    assert f == pytest.approx(v.af.weight_n, rel=1e-3) and np.allclose(moment, m, atol=1e-4)
    assert v.omega_b_rad_s[0] > 0 and v.omega_b_rad_s[1] < 0 and v.omega_b_rad_s[2] > 0
