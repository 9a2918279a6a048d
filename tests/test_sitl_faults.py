"""SITL fault injection (``sitl/faults.py``): the grammar and YAML form, and that every fault kind really happens
on the SITL's simulated clock, seen from outside (a raw UDP / pymavlink peer, a camera socket client, the
ground-truth log). Times in these tests are simulated seconds; the runner's clock is read from
``runner.vehicle.t_s`` when a datagram arrives, so the checks hold on a loaded machine."""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
import zlib

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.autopilot import px4_custom_mode
from sitl.camera_server import HEADER, CameraServer, corrupt_frame, encode_frame
from sitl.faults import FaultError, FaultSchedule, make_fault, nan_value, parse_fault_spec
from sitl.mavlink_server import corrupt_message
from sitl.objects import Dash, GroundRobot, StaticMotion, with_dashes
from sitl.runner import RunnerOptions, SitlRunner, start_in_thread
from sitl.scenario import ScenarioError, load_scenario

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

#: s (simulated) a message sent just before a window may be stamped late on arrival: the peer reads the runner's
#: clock when it gets the datagram, 75 ms of wall clock later at speed 2 if the test thread is kept waiting
ARRIVAL_MARGIN_S = 0.15


# ------------------------------------------------------------------ helpers
class Peer:
    """A companion on a free local UDP port; records (runner clock at arrival, message)."""

    def __init__(self, clock):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.remote = None
        self.clock = clock
        self.mav = mav.MAVLink(self, srcSystem=245, srcComponent=190)
        self.mav.robust_parsing = True
        self.log: list[tuple[float, object]] = []

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def write(self, buf):
        if self.remote is not None:
            self.sock.sendto(buf, self.remote)

    def pump(self, seconds=0.01):
        end = time.monotonic() + seconds
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                if time.monotonic() >= end:
                    return
                time.sleep(0.001)
                continue
            self.remote = addr
            t = self.clock()
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.log.append((t, m))

    def arm(self):
        self.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)

    def of_type(self, mtype):
        return [(t, m) for t, m in self.log if m.get_type() == mtype]

    def close(self):
        self.sock.close()


def _stamp_s(m) -> float:
    """The message's own time stamp (s since the autopilot's boot)."""
    return m.time_boot_ms * 1e-3 if hasattr(m, "time_boot_ms") else m.time_usec * 1e-6


def _fly(faults, until_s, scenario=None, speed=2.0, during=None):
    """Run the SITL in a thread with one peer until ``until_s`` (simulated); ``during(t, peer, runner)`` is called
    between pumps. Returns (runner, peer) after stopping."""
    specs = tuple(parse_fault_spec(s) for s in faults)
    holder = {}
    peer = Peer(lambda: holder["runner"].vehicle.t_s)
    opts = RunnerOptions(scenario=scenario, camera=False, endpoints=(f"udpout:127.0.0.1:{peer.port}",),
                         speed=speed, faults=specs, seed=1)  # fmt: skip
    runner, thread, stop = start_in_thread(opts)
    holder["runner"] = runner
    try:
        deadline = time.monotonic() + 30.0
        while runner.vehicle.t_s < until_s and time.monotonic() < deadline:
            peer.pump(0.005)
            if during is not None:
                during(runner.vehicle.t_s, peer, runner)
        peer.pump(0.02)
    finally:
        stop.set()
        thread.join(5.0)
        runner.lost = [(ep.rx_lost, ep.tx_lost) for ep in runner.mavlink.endpoints]  # datagrams lost to faults
        runner.close()
        peer.close()
    assert runner.vehicle.t_s >= until_s, "the SITL did not get there in 30 s"
    return runner, peer


def _in_air_scenario(tmp_path, name="air", extra: str = "") -> str:
    p = tmp_path / f"{name}.yaml"
    p.write_text(
        "world: {extent_m: [-6.0, 6.0, -6.0, 6.0], m_per_px: 0.02}\n"
        "object: {motion: {type: static, position_m: [0.0, 0.0]}}\n"
        "vehicle: {position_m: [-3.0, 0.0, 1.0], yaw_rad: 0.0}\n"
        "duration_s: 30.0\n" + extra
    )
    return str(p)


# ------------------------------------------------------------------ grammar and YAML
def test_cli_grammar_parses_every_kind_with_defaults():
    f = parse_fault_spec("link_drop@20+2")
    assert (f.kind, f.t_s, f.duration_s, f.end_s, f.params) == ("link_drop", 20.0, 2.0, 22.0, {"endpoint": None})
    assert parse_fault_spec("telemetry_loss@1.5+0.25:endpoint=1").params == {"endpoint": 1}
    g = parse_fault_spec("gcs_mode_switch@30:mode=hold")
    assert (g.duration_s, g.params) == (0.0, {"mode": "AUTO.LOITER", "restore": False})
    g = parse_fault_spec("gcs_mode_switch@30+5:mode=POSCTL,restore=true")
    assert g.params == {"mode": "POSCTL", "restore": True} and g.end_s == 35.0
    n = parse_fault_spec("telemetry_nan@12+1.5:messages=attitude|ODOMETRY,values=nan")
    assert n.params == {"values": "nan", "messages": ("ATTITUDE", "ODOMETRY")}
    assert len(parse_fault_spec("telemetry_nan@0+1").params["messages"]) == 6
    o = parse_fault_spec("object_leaves@5+4:distance_m=10,heading_rad=1.57")
    assert o.params == {"distance_m": 10.0, "speed_m_s": 4.0, "heading_rad": 1.57}
    assert parse_fault_spec("camera_corrupt@0+1").params == {"mode": "mixed"}
    for kind in ("camera_stall", "object_occluded", "imu_dropout", "autopilot_reboot"):
        assert parse_fault_spec(f"{kind}@3+1").params == {}


@pytest.mark.parametrize(
    "spec,words",
    [
        ("link_drop", "expected KIND@T"),
        ("bogus@1+1", "kind must be one of"),
        ("link_drop@x+2", "t_s must be a finite number >= 0, got 'x'"),
        ("link_drop@-1+2", "t_s must be"),
        ("link_drop@2", "duration_s is required"),
        ("link_drop@2+0", "duration_s must be a positive number"),
        ("link_drop@2+nan", "duration_s must be"),
        ("link_drop@1+1:foo=2", "foo is not a parameter of link_drop"),
        ("link_drop@1+1:endpoint", "is not KEY=VALUE"),
        ("link_drop@1+1:endpoint=-1", "endpoint must be an endpoint index"),
        ("gcs_mode_switch@3", "mode is required"),
        ("gcs_mode_switch@3:mode=FLY", "mode must be one of"),
        ("gcs_mode_switch@3:mode=POSCTL,restore=true", "must be > 0 with restore"),
        ("gcs_mode_switch@3:mode=POSCTL,restore=maybe", "restore must be true or false"),
        ("telemetry_nan@1+1:messages=FOO", "messages has 'FOO'"),
        ("telemetry_nan@1+1:values=zero", "values must be one of"),
        ("camera_corrupt@1+1:mode=zap", "mode must be one of"),
        ("object_leaves@1+1:distance_m=-3", "distance_m must be a positive number"),
    ],
)
def test_bad_specs_give_one_line_naming_the_key(spec, words):
    with pytest.raises(FaultError) as e:
        parse_fault_spec(spec)
    msg = str(e.value)
    assert msg.startswith(f"--fault {spec!r}: ") and words in msg and "\n" not in msg


def test_same_kind_faults_must_not_overlap():
    a, b = parse_fault_spec("link_drop@1+2"), parse_fault_spec("link_drop@2.5+1")
    with pytest.raises(FaultError, match="two link_drop faults overlap"):
        FaultSchedule([a, b])
    s = FaultSchedule([parse_fault_spec("link_drop@3+1"), a, parse_fault_spec("telemetry_loss@1.5+1")])
    assert [f.t_s for f in s] == [1.0, 1.5, 3.0]  # back to back and other kinds may overlap
    assert [f.kind for f in s.active(1.7)] == ["link_drop", "telemetry_loss"] and s.active(3.0)[0].t_s == 3.0


def test_scenario_yaml_faults_mapping_and_string_forms(tmp_path):
    path = _in_air_scenario(
        tmp_path, extra=("faults:\n  - {kind: link_drop, t_s: 2.0, duration_s: 0.5, endpoint: 0}\n"
                         "  - gcs_mode_switch@3:mode=POSCTL\n"
                         "  - {kind: telemetry_nan, t_s: 1, duration_s: 1, messages: [ATTITUDE], values: inf}\n"),
    )  # fmt: skip
    sc = load_scenario(path)
    assert [(f.kind, f.t_s, f.duration_s) for f in sc.faults] == [
        ("link_drop", 2.0, 0.5), ("gcs_mode_switch", 3.0, 0.0), ("telemetry_nan", 1.0, 1.0)
    ]  # fmt: skip
    assert sc.faults[0].params == {"endpoint": 0} and sc.faults[2].params["messages"] == ("ATTITUDE",)
    assert load_scenario("ellipse").faults == ()  # off unless named


@pytest.mark.parametrize(
    "faults,words",
    [
        ("faults: {kind: link_drop}\n", "faults must be a list"),
        ("faults:\n  - 3\n", "faults[0] must be a mapping"),
        ("faults:\n  - {kind: link_drop, t_s: 1.0, duration_s: -1}\n", "faults[0].duration_s must be a positive"),
        ("faults:\n  - {kind: link_drop, t_s: 1.0, duration_s: 1, when: now}\n", "faults[0].when is not a parameter"),
        ("faults:\n  - {kind: gcs_mode_switch, t_s: 1.0, mode: 7}\n", "faults[0].mode must be one of"),
        ("faults:\n  - link_drop@1+1\n  - imu_dropout@x+1\n", "faults[1]: t_s must be"),
        ("faults:\n  - link_drop@1+1\n  - link_drop@1.5+1\n", "two link_drop faults overlap"),
    ],
)
def test_bad_yaml_faults_give_a_scenario_error_naming_the_key(tmp_path, faults, words):
    path = _in_air_scenario(tmp_path, "bad", faults)
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    assert str(e.value).startswith("scenario bad.yaml: ") and words in str(e.value) and "\n" not in str(e.value)


def test_cli_bad_fault_exits_2_with_one_line(capsys):
    from sitl.cli import main

    assert main(["--scenario", "none", "--no-camera", "--fault", "link_drop@x+1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("slot-sitl: --fault 'link_drop@x+1': t_s") and err.count("\n") == 1
    assert "Traceback" not in err
    assert main(["--scenario", "none", "--no-camera", "--gcs-port", "0", "--fault", "camera_stall@1+1"]) == 2
    assert "needs the camera" in capsys.readouterr().err
    assert main(["--scenario", "none", "--gcs-port", "0", "--fault", "link_drop@1+1:endpoint=1"]) == 2
    assert "endpoint 1 does not exist" in capsys.readouterr().err


def test_cli_fault_runs_and_is_logged(tmp_path, capsys):
    from sitl.cli import main

    log = tmp_path / "gt.jsonl"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    try:
        rc = main(["--scenario", "none", "--companion-port", str(port), "--gcs-port", "0", "--duration", "0.3",
                   "--speed", "4", "--log", str(log), "--fault", "link_drop@0.1+0.1"])  # fmt: skip
    finally:
        sock.close()
    assert rc == 0, capsys.readouterr().err
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert lines[0]["header"]["faults"] == [{"kind": "link_drop", "t_s": 0.1, "duration_s": 0.1,
                                             "params": {"endpoint": None}}]  # fmt: skip
    events = [(r["fault"]["event"], r["fault"]["t_s"]) for r in lines if "fault" in r]
    assert [e for e, _ in events] == ["start", "end"]
    assert events[0][1] == pytest.approx(0.1, abs=0.0041) and events[1][1] == pytest.approx(0.2, abs=0.0041)


# ------------------------------------------------------------------ pure parts
def test_dash_profile_leaves_and_comes_back():
    d = Dash(2.0, 6.0, math.pi / 2, distance_m=6.0, speed_m_s=4.0)  # out 1.5 s, wait 1 s, back 1.5 s
    u = np.array([0.0, 1.0])
    for t, dist, rate in [(1.9, 0, 0), (2.5, 2.0, 4), (3.5, 6.0, 0), (4.0, 6.0, 0), (5.0, 4.0, -4), (6.0, 0, 0)]:
        off, v = d.offset(t)
        assert off == pytest.approx(dist * u, abs=1e-9) and v == pytest.approx(rate * u, abs=1e-9), t
    short = Dash(0.0, 1.0, 0.0, distance_m=10.0, speed_m_s=4.0)  # too short: a triangle peaking at 2 m
    assert short.offset(0.5)[0] == pytest.approx([2.0, 0.0])
    robot = GroundRobot(motion=StaticMotion((1.0, 2.0), 0.3))
    moved = with_dashes(robot, [d])
    assert with_dashes(robot, []) is robot
    assert moved.position_w_m(3.5) == pytest.approx([1.0, 8.0, 0.1]) and moved.yaw_rad(3.5) == 0.3
    assert moved.position_w_m(7.0) == pytest.approx(robot.position_w_m(7.0))
    assert moved.velocity_w_m_s(2.5) == pytest.approx([0.0, 4.0, 0.0])


def test_telemetry_corruption_values_are_nan_inf_and_absurd_in_turn():
    assert math.isnan(nan_value(0, "mixed")) and nan_value(1, "mixed") == math.inf and nan_value(2, "mixed") == 1e9
    assert nan_value(4, "mixed") == -math.inf and nan_value(1, "absurd") == -1e9 and math.isnan(nan_value(5, "nan"))
    msg = mav.MAVLink_attitude_quaternion_message(1234, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0, 0.0, 0.0, 0.0])
    corrupt_message(msg, 2, "mixed")
    assert msg.time_boot_ms == 1234 and msg.repr_offset_q == [0.0] * 4
    assert [msg.q1, msg.q2, msg.q3, msg.q4, msg.rollspeed] == [1e9, -1e9, 1e9, -1e9, 1e9]
    gpi = mav.MAVLink_global_position_int_message(5, 473977420, 85455940, 488000, 0, 0, 0, 0, 9000)
    corrupt_message(gpi, 0, "nan")
    assert gpi.lat == 1_800_000_000 and gpi.hdg == 65534
    assert mav.MAVLink(None).decode(bytearray(gpi.pack(mav.MAVLink(None)))).lat == 1_800_000_000  # packs, decodes


def test_corrupted_frames_break_exactly_the_check_the_protocol_names():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(300, 9000, (48, 64), dtype=np.uint16)
    good = encode_frame(7, 1.0, rgb, depth, (457.0, 457.0, 31.5, 23.5))
    payload_len = 48 * 64 * 5

    def fields(frame):
        return HEADER.unpack(frame[:64])

    noise = corrupt_frame(good, "noise", np.random.default_rng(1))
    assert noise == corrupt_frame(good, "noise", np.random.default_rng(1))  # seeded: reproducible
    assert len(noise) == len(good) and zlib.crc32(noise[64:]) == fields(noise)[-1] and noise[64:] != good[64:]
    crc = corrupt_frame(good, "crc", np.random.default_rng(2))
    assert len(crc) == len(good) and zlib.crc32(crc[64:]) != fields(crc)[-1] and fields(crc) == fields(good)
    size = corrupt_frame(good, "size", np.random.default_rng(3))
    w, h, rgb_len = fields(size)[5], fields(size)[6], fields(size)[13]
    assert (w, h) == (65, 48) and rgb_len != w * h * 3 and size[64:] == good[64:]
    trunc = corrupt_frame(good, "truncated", np.random.default_rng(4))
    assert trunc[:64] == good[:64] and len(trunc) == 64 + payload_len // 2


def test_camera_server_sends_corrupted_frames_to_clients():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(300, 9000, (24, 32), dtype=np.uint16)
    with CameraServer(457.0, 457.0, 15.5, 11.5, port=0) as server:
        c = socket.create_connection(("127.0.0.1", server.port), timeout=2.0)
        t_end = time.monotonic() + 2.0
        while server.n_clients < 1:
            assert time.monotonic() < t_end
            time.sleep(0.005)
        try:
            for mode in ("crc", "size", "truncated", None):
                sent = server.stats()["clients"][0]["sent"]
                server.publish(0.5, rgb, depth, corrupt=mode, rng=np.random.default_rng(9))
                while server.stats()["clients"][0]["sent"] == sent:  # one frame at a time: none replaced
                    assert time.monotonic() < t_end + 3.0
                    time.sleep(0.002)
            data = bytearray()
            want = 3 * (64 + 24 * 32 * 5) + 64 + 24 * 32 * 5 // 2
            while len(data) < want:
                data += c.recv(65536)
        finally:
            c.close()
    n = 24 * 32 * 5
    f1, f2 = HEADER.unpack(data[:64]), HEADER.unpack(data[64 + n : 128 + n])
    assert zlib.crc32(data[64 : 64 + n]) != f1[-1]  # crc: mismatch
    assert f2[13] != f2[5] * f2[6] * 3  # size: inconsistent header
    at = 2 * (64 + n)
    f3 = HEADER.unpack(data[at : at + 64])
    assert f3[-1] == zlib.crc32(rgb.tobytes() + depth.astype("<u2").tobytes())  # truncated: true header ...
    assert zlib.crc32(data[at + 64 : at + 64 + n]) != f3[-1]  # ... but the payload runs into the next frame
    assert data[at + 64 + n // 2 : at + 68 + n // 2] == b"SLCF"


# ------------------------------------------------------------------ MAVLink faults, seen by a peer
def test_link_drop_silences_both_directions():
    def during(t, peer, runner):
        if 0.7 < t < 1.5 and int(t * 100) % 5 == 0:  # ARM, again and again, while the link is down
            peer.arm()

    runner, peer = _fly(["link_drop@0.6+1.0"], until_s=2.0, during=during)
    assert not [t for t, _ in peer.log if ARRIVAL_MARGIN_S + 0.6 < t < 1.595], "messages arrived during the drop"
    stamps = [_stamp_s(m) for _, m in peer.log if hasattr(m, "time_boot_ms") or hasattr(m, "time_usec")]
    assert any(s < 0.6 for s in stamps) and any(s >= 1.6 for s in stamps)
    assert not [s for s in stamps if 0.6 <= s < 1.599]  # time_boot_ms is truncated: 1599 ms at t = 1.6 s
    assert not peer.of_type("COMMAND_ACK") and not runner.vehicle.armed  # nothing got through, nothing queued
    assert runner.lost[0][0] > 0 and runner.lost[0][1] > 0


def test_telemetry_loss_is_one_way():
    seen = {}

    def during(t, peer, runner):
        if 0.9 < t < 1.2 and "arm" not in seen:
            peer.arm()
            seen["arm"] = t
        if 1.3 < t < 1.5:
            seen["armed_in_window"] = runner.vehicle.armed

    _, peer = _fly(["telemetry_loss@0.6+1.0"], until_s=2.0, during=during)
    assert not [t for t, _ in peer.log if ARRIVAL_MARGIN_S + 0.6 < t < 1.595], "telemetry arrived during the loss"
    stamps = [_stamp_s(m) for _, m in peer.log if hasattr(m, "time_boot_ms") or hasattr(m, "time_usec")]
    assert not [s for s in stamps if 0.6 <= s < 1.599] and any(s >= 1.6 for s in stamps)
    assert seen.get("armed_in_window") is True  # the uplink worked: ARM obeyed while nothing came down
    assert not peer.of_type("COMMAND_ACK")  # its ACK was lost with the downlink
    hb = [m for t, m in peer.of_type("HEARTBEAT") if t >= 1.6]
    assert hb and hb[-1].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_imu_dropout_stops_highres_imu_only():
    _, peer = _fly(["imu_dropout@0.5+0.8"], until_s=1.8)
    imu = [_stamp_s(m) for _, m in peer.of_type("HIGHRES_IMU")]
    att = [_stamp_s(m) for _, m in peer.of_type("ATTITUDE")]
    assert any(s < 0.5 for s in imu) and any(s >= 1.3 for s in imu)
    assert not [s for s in imu if 0.5 <= s < 1.299]
    assert len([s for s in att if 0.55 <= s < 1.25]) >= 20  # 50 Hz ATTITUDE goes on


def test_telemetry_nan_puts_nan_inf_and_absurd_values_in_state_messages():
    _, peer = _fly(["telemetry_nan@0.5+0.6"], until_s=1.5)
    fields = {"ATTITUDE": ("roll", "pitch", "yaw", "rollspeed"), "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vz"),
              "ATTITUDE_QUATERNION": ("q1", "q2", "q3", "q4"), "ODOMETRY": ("x", "z", "vx"),
              "HIGHRES_IMU": ("xacc", "zacc", "xgyro")}  # fmt: skip
    kinds = set()
    for mtype, names in fields.items():
        msgs = peer.of_type(mtype)
        inside = [m for _, m in msgs if 0.5 <= _stamp_s(m) < 1.099]  # stamps truncate: 1.1 s reads 1.099999
        outside = [m for _, m in msgs if not 0.499 <= _stamp_s(m) < 1.1]
        assert inside and outside, mtype
        for m in inside:
            for n in names:
                v = getattr(m, n)
                assert not math.isfinite(v) or abs(v) >= 1e8, (mtype, n, v)
                kinds.add("nan" if math.isnan(v) else "inf" if math.isinf(v) else "absurd")
        for m in outside:
            assert all(math.isfinite(getattr(m, n)) and abs(getattr(m, n)) < 100 for n in names), (mtype, m)
    assert kinds == {"nan", "inf", "absurd"}
    gpi = [m for _, m in peer.of_type("GLOBAL_POSITION_INT") if 0.5 <= _stamp_s(m) < 1.099]
    assert gpi and all(m.lat == 1_800_000_000 for m in gpi)


def test_autopilot_reboot_in_the_air_goes_silent_then_boots_again(tmp_path):
    sent = []

    def during(t, peer, runner):
        if 0.2 < t < 0.3 and not sent:  # a setting the reboot forgets: HIGHRES_IMU off
            peer.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mav.MAVLINK_MSG_ID_HIGHRES_IMU, -1, 0, 0, 0, 0, 0)  # fmt: skip
            sent.append(t)

    runner, peer = _fly(["autopilot_reboot@0.6+0.8"], until_s=2.2, scenario=_in_air_scenario(tmp_path),
                        during=during)  # fmt: skip
    assert not [t for t, _ in peer.log if ARRIVAL_MARGIN_S + 0.6 < t < 1.395], "messages during the reboot"
    before = [m for t, m in peer.of_type("HEARTBEAT") if t < 0.6]
    after = [(t, m) for t, m in peer.log if t >= 1.4]
    assert before and before[-1].custom_mode == px4_custom_mode("AUTO.LOITER")
    assert after[0][1].get_seq() == 0  # a new MAVLink state
    att = [(t, m) for t, m in after if m.get_type() == "ATTITUDE"]
    assert att[0][1].time_boot_ms < 50 and att[-1][1].time_boot_ms == pytest.approx((att[-1][0] - 1.4) * 1e3, abs=30)
    hb = [m for t, m in after if m.get_type() == "HEARTBEAT"]
    assert hb and hb[0].custom_mode == px4_custom_mode("POSCTL") and hb[0].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    imu_t = [t for t, m in peer.of_type("HIGHRES_IMU")]
    assert not [t for t in imu_t if 0.35 < t < 1.4] and [t for t in imu_t if t >= 1.4]  # interval reset by the boot
    assert runner.vehicle.armed and runner.vehicle.pos_w_m[2] == pytest.approx(1.0, abs=0.1)  # held, still flying


# ------------------------------------------------------------------ mode switch and the ground-truth log
def test_gcs_mode_switch_and_fault_events_in_the_ground_truth(tmp_path):
    log = tmp_path / "gt.jsonl"
    specs = ("gcs_mode_switch@0.3+0.5:mode=POSCTL,restore=true", "link_drop@0.2+0.3", "gcs_mode_switch@0.9:mode=LAND")
    opts = RunnerOptions(scenario=_in_air_scenario(tmp_path), camera=False, endpoints=(), speed=5.0,
                         duration_s=1.0, log_path=log, faults=tuple(parse_fault_spec(s) for s in specs))  # fmt: skip
    with SitlRunner(opts) as runner:
        runner.run()
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert [f["kind"] for f in lines[0]["header"]["faults"]] == ["link_drop", "gcs_mode_switch", "gcs_mode_switch"]
    ev = [r["fault"] for r in lines if "fault" in r]
    got = [(e["kind"], e["event"], round(e["t_s"], 2), e.get("mode"), e.get("result")) for e in ev]
    assert got == [
        ("link_drop", "start", 0.2, None, None),
        ("gcs_mode_switch", "start", 0.3, "POSCTL", "ACCEPTED"),
        ("link_drop", "end", 0.5, None, None),
        ("gcs_mode_switch", "end", 0.8, "AUTO.LOITER", "ACCEPTED"),
        ("gcs_mode_switch", "start", 0.9, "AUTO.LAND", "ACCEPTED"),
        ("gcs_mode_switch", "end", 0.9, None, None),
    ]
    assert all(abs(e["t_s"] - e["scheduled_t_s"] - (e["duration_s"] if e["event"] == "end" else 0)) <= 0.0041
               for e in ev)  # fmt: skip
    assert ev[1]["params"] == {"mode": "POSCTL", "restore": True}
    rows = [r for r in lines if "t_s" in r and "mode" in r]
    for r in rows:
        t = r["t_s"]
        if 0.305 < t < 0.795:
            assert r["mode"] == "POSCTL", t
        elif t < 0.295 or 0.805 < t < 0.895:
            assert r["mode"] == "AUTO.LOITER", t
        elif t > 0.905:
            assert r["mode"] == "AUTO.LAND", t
        assert ("link_drop" in r["faults_active"]) == (0.2 <= t < 0.5) or abs(t - 0.2) < 0.005 or abs(t - 0.5) < 0.005


def test_no_faults_no_trace(tmp_path):
    log = tmp_path / "gt.jsonl"
    opts = RunnerOptions(scenario=None, camera=False, endpoints=(), speed=5.0, duration_s=0.2, log_path=log)
    with SitlRunner(opts) as runner:
        runner.run()
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert "faults" not in lines[0]["header"] and all("faults_active" not in r and "fault" not in r for r in lines)


# ------------------------------------------------------------------ camera and object faults, seen by a camera client
def _read_exact(sock, n):
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return bytes(buf)


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    """One SITL run with camera and object faults and a camera client reading every frame it can.
    The vehicle hovers 3 m west of a static object at 1 m altitude, looking at it (object in view)."""
    tmp = tmp_path_factory.mktemp("camera_faults")
    faults = ("object_occluded@0.5+0.4", "camera_stall@1.1+0.4", "camera_corrupt@1.7+0.3:mode=noise",
              "object_leaves@2.2+1.0:distance_m=6,speed_m_s=30,heading_rad=1.5708")  # fmt: skip
    log = tmp / "gt.jsonl"
    opts = RunnerOptions(scenario=_in_air_scenario(tmp), endpoints=(), camera_port=0, speed=1.0, duration_s=3.5,
                         log_path=log, faults=tuple(parse_fault_spec(s) for s in faults), seed=2)  # fmt: skip
    runner, thread, stop = start_in_thread(opts)
    frames = []
    sock = socket.create_connection(("127.0.0.1", runner.camera_server.port), timeout=5.0)

    def read():
        try:
            while True:
                f = HEADER.unpack(_read_exact(sock, 64))
                payload = _read_exact(sock, f[13] + f[14])
                w, h = f[5], f[6]
                rgb = np.frombuffer(payload[: f[13]], np.uint8).reshape(h, w, 3)
                r, g, b = (rgb[..., i].astype(np.int16) for i in range(3))
                red = int(np.count_nonzero((r > 80) & (r > 3 * g) & (r > 3 * b)))  # the object's shaded red sides
                depth = np.frombuffer(payload[f[13] :], "<u2")
                frames.append({"t": f[4] * 1e-9, "crc_ok": zlib.crc32(payload) == f[-1], "red": red,
                               "far": float(np.mean(depth > 9000))})  # fmt: skip
        except (ConnectionError, OSError, struct.error):
            return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    thread.join(30.0)
    stop.set()
    runner.close()
    sock.close()
    reader.join(5.0)
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    return {"frames": frames, "log": lines, "lost": runner.frames_lost}


def _frames(run, t0, t1):
    return [f for f in run["frames"] if t0 <= f["t"] < t1]


def test_object_occluded_is_not_drawn(camera_run):
    before, during, after = _frames(camera_run, 0.1, 0.5), _frames(camera_run, 0.5, 0.9), _frames(camera_run, 0.9, 1.1)
    assert before and during and after
    assert all(f["red"] > 50 for f in before + after) and all(f["red"] == 0 for f in during)
    rows = [r for r in camera_run["log"] if "t_s" in r and "mode" in r and 0.55 < r["t_s"] < 0.85]
    assert rows and all(r["object_pos_w_m"] == pytest.approx([0.0, 0.0, 0.1]) for r in rows)  # still there
    assert all(r["faults_active"] == ["object_occluded"] for r in rows)


def test_camera_stall_delivers_no_frame(camera_run):
    assert not _frames(camera_run, 1.1, 1.5)
    assert _frames(camera_run, 0.95, 1.1) and _frames(camera_run, 1.5, 1.7)
    assert camera_run["lost"] == 12  # 0.4 s at 30 Hz


def test_camera_corrupt_noise_frames_pass_the_crc_but_hold_garbage(camera_run):
    during, outside = _frames(camera_run, 1.7, 2.0), _frames(camera_run, 1.5, 1.7) + _frames(camera_run, 2.0, 2.2)
    assert during and outside and all(f["crc_ok"] for f in camera_run["frames"])
    assert all(f["far"] > 0.5 for f in during) and all(f["far"] == 0.0 for f in outside)


def test_object_leaves_runs_out_of_view_and_back(camera_run):
    rows = {round(r["t_s"], 2): r for r in camera_run["log"] if "t_s" in r and "mode" in r}
    assert rows[2.3]["object_pos_w_m"] == pytest.approx([0.0, 3.0, 0.1], abs=1e-3)  # 30 m/s north
    assert rows[2.7]["object_pos_w_m"] == pytest.approx([0.0, 6.0, 0.1], abs=1e-3)
    assert rows[3.3]["object_pos_w_m"] == pytest.approx([0.0, 0.0, 0.1], abs=1e-9)  # back on its path
    away, back = _frames(camera_run, 2.45, 2.95), _frames(camera_run, 3.25, 3.5)
    assert away and back and all(f["red"] == 0 for f in away) and all(f["red"] > 50 for f in back)
    ev = [(r["fault"]["kind"], r["fault"]["event"]) for r in camera_run["log"] if "fault" in r]
    assert ev == [(k, e) for k in ("object_occluded", "camera_stall", "camera_corrupt", "object_leaves")
                  for e in ("start", "end")]  # fmt: skip


def test_object_and_camera_faults_need_a_scenario_and_camera():
    with pytest.raises(FaultError, match="needs an object"):
        SitlRunner(RunnerOptions(scenario=None, endpoints=(), faults=(parse_fault_spec("object_occluded@1+1"),)))
    with pytest.raises(FaultError, match="needs the camera"):
        SitlRunner(RunnerOptions(scenario="station", camera=False, endpoints=(),
                                 faults=(make_fault("camera_stall", 1.0, 1.0, {}),)))  # fmt: skip
