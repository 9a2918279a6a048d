"""SITL offboard trajectory setpoints (PX4's SET_POSITION_TARGET_LOCAL_NED): the autopilot's position and
velocity loops fly them in-process (lockstep, no sockets), and the MAVLink side maps type masks and frames."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.autopilot import CommandResult
from sitl.mavlink_server import MavlinkServer
from sitl.rotations import matrix_to_euler_zyx
from sitl.vehicle import SimVehicle

DT = 0.01  # s, setpoint period of these tests (100 Hz)


def _air(z=2.0, yaw=0.0):
    return SimVehicle(rng=np.random.default_rng(0), start_pos_w_m=(0.0, 0.0, z), start_yaw_rad=yaw, in_air=True)


def _yaw(v) -> float:
    return matrix_to_euler_zyx(v.R_wb)[2]


def _fly(v, seconds, setpoint=None):
    for _ in range(round(seconds / DT)):
        if setpoint is not None:
            assert setpoint(v)
        v.step(DT)


def _offboard(v, **sp):
    assert v.set_trajectory_target(**sp)
    assert v.set_mode("OFFBOARD") == CommandResult.ACCEPTED


def test_position_setpoint_with_yaw_is_reached():
    v = _air(2.0)
    target, yaw = np.array([2.0, -1.0, 3.0]), 0.8
    _offboard(v, pos_w_m=target, yaw_rad=yaw)
    _fly(v, 8.0, lambda v: v.set_trajectory_target(pos_w_m=target, yaw_rad=yaw))
    assert v.mode == "OFFBOARD"
    assert np.linalg.norm(v.pos_w_m - target) < 0.05 and np.linalg.norm(v.vel_w_m_s) < 0.05
    assert _yaw(v) == pytest.approx(yaw, abs=0.01)


def test_position_setpoint_without_yaw_keeps_the_heading():
    v = _air(2.0, yaw=0.3)
    target = np.array([1.0, 1.0, 2.0])
    _offboard(v, pos_w_m=target)
    _fly(v, 6.0, lambda v: v.set_trajectory_target(pos_w_m=target))
    assert np.linalg.norm(v.pos_w_m - target) < 0.05 and _yaw(v) == pytest.approx(0.3, abs=0.01)


def test_velocity_setpoint_is_tracked_without_a_position_loop():
    v = _air(3.0)
    vel = np.array([1.0, -0.5, 0.4])
    _offboard(v, vel_w_m_s=vel, yaw_rad=0.0)
    _fly(v, 6.0, lambda v: v.set_trajectory_target(vel_w_m_s=vel, yaw_rad=0.0))
    errs = []
    _fly(v, 1.0, lambda v: errs.append(np.linalg.norm(v.vel_w_m_s - vel)) or v.set_trajectory_target(vel_w_m_s=vel))
    assert max(errs) < 0.05
    assert v.pos_w_m[0] > 3.0  # kept flying: no position setpoint pulls it back


def test_yaw_rate_setpoint_turns_at_that_rate():
    v = _air(2.0)
    rate = 0.5  # rad/s about world +z (counter-clockwise seen from above)
    hold = np.array([0.0, 0.0, 2.0])
    _offboard(v, pos_w_m=hold, yaw_rate_rad_s=rate)
    _fly(v, 2.0, lambda v: v.set_trajectory_target(pos_w_m=hold, yaw_rate_rad_s=rate))
    y0, t0 = _yaw(v), v.t_s
    _fly(v, 1.0, lambda v: v.set_trajectory_target(pos_w_m=hold, yaw_rate_rad_s=rate))
    dyaw = (_yaw(v) - y0 + math.pi) % (2 * math.pi) - math.pi
    assert dyaw / (v.t_s - t0) == pytest.approx(rate, rel=0.03)
    assert (v.R_wb @ v.omega_b_rad_s)[2] == pytest.approx(rate, abs=0.03)
    assert np.linalg.norm(v.pos_w_m - hold) < 0.05


def test_velocity_feed_forward_cuts_the_lag_of_a_moving_position_target():
    def lag(use_ff: bool) -> float:
        v = _air(2.0)
        speed = np.array([1.0, 0.0, 0.0])
        p0 = np.array([0.0, 0.0, 2.0])

        def sp(v):
            p = p0 + speed * v.t_s
            return v.set_trajectory_target(pos_w_m=p, vel_w_m_s=speed if use_ff else None, yaw_rad=0.0)

        sp(v)
        v.set_mode("OFFBOARD")
        _fly(v, 5.0, sp)
        return float(np.linalg.norm(p0 + speed * v.t_s - v.pos_w_m))

    with_ff, without_ff = lag(True), lag(False)
    assert with_ff < 0.05 and without_ff > 0.5  # P-only lags by about speed / MPC_XY_P


def test_offboard_takeoff_from_the_ground_with_a_position_setpoint():
    """As MAVSDK's offboard_position_ned.py does: arm, stream a setpoint on the ground, OFFBOARD, climb."""
    v = SimVehicle(rng=np.random.default_rng(0))
    ground = v.pos_w_m.copy()
    assert v.arm() == CommandResult.ACCEPTED
    _offboard(v, pos_w_m=(0.0, 0.0, 0.0), yaw_rad=0.0)  # NED (0, 0, 0): on (below) the ground
    _fly(v, 1.0, lambda v: v.set_trajectory_target(pos_w_m=(0.0, 0.0, 0.0), yaw_rad=0.0))
    assert v.landed and np.linalg.norm(v.pos_w_m - ground) < 0.01  # stays put, no wind-up
    target = np.array([0.0, 0.0, 1.5])
    _fly(v, 6.0, lambda v: v.set_trajectory_target(pos_w_m=target, yaw_rad=0.0))
    assert not v.landed and np.linalg.norm(v.pos_w_m - target) < 0.05


def test_trajectory_setpoints_are_proof_of_life_and_their_loss_is_a_failsafe():
    v = _air(2.0)
    assert v.set_mode("OFFBOARD") == CommandResult.DENIED  # no stream yet
    hold = np.array([0.0, 0.0, 2.0])
    v.set_trajectory_target(vel_w_m_s=(0.0, 0.0, 0.0))
    _fly(v, 0.6)  # 0.6 s old: not alive
    assert v.set_mode("OFFBOARD") == CommandResult.DENIED
    _offboard(v, pos_w_m=hold)
    _fly(v, 1.0, lambda v: v.set_trajectory_target(pos_w_m=hold))
    t_stop = v.autopilot.last_setpoint_t_s
    while v.mode == "OFFBOARD":
        v.step(0.004)
    loss = v.autopilot.params["COM_OF_LOSS_T"]
    assert loss < v.t_s - t_stop <= loss + 0.01 and v.mode == "POSCTL" and v.autopilot.failsafe_count == 1


def test_trajectory_setpoints_do_not_drive_outside_offboard():
    v = _air(2.0)
    v.set_mode("AUTO.LOITER")
    _fly(v, 2.0, lambda v: v.set_trajectory_target(pos_w_m=(3.0, 0.0, 2.0)))
    assert v.mode == "AUTO.LOITER" and np.linalg.norm(v.pos_w_m - (0.0, 0.0, 2.0)) < 0.02


def test_invalid_trajectory_setpoints_are_rejected():
    v = _air()
    assert not v.set_trajectory_target()  # neither position nor velocity
    assert not v.set_trajectory_target(acc_w_m_s2=(0.0, 0.0, 1.0))  # acceleration alone is not flown
    assert not v.set_trajectory_target(pos_w_m=(math.nan, 0.0, 2.0))
    assert not v.set_trajectory_target(vel_w_m_s=(0.0, math.inf, 0.0))
    assert not v.set_trajectory_target(pos_w_m=(1e9, 0.0, 2.0))  # absurd
    assert not v.set_trajectory_target(vel_w_m_s=(0.0, 0.0, 0.0), yaw_rad=math.nan)
    assert not v.set_trajectory_target(vel_w_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=100.0)
    assert v.autopilot.setpoint is None and v.set_mode("OFFBOARD") == CommandResult.DENIED


# ------------------------------------------------------------------ MAVLink mapping (packets parsed, no traffic)
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0x007, 0x038, 0x1C0
IGNORE_YAW, IGNORE_YAW_RATE, FORCE = 0x400, 0x800, 0x200
POS_MASK = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW_RATE  # MAVSDK set_position_ned
VEL_MASK = IGNORE_POS | IGNORE_ACC | IGNORE_YAW_RATE  # MAVSDK set_velocity_ned


@pytest.fixture
def server():
    v = _air(2.0, yaw=0.3)  # ENU yaw 0.3 rad = NED heading pi/2 - 0.3
    s = MavlinkServer(v, ["udpout:127.0.0.1:9"])  # the discard port: nothing is read back
    yield s
    s.close()


def _send(server, frame, mask, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, yaw_rate=0.0):
    msg = mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)
    ep = server.endpoints[0]
    server._handle_bytes(ep, msg.pack(mav.MAVLink(None, srcSystem=245, srcComponent=190)), ep.remote)
    return server.v.autopilot.setpoint


def test_mavlink_masks_and_frames_map_to_enu_setpoints(server):
    v = server.v
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, POS_MASK, pos=(1.0, 2.0, -3.0), yaw=math.pi / 2)
    assert np.allclose(sp.pos_w_m, (2.0, 1.0, 3.0)) and sp.vel_w_m_s is None and sp.acc_w_m_s2 is None
    assert sp.yaw_rad == pytest.approx(0.0, abs=1e-6) and sp.yaw_rate_rad_s is None  # NED east = ENU yaw 0
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, VEL_MASK, vel=(1.0, 0.0, -0.5), yaw=0.0)
    assert sp.pos_w_m is None and np.allclose(sp.vel_w_m_s, (0.0, 1.0, 0.5))
    assert sp.yaw_rad == pytest.approx(math.pi / 2)  # NED north = ENU yaw pi/2
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, IGNORE_ACC | IGNORE_YAW, pos=(1, 0, -2), vel=(0.5, 0, 0), yaw_rate=0.2)
    assert np.allclose(sp.pos_w_m, (0, 1, 2)) and np.allclose(sp.vel_w_m_s, (0, 0.5, 0))
    assert sp.yaw_rad is None and sp.yaw_rate_rad_s == pytest.approx(-0.2)  # NED yaw rate (down) -> ENU (up)
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, IGNORE_YAW_RATE, pos=(1, 0, -2), vel=(0.5, 0, 0), acc=(0, 0, -1))
    assert np.allclose(sp.acc_w_m_s2, (0, 0, 1))  # acceleration feed-forward
    sp = _send(server, mav.MAV_FRAME_LOCAL_OFFSET_NED, POS_MASK, pos=(1.0, 0.0, -0.5))
    assert np.allclose(sp.pos_w_m, v.pos_w_m + (0.0, 1.0, 0.5))
    # body frames: turned by the heading (NED heading pi/2 - 0.3): 1 m forward = (cos 0.3, sin 0.3) ENU
    sp = _send(server, mav.MAV_FRAME_BODY_NED, POS_MASK, pos=(1.0, 0.0, 0.0))
    assert np.allclose(sp.pos_w_m, v.pos_w_m + (math.cos(0.3), math.sin(0.3), 0.0), atol=1e-3)
    sp = _send(server, mav.MAV_FRAME_BODY_NED, VEL_MASK | IGNORE_YAW, vel=(0.0, 1.0, 0.0))  # 1 m/s to the right
    assert np.allclose(sp.vel_w_m_s, (math.sin(0.3), -math.cos(0.3), 0.0), atol=1e-3)
    assert server.stats["unsupported_setpoints"] == 0 and server.stats["bad_values"] == 0
    assert v.autopilot.last_setpoint_t_s == v.t_s  # proof of life


@pytest.mark.parametrize(
    "frame,mask",
    [
        (mav.MAV_FRAME_LOCAL_NED, IGNORE_POS | IGNORE_VEL | IGNORE_YAW | IGNORE_YAW_RATE),  # acceleration only
        (mav.MAV_FRAME_LOCAL_NED, 0xFFF),  # everything ignored
        (mav.MAV_FRAME_LOCAL_NED, IGNORE_VEL | IGNORE_YAW_RATE | FORCE),  # force setpoint
        (mav.MAV_FRAME_LOCAL_NED, POS_MASK | 0x1000),  # unknown bit
        (mav.MAV_FRAME_GLOBAL_INT, POS_MASK),
        (mav.MAV_FRAME_LOCAL_ENU, POS_MASK),
        (mav.MAV_FRAME_BODY_FRD, POS_MASK),
    ],
)
def test_unsupported_masks_and_frames_are_ignored_and_counted(server, frame, mask):
    assert _send(server, frame, mask, pos=(1, 0, -2), acc=(0, 0, 1)) is None
    assert server.stats["unsupported_setpoints"] == 1 and server.v.autopilot.last_setpoint_t_s == -math.inf


def test_partial_masks_ignore_the_whole_group_as_px4_does(server):
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, 0x001 | IGNORE_ACC | IGNORE_YAW_RATE, pos=(5, 5, -5), vel=(1, 0, 0))
    assert sp.pos_w_m is None and np.allclose(sp.vel_w_m_s, (0, 1, 0))  # x ignored -> no position at all


def test_bad_values_are_ignored_and_counted(server):
    assert _send(server, mav.MAV_FRAME_LOCAL_NED, POS_MASK, pos=(math.nan, 0, -2)) is None
    assert _send(server, mav.MAV_FRAME_LOCAL_NED, VEL_MASK, vel=(1e6, 0, 0)) is None
    assert server.stats["bad_values"] == 2
    sp = _send(server, mav.MAV_FRAME_LOCAL_NED, POS_MASK, pos=(0, 0, -2), yaw=math.nan)  # NaN yaw: hold heading
    assert sp is not None and sp.yaw_rad is None
