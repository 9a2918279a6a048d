"""SITL MAVLink vehicle side over real UDP sockets, with a minimal pymavlink (MAVLink 2) peer."""

import math
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.mavlink_server import (
    enu_to_ned,
    flu_to_frd,
    param_decode,
    param_encode,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
)
from sitl.rotations import euler_zyx, matrix_to_euler_zyx, matrix_to_quat, quat_to_rot
from sitl.runner import RunnerOptions, start_in_thread


class Peer:
    """A ground station / companion: binds a free local UDP port, talks to whoever writes to it."""

    def __init__(self, sysid=245, compid=190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.remote = None
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.inbox = []

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def write(self, buf):
        self.sock.sendto(buf, self.remote)

    def raw(self, data: bytes):
        self.sock.sendto(data, self.remote)

    def pump(self, seconds=0.05):
        """Receive for ``seconds`` (0: only what is already there)."""
        end = time.monotonic() + seconds
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                if time.monotonic() >= end:
                    return
                time.sleep(0.002)
                continue
            self.remote = addr
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.inbox.append((time.monotonic(), m))

    def wait(self, mtype, cond=lambda m: True, timeout=5.0, fresh=False):
        """First matching message in arrival order (``fresh``: only ones arriving from now on);
        its arrival time is left in ``self.t_match``."""
        if fresh:
            self.inbox.clear()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for i, (t, m) in enumerate(self.inbox):
                if m.get_type() == mtype and cond(m):
                    del self.inbox[: i + 1]
                    self.t_match = t
                    return m
            self.inbox.clear()
            self.pump(0.02)
        raise AssertionError(f"no {mtype} within {timeout} s")

    def command(self, cmd, *params, target=(1, 1), confirmation=0):
        self.pump(0.0)  # drain first: a full socket buffer would drop the ACK
        p = list(params) + [math.nan] * (7 - len(params))
        self.mav.command_long_send(target[0], target[1], cmd, confirmation, *p)

    def ack(self, cmd, timeout=3.0):
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout).result

    def close(self):
        self.sock.close()


@pytest.fixture
def sitl():
    peers = [Peer(), Peer(sysid=246, compid=191)]
    opts = RunnerOptions(scenario=None, camera=False, endpoints=tuple(f"udpout:127.0.0.1:{p.port}" for p in peers))
    runner, thread, stop = start_in_thread(opts)
    for p in peers:
        p.wait("HEARTBEAT")
    yield runner, peers
    stop.set()
    thread.join(5.0)
    runner.close()
    for p in peers:
        p.close()


# ------------------------------------------------------------------ pure conversions
def test_ned_frd_conversion_round_trip_and_meaning():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q)), q, atol=1e-12)
        v = rng.normal(size=3)
        assert np.allclose(enu_to_ned(enu_to_ned(v)), v) and np.allclose(flu_to_frd(flu_to_frd(v)), v)
        # the quaternion conversion agrees with the vector conversions
        R_enu_flu = quat_to_rot(q)
        R_ned_frd = quat_to_rot(quat_enu_flu_to_ned_frd(q))
        assert np.allclose(enu_to_ned(R_enu_flu @ v), R_ned_frd @ flu_to_frd(v), atol=1e-12)
    # roll right-wing-down, pitch nose-up, yaw 0.3 rad east of north, in NED/FRD
    q_ned = matrix_to_quat(euler_zyx(0.2, 0.1, 0.3))
    roll, pitch, yaw = matrix_to_euler_zyx(quat_to_rot(quat_ned_frd_to_enu_flu(q_ned)))
    assert (roll, pitch, yaw) == pytest.approx((0.2, -0.1, math.pi / 2 - 0.3), abs=1e-9)
    assert np.allclose(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_param_bytewise_encoding():
    for v in (0, 1, 4, -7, 21196):
        wire = param_encode(v, "i")
        assert struct.pack("<f", wire) == struct.pack("<i", v)
        assert param_decode(wire, "i") == v
    assert param_encode(1.5, "f") == 1.5 and param_decode(1.5, "f") == 1.5


# ------------------------------------------------------------------ over UDP
def test_heartbeat_identity_and_telemetry(sitl):
    runner, (a, b) = sitl
    hb = a.wait("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert (hb.custom_mode >> 16) & 0xFF == 3  # POSCTL
    st = a.wait("SYS_STATUS")
    assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert st.onboard_control_sensors_health & st.onboard_control_sensors_present & mav.MAV_SYS_STATUS_SENSOR_GPS
    assert a.wait("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    lp = a.wait("LOCAL_POSITION_NED", fresh=True)
    assert lp.z == pytest.approx(-runner.vehicle.af.ground_clearance_m, abs=1e-3)
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "HOME_POSITION"):
        a.wait(name)
    imu = a.wait("HIGHRES_IMU", fresh=True)
    assert imu.zacc == pytest.approx(-9.81, abs=0.1)  # FRD at rest
    b.wait("HEARTBEAT")  # the second endpoint gets telemetry too
    a.wait("GIMBAL_DEVICE_ATTITUDE_STATUS")


def test_commands_are_acked_every_copy_and_unknown_is_unsupported(sitl):
    runner, (a, b) = sitl
    for _ in range(3):  # MAVSDK resends: every copy gets an ACK
        a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=_)
        assert a.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    assert a.wait("HEARTBEAT", lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    a.command(31010)  # MAV_CMD_USER_1 style: not implemented
    assert a.ack(31010) == mav.MAV_RESULT_UNSUPPORTED
    a.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)  # offboard without a setpoint stream
    assert a.ack(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_DENIED
    a.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4)  # AUTO.MISSION: not flown
    assert a.ack(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_UNSUPPORTED
    b.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    ack = b.wait("COMMAND_ACK", lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (246, 191)
    a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(7, 1))  # another system: ignored, no ACK
    with pytest.raises(AssertionError):
        a.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, timeout=0.5)
    assert runner.mavlink.stats["not_for_us"] >= 1 and not runner.vehicle.armed


def test_message_interval_and_request_message(sitl):
    runner, (a, _) = sitl
    a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HEARTBEAT, 50_000)  # 20 Hz
    assert a.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_ACCEPTED
    a.inbox.clear()
    a.pump(1.0)
    n = sum(1 for _, m in a.inbox if m.get_type() == "HEARTBEAT")
    assert 15 <= n <= 25
    a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert a.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_ACCEPTED
    a.pump(0.2)
    a.inbox.clear()
    a.pump(0.5)
    assert not any(m.get_type() == "ATTITUDE" for _, m in a.inbox)
    a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
    assert a.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_UNSUPPORTED
    a.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert a.ack(mav.MAV_CMD_REQUEST_MESSAGE) == mav.MAV_RESULT_ACCEPTED
    av = a.wait("AUTOPILOT_VERSION")
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    a.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION)
    info = a.wait("GIMBAL_MANAGER_INFORMATION")
    assert info.gimbal_device_id == 1 and info.get_srcComponent() == 1
    assert info.pitch_min == pytest.approx(-1.57, abs=1e-6) and info.pitch_max == pytest.approx(0.35, abs=1e-6)
    a.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION)
    assert a.wait("GIMBAL_DEVICE_INFORMATION").gimbal_device_id == 1


def test_param_protocol(sitl):
    runner, (a, _) = sitl
    a.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    pv = a.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv.param_value == 1.5 and pv.param_type == mav.MAV_PARAM_TYPE_REAL32
    assert runner.vehicle.autopilot.params["MIS_TAKEOFF_ALT"] == 1.5
    wire = param_encode(5, "i")
    a.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", wire, mav.MAV_PARAM_TYPE_INT32)
    pv = a.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.pack("<f", pv.param_value) == struct.pack("<f", wire) and pv.param_type == mav.MAV_PARAM_TYPE_INT32
    assert runner.vehicle.autopilot.params["COM_OBL_RC_ACT"] == 5
    a.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    pv = a.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")
    assert pv.param_value == 0.5
    a.mav.param_request_list_send(1, 1)
    first = a.wait("PARAM_VALUE")
    assert first.param_count == len(runner.vehicle.autopilot.params)
    a.pump(0.3)
    names = {m.param_id for _, m in a.inbox if m.get_type() == "PARAM_VALUE"} | {first.param_id}
    assert names == set(runner.vehicle.autopilot.params)
    a.inbox.clear()
    a.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    a.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", math.nan, mav.MAV_PARAM_TYPE_REAL32)
    pv = a.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv.param_value == 1.5  # NaN refused: the unchanged value comes back
    assert runner.mavlink.stats["unknown_params"] >= 1 and runner.mavlink.stats["bad_values"] >= 1


def test_timesync(sitl):
    """MAVLink TIMESYNC: a request has tc1 = 0 and ts1 = the requester's time (ns); the reply keeps ts1
    (so the requester can match it and measure the round trip) and puts the responder's time, the SITL's
    simulated clock in ns, in tc1. A message with tc1 != 0 is a reply: not answered."""
    runner, (a, _) = sitl
    v = runner.vehicle
    for ts1 in (123456789, 987654321012):
        a.mav.timesync_send(0, ts1)
        t_before = v.t_s
        ts = a.wait("TIMESYNC", lambda m, ts1=ts1: m.ts1 == ts1)
        t_after = v.t_s
        assert ts.ts1 == ts1  # echoed unchanged
        assert t_before - 0.05 <= ts.tc1 * 1e-9 <= t_after + 0.01  # the SITL's clock when it answered
        assert ts.get_srcSystem() == 1 and ts.get_srcComponent() == 1
    a.mav.timesync_send(5_000_000_000, 42)  # a reply from the peer: no answer
    with pytest.raises(AssertionError):
        a.wait("TIMESYNC", lambda m: m.ts1 == 42, timeout=0.5)


def test_malformed_and_out_of_range_input_is_ignored_and_counted(sitl):
    runner, (a, _) = sitl
    rng = np.random.default_rng(3)
    for _ in range(30):
        a.raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
    good = a.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *[math.nan] * 6).pack(a.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    a.raw(bytes(bad_crc))
    a.raw(good[:7])  # truncated
    a.mav.set_attitude_target_send(0, 1, 1, 7, [math.nan, 0, 0, 0], 0, 0, 0, 0.5)
    a.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 3.0)  # thrust out of range
    a.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], math.inf, 0, 0, 0.5)
    a.mav.set_attitude_target_send(0, 1, 1, 0b1000000, [1, 0, 0, 0], 0, 0, 0, 0.5)  # throttle ignored: unsupported
    a.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 1, math.nan, math.nan, math.nan, math.nan)
    a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 7)  # param1 must be 0 or 1
    assert a.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_DENIED
    a.wait("HEARTBEAT")  # still alive
    s = runner.mavlink.stats
    assert s["malformed"] >= 1 and s["bad_values"] >= 4 and s["unsupported_setpoints"] >= 1
    assert runner.vehicle.autopilot.setpoint is None and not runner.vehicle.armed
    assert s["handler_errors"] == 0


def test_gimbal_manager_control_and_setpoints(sitl):
    runner, (a, b) = sitl
    g = runner.vehicle.gimbal
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 245, 190, -1, -1, 0, 0, 0)
    assert a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == mav.MAV_RESULT_ACCEPTED
    st = a.wait("GIMBAL_MANAGER_STATUS", lambda m: m.primary_control_sysid == 245)
    assert st.primary_control_compid == 190 and st.gimbal_device_id == 1
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30.0, 0.0, math.nan, math.nan, 0, 0, 0)
    assert a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) == mav.MAV_RESULT_ACCEPTED
    assert g.angle_target_rad[0] == pytest.approx(math.radians(30.0))  # pitch down 30 deg = tilt +30 deg
    b.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 10.0, 0.0)  # b is not in control
    assert b.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) == mav.MAV_RESULT_DENIED
    a.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 0, -0.5, math.nan, math.nan, math.nan)
    a.pump(1.2)
    assert g.theta_rad[0] == pytest.approx(0.5, abs=0.01)
    st = a.wait("GIMBAL_DEVICE_ATTITUDE_STATUS", fresh=True)
    _, pitch, _ = matrix_to_euler_zyx(quat_to_rot(np.array(st.q)))
    assert pitch == pytest.approx(-0.5, abs=0.02) and st.gimbal_device_id == 1
    q_down = matrix_to_quat(euler_zyx(0.0, -0.2, 0.0))  # FRD pitch -0.2 rad
    a.mav.gimbal_manager_set_attitude_send(1, 1, 0, 0, list(q_down), math.nan, math.nan, math.nan)
    a.pump(0.3)
    assert g.angle_target_rad[0] == pytest.approx(0.2, abs=1e-6)
    a.mav.gimbal_manager_set_attitude_send(1, 1, 0, 0, [math.nan] * 4, 0.0, 0.3, 0.0)  # pitch up at 0.3 rad/s
    a.pump(0.3)
    assert g.rate_mode[0] and g.rate_target_rad_s[0] == pytest.approx(-0.3)


def _status(peer, primary):
    return peer.wait(
        "GIMBAL_MANAGER_STATUS", lambda m: (m.primary_control_sysid, m.primary_control_compid) == primary, fresh=True
    )


def test_gimbal_control_is_taken_over_by_another_controller_and_released(sitl):
    """Gimbal protocol v2 ownership: a second controller (a ground station on the other endpoint) takes
    the gimbal; the old one's setpoints are then ignored and counted; -3 releases (only the one in control)."""
    runner, (a, b) = sitl  # a: 245/190 (e.g. MAVSDK), b: 246/191 (another controller)
    g, stats = runner.vehicle.gimbal, runner.mavlink.stats
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 245, 190, 245, 190, 0, 0, 0)  # as MAVSDK's take_control
    assert a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == mav.MAV_RESULT_ACCEPTED
    _status(b, (245, 190))  # every endpoint sees who is in control
    b.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1, 0, 0, 0)  # -2: "set itself in control"
    assert b.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == mav.MAV_RESULT_ACCEPTED
    st = _status(a, (246, 191))
    assert (st.secondary_control_sysid, st.secondary_control_compid) == (245, 190)  # -1: left unchanged
    b.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 0, -0.4, math.nan, math.nan, math.nan)
    b.pump(0.2)
    assert g.angle_target_rad[0] == pytest.approx(0.4)
    n0 = stats["gimbal_not_in_control"]
    a.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 0, -0.1, math.nan, math.nan, math.nan)  # secondary: not obeyed
    q = list(matrix_to_quat(euler_zyx(0.0, -0.2, 0.0)))
    a.mav.gimbal_manager_set_attitude_send(1, 1, 0, 0, q, math.nan, math.nan, math.nan)
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -10.0, 0.0)
    assert a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) == mav.MAV_RESULT_DENIED
    assert g.angle_target_rad[0] == pytest.approx(0.4) and stats["gimbal_not_in_control"] == n0 + 3
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, -1, -1, 0, 0, 0)  # a is not in control: no-op
    assert a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == mav.MAV_RESULT_ACCEPTED
    _status(a, (246, 191))
    b.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, 0, 0, 0, 0, 0)  # b releases; nobody secondary
    assert b.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == mav.MAV_RESULT_ACCEPTED
    st = _status(a, (0, 0))
    assert (st.secondary_control_sysid, st.secondary_control_compid) == (0, 0)
    a.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 0, -0.1, math.nan, math.nan, math.nan)  # nobody in control
    a.pump(0.2)
    assert g.angle_target_rad[0] == pytest.approx(0.1)
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 245, 190, -1, -1, 0, 0, 0)
    a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)
    _status(b, (245, 190))
    a.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 0, 0, -1, -1, 0, 0, 0)  # 0: no one in control
    a.ack(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)
    _status(b, (0, 0))
    assert stats["gimbal_not_in_control"] == n0 + 3 and stats["handler_errors"] == 0


def _level_q_ned(runner):
    """Level attitude at the vehicle's current heading, as a MAVLink (NED/FRD) quaternion."""
    _, _, yaw = matrix_to_euler_zyx(quat_to_rot(quat_enu_flu_to_ned_frd(runner.vehicle.q_wb)))
    return list(matrix_to_quat(euler_zyx(0.0, 0.0, yaw)))


@pytest.mark.slow
def test_offboard_loss_failsafe_over_pymavlink(sitl):
    runner, (a, _) = sitl
    hover = runner.vehicle.af.hover_thrust
    a.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HEARTBEAT, 20_000)  # 50 Hz mode feedback
    a.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL)
    a.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    a.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    a.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert a.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    a.command(mav.MAV_CMD_NAV_TAKEOFF)
    assert a.ack(mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
    a.wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16) | (3 << 24), timeout=10.0)  # AUTO.LOITER
    q = _level_q_ned(runner)
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:  # proof of life before the switch
        a.mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, hover)
        a.pump(0.05)
    a.command(mav.MAV_CMD_DO_SET_MODE, 1 | 128, 6, 0)
    assert a.ack(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    a.wait("HEARTBEAT", lambda m: (m.custom_mode >> 16) & 0xFF == 6)
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        a.mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, hover)
        a.pump(0.05)
    a.mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, hover)
    t_stop = time.monotonic()
    z_stop = -a.wait("LOCAL_POSITION_NED", fresh=True).z
    hb = a.wait("HEARTBEAT", lambda m: (m.custom_mode >> 16) & 0xFF != 6, timeout=3.0)
    t_left = a.t_match
    loss = runner.vehicle.autopilot.params["COM_OF_LOSS_T"]
    assert t_left - t_stop <= loss + 0.2
    assert (hb.custom_mode >> 16) & 0xFF == 3  # COM_OBL_RC_ACT 0: position hold
    zs = []
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        zs.append(-a.wait("LOCAL_POSITION_NED", fresh=True).z)
    dz = max(abs(z - z_stop) for z in zs)
    print(f"offboard loss: mode left OFFBOARD {t_left - t_stop:.3f} s after the last setpoint, max |dz| {dz:.3f} m")
    assert dz < 0.3
    assert runner.vehicle.autopilot.failsafe_count == 1


def test_pan_tilt_gimbal_over_mavlink_in_lockstep():
    import dataclasses

    from sitl.airframe import GimbalJointSpec, load_airframe
    from sitl.mavlink_server import MavlinkServer
    from sitl.vehicle import SimVehicle

    af = load_airframe()
    pan = GimbalJointSpec("pan", -1.5, 1.5, 3.0, 20.0)
    af = dataclasses.replace(af, gimbal=dataclasses.replace(af.gimbal, joints=(pan, *af.gimbal.joints)))
    v = SimVehicle(af, rng=np.random.default_rng(0), start_pos_w_m=(0, 0, 2), start_yaw_rad=0.3, in_air=True)
    peer = Peer()
    server = MavlinkServer(v, [f"udpout:127.0.0.1:{peer.port}"])

    def run(seconds):
        for _ in range(round(seconds / 0.004)):
            v.step(0.004)
            server.service()
            peer.pump(0.0)

    try:
        run(0.1)
        peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION)
        run(0.1)
        info = peer.wait("GIMBAL_MANAGER_INFORMATION", timeout=0.5)
        assert info.cap_flags & mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS
        assert (info.yaw_min, info.yaw_max) == pytest.approx((-1.5, 1.5))
        # yaw 0.4 rad to the right in the vehicle frame = pan -0.4 rad (pan positive = left)
        peer.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 0, -0.3, 0.4, math.nan, math.nan)
        run(1.5)
        peer.inbox.clear()
        run(0.2)
        assert v.gimbal_angles_rad == pytest.approx([-0.4, 0.3], abs=2e-3)
        c = v.R_w_c[:, 0]  # view direction: heading 0.3 - 0.4 rad (ENU), 0.3 rad down
        assert math.atan2(c[1], c[0]) == pytest.approx(0.3 - 0.4, abs=0.01) and c[2] < 0
        st = peer.wait("GIMBAL_DEVICE_ATTITUDE_STATUS", timeout=0.1)
        _, pitch, yaw = matrix_to_euler_zyx(quat_to_rot(np.array(st.q)))
        assert (pitch, yaw) == pytest.approx((-0.3, 0.4), abs=0.01)
        # yaw lock: an earth-frame yaw (NED, from north): north-east (pi/4) -> pan = -(pi/4 - yaw_ned)
        yaw_ned = math.pi / 2 - 0.3
        peer.mav.gimbal_manager_set_pitchyaw_send(
            1, 1, mav.GIMBAL_MANAGER_FLAGS_YAW_LOCK, 0, -0.3, math.pi / 4, math.nan, math.nan
        )
        run(1.0)
        assert v.gimbal.angle_target_rad[0] == pytest.approx(-(math.pi / 4 - yaw_ned), abs=1e-3)
        c = v.R_w_c[:, 0]
        assert math.atan2(c[1], c[0]) == pytest.approx(math.pi / 4, abs=0.01)  # ENU heading of north-east
    finally:
        server.close()
        peer.close()


def test_weird_values_in_every_handled_message_never_break_the_server():
    from sitl.mavlink_server import MavlinkServer
    from sitl.vehicle import SimVehicle

    v = SimVehicle(rng=np.random.default_rng(0), start_pos_w_m=(0, 0, 2), in_air=True)
    peer = Peer()
    server = MavlinkServer(v, [f"udpout:127.0.0.1:{peer.port}"])
    rng = np.random.default_rng(7)
    weird = [math.nan, math.inf, -math.inf, 0.0, -1.0, 1.0, 1e9, -1e9, 21196.0, 6.0, 4.0, 128.0]

    def w():
        return float(rng.choice(weird))

    try:
        for _ in range(5):  # learn the peer's address
            v.step(0.004)
            server.service()
        peer.pump(0.05)
        cmds = [400, 22, 21, 176, 511, 512, 520, 1000, 1001, 31010, 246]
        for _ in range(300):
            k = int(rng.integers(0, 8))
            if k == 0:
                peer.mav.command_long_send(1, 1, int(rng.choice(cmds)), 0, *(w() for _ in range(7)))
            elif k == 1:
                x, y = (int(rng.integers(-(2**31), 2**31)) for _ in range(2))
                peer.mav.command_int_send(1, 1, 0, int(rng.choice(cmds)), 0, 0, w(), w(), w(), w(), x, y, w())
            elif k == 2:
                q = [w() for _ in range(4)]
                peer.mav.set_attitude_target_send(0, 1, 1, int(rng.integers(0, 256)), q, w(), w(), w(), w())
            elif k == 3:
                name = bytes(rng.integers(1, 256, int(rng.integers(1, 16)), dtype=np.uint8))
                peer.mav.param_set_send(1, 1, name, w(), int(rng.integers(0, 12)))
            elif k == 4:
                peer.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", int(rng.integers(-5, 100)))
            elif k == 5:
                peer.mav.gimbal_manager_set_attitude_send(1, 1, int(rng.integers(0, 64)), int(rng.integers(0, 256)),
                                                          [w() for _ in range(4)], w(), w(), w())  # fmt: skip
            elif k == 6:
                peer.mav.gimbal_manager_set_pitchyaw_send(1, 1, int(rng.integers(0, 64)), int(rng.integers(0, 3)),
                                                          w(), w(), w(), w())  # fmt: skip
            else:
                peer.mav.timesync_send(int(rng.integers(0, 2)), int(rng.integers(0, 2**62)))
            v.step(0.004)
            server.service()
        peer.pump(0.1)
        assert server.stats["handler_errors"] == 0
        assert server.stats["messages"] >= 300
        assert np.all(np.isfinite(v.x)) and np.all(np.isfinite(v.gimbal_angles_rad))
        assert np.all(v.gimbal.lo <= v.gimbal_angles_rad) and np.all(v.gimbal_angles_rad <= v.gimbal.hi)
        assert all(math.isfinite(val) for val in v.autopilot.params.values())
    finally:
        server.close()
        peer.close()
