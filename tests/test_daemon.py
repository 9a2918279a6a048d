"""The asyncio daemon with a fake pipeline: setpoint stream timing, failsafes, flight log, systemd notify.

The stream test runs against a scripted MAVLink peer; the mission tests fly the real SITL in-process
(no scenario, no camera) on free loopback ports with a fake pipeline that commands a level hover.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from test_link import linked

from sitl.runner import RunnerOptions, start_in_thread
from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, quat_to_euler
from slot_companion.mavlink.link import MavlinkLink
from slot_companion.runtime import mission as mission_mod
from slot_companion.runtime.daemon import CompanionDaemon, SystemdNotifier
from slot_companion.runtime.flight_log import FlightLog, read_flight_log
from slot_companion.runtime.mission import Mission
from slot_companion.runtime.pipeline import CycleOutputs, Setpoint

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)


class FakePipeline:
    """Level hover at the current heading; optionally blocks, emits NaN setpoints, or raises when told."""

    def __init__(self, cfg, block_s: float = 0.0, nan_every: int | None = None) -> None:
        self.cfg, self.block_s, self.nan_every = cfg, block_s, nan_every
        self.fail = threading.Event()
        self.steps = 0
        self.starts: list[float] = []  # perf_counter s at each step's start

    def reset(self) -> None:
        self.steps = 0

    def step(self, inputs):
        self.steps += 1
        self.starts.append(time.perf_counter())
        if self.block_s:
            time.sleep(self.block_s)
        if self.fail.is_set():
            raise RuntimeError("solver exploded")
        v = inputs.vehicle
        yaw = 0.0 if v is None else float(quat_to_euler(v.q_wb)[2])
        thrust = self.cfg.vehicle.hover_thrust
        if self.nan_every and self.steps % self.nan_every == 0:
            thrust = math.nan
        n_g = self.cfg.gimbal.n_g
        sp = Setpoint(inputs.t_s, euler_to_quat(0.0, 0.0, yaw), np.zeros(3), thrust, np.full(n_g, 0.3),
                      np.zeros(n_g), "sl_mpc")  # fmt: skip
        return CycleOutputs(sp, {"mode": "track", "supervisor": {"consecutive_failures": 0}})


@pytest.mark.asyncio
async def test_setpoint_stream_keeps_rate_and_sends_only_fresh_output():
    """50 ms solves: the stream keeps its rate with holds at the current pose (every output is more than 2
    periods old when it comes); then fast solves: attitudes at the stream rate, each re-sent at most once;
    then the telemetry stops: holds only, once the state is older than MAX_PREDICT_S."""
    cfg = load_config([])
    pipeline = FakePipeline(cfg, block_s=0.05, nan_every=3)
    async with linked() as (link, peer):
        peer.heartbeat()  # the autopilot says OFFBOARD: tracking setpoints may go out
        peer.mav.send(mav.MAVLink_local_position_ned_message(1000, 2.0, 1.0, -1.5, 0.0, 0.0, 0.0))
        peer.mav.send(mav.MAVLink_attitude_quaternion_message(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.05)
        d = CompanionDaemon(cfg, pipeline, link, start_mode="auto")
        telemetry = asyncio.create_task(d._telemetry_task())
        await asyncio.sleep(0.05)

        async def state_at_100_hz():  # the autopilot's telemetry: a state older than MAX_PREDICT_S is not flown
            t_ms = 1010
            while True:
                peer.mav.send(mav.MAVLink_local_position_ned_message(t_ms, 2.0, 1.0, -1.5, 0.0, 0.0, 0.0))
                peer.mav.send(mav.MAVLink_attitude_quaternion_message(t_ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                t_ms += 10
                await asyncio.sleep(0.01)

        feed = asyncio.create_task(state_at_100_hz())
        await asyncio.sleep(0.05)
        d.streamer.set_state("track")
        d.streamer.gimbal_owned = True  # as after DO_GIMBAL_MANAGER_CONFIGURE
        control = asyncio.create_task(d.control.run())
        stream = asyncio.create_task(d.streamer.run())
        await asyncio.sleep(0.3)

        def sent():
            return len(peer.of_type("SET_ATTITUDE_TARGET")), len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED"))

        (a0, h0), t0 = sent(), time.monotonic()
        await asyncio.sleep(1.5)
        (a1, h1), t1 = sent(), time.monotonic()
        steps_slow, c = pipeline.steps, d.counters
        slow = {"skipped": c.skipped_cycles, "missed": c.missed_deadlines, "cycles": c.cycles}
        pipeline.block_s = 0.0
        await asyncio.sleep(0.3)
        resent0, (a2, h2), t2 = c.setpoints_resent, sent(), time.monotonic()
        await asyncio.sleep(1.0)
        resent3, (a3, h3), t3 = c.setpoints_resent, sent(), time.monotonic()
        feed.cancel()  # the telemetry stops: holds at the last pose within MAX_PREDICT_S (+ 2 stream periods)
        await asyncio.sleep(0.12)
        a4, h4 = sent()
        await asyncio.sleep(0.3)
        a5, h5 = sent()
        for task in (control, stream, telemetry):
            task.cancel()
    # slow solves: the stream holds its rate, with holds at the vehicle's pose (NED 2, 1, -1.5), no attitudes
    assert 80.0 <= ((a1 - a0) + (h1 - h0)) / (t1 - t0) <= 110.0
    assert a1 - a0 == 0 and h1 - h0 > 100
    hold = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[-1]
    assert (hold.x, hold.y, hold.z) == pytest.approx((2.0, 1.0, -1.5)) and hold.type_mask == 2552
    assert steps_slow < 45  # at most 20 solves per second ran ...
    assert slow["skipped"] > 100 and slow["missed"] >= slow["cycles"] - 1  # ... and every one was late
    # fast solves: attitudes at the stream rate, a third of the cycles' setpoints refused (NaN thrust) ...
    att_rate = (a3 - a2) / (t3 - t2)
    assert 50.0 <= att_rate <= 110.0 and h3 - h2 < 0.5 * (a3 - a2), (att_rate, h3 - h2)
    assert resent3 - resent0 <= 0.5 * (a3 - a2)  # ... each attitude on the wire at most 2 periods
    assert c.rejected_setpoints > 0  # the NaN-thrust setpoints were refused ...
    att = peer.of_type("SET_ATTITUDE_TARGET")
    assert all(math.isfinite(m.thrust) and m.type_mask == 7 for m in att)  # ... and never sent
    assert a5 == a4 and h5 - h4 > 20 and c.stale_state_holds >= h5 - h4, (a5 - a4, h5 - h4, c.stale_state_holds)
    gimbal = peer.of_type("GIMBAL_MANAGER_SET_PITCHYAW")
    assert gimbal and gimbal[-1].pitch == pytest.approx(-0.3)  # pitch = -tilt
    gaps_ms = np.asarray(c.gap_ms)  # the machine may be loaded: no bound on the single worst gap
    assert gaps_ms.size > 200 and 8.0 < np.median(gaps_ms) < 12.0 and np.percentile(gaps_ms, 90) < 25.0


@pytest.mark.asyncio
async def test_a_late_cycles_successor_starts_when_it_ends_not_at_the_next_free_tick():
    """12 ms solves at a 10 ms period: each cycle starts the moment the one before it ends (the ticks re-phased
    to it), 12 ms apart; skipping to the next free tick would start them 20 ms apart."""
    cfg = load_config([])
    pipeline = FakePipeline(cfg, block_s=0.012)
    async with linked() as (link, peer):
        peer.heartbeat()
        d = CompanionDaemon(cfg, pipeline, link, start_mode="auto")
        control = asyncio.create_task(d.control.run())
        await asyncio.sleep(1.0)
        control.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await control
    gaps_ms = np.diff(pipeline.starts) * 1e3
    c = d.counters
    assert gaps_ms.size > 40, gaps_ms.size
    # measured: median 12.2-12.3 ms; at the next free tick it is 20 ms (a loaded machine only lengthens a gap)
    assert np.median(gaps_ms) < 16.0, np.median(gaps_ms)
    assert c.rephased_cycles >= 0.8 * c.cycles and c.skipped_cycles <= 0.1 * c.cycles, (c.rephased_cycles,
                                                                                         c.skipped_cycles, c.cycles)


# ------------------------------------------------------------------------------------------ missions
def _notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    return sock, {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid())}


def _drain(sock) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


async def _fly_with_fault(tmp_path, fault: str):
    cfg = load_config([], ["runtime.flight_altitude_m=1.0", "failsafe.heartbeat_timeout_s=1.0",
                           f"runtime.state_dir={tmp_path}"])  # fmt: skip
    link = await MavlinkLink("udpin:127.0.0.1:0").start()
    runner, thread, stop = start_in_thread(RunnerOptions(
        scenario=None, endpoints=(f"udpout:127.0.0.1:{link.local_address[1]}",), camera=False))  # fmt: skip
    runner.vehicle.autopilot.params["COM_DISARM_LAND"] = 0.5
    sock, env = _notify_socket(tmp_path)
    notifier = SystemdNotifier(env)
    pipeline = FakePipeline(cfg)
    flight_log = FlightLog(tmp_path, cfg)
    d = CompanionDaemon(cfg, pipeline, link, flight_log=flight_log, mission=Mission(duration_s=20.0),
                        notifier=notifier, start_mode="auto")  # fmt: skip
    try:
        task = asyncio.create_task(d.run())
        t0 = time.monotonic()
        messages = []
        while d.phase != "offboard" and not task.done():
            assert time.monotonic() - t0 < 20.0, f"stuck in {d.phase}"
            messages += _drain(sock)
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)
        if fault == "pipeline_crash":
            pipeline.fail.set()
        elif fault == "state_stale":  # the autopilot stops sending its position
            for ep in runner.mavlink.endpoints:
                ep.interval_s[31] = 0.0  # LOCAL_POSITION_NED
        elif fault == "heartbeat_lost":
            stop.set()
        elif fault == "stop":
            d.request_stop("signal SIGTERM")
        result = await asyncio.wait_for(task, 30.0)
    finally:
        stop.set()
        thread.join(5.0)
        await link.close()
        flight_log.close()
        messages += _drain(sock)
        sock.close()
        notifier.close()
        runner.close()
    return d, result, runner, flight_log.path, messages


@pytest.mark.slow
@pytest.mark.asyncio
@pytest.mark.parametrize(
    "fault, status, reason",
    [
        ("pipeline_crash", "failsafe", ("pipeline errors in a row",)),
        ("state_stale", "failsafe", ("vehicle state stale",)),
        # seen first as stale state (0.5 s) or a lost heartbeat (1 s)
        ("heartbeat_lost", "failsafe", ("vehicle state stale", "autopilot heartbeat lost")),
        ("stop", "stopped", ("SIGTERM",)),
    ],
)
async def test_mission_failsafes(tmp_path, monkeypatch, fault, status, reason):
    monkeypatch.setattr(mission_mod, "FAILSAFE_HOLD_S", 0.5)
    d, result, runner, log_path, notes = await _fly_with_fault(tmp_path, fault)
    assert result.status == status and any(r in result.reason for r in reason), (result.status, result.reason)
    for event in ("autopilot", "gimbal_control", "armed", "takeoff_complete", "phase_offboard"):
        assert event in result.timings
    ap = runner.vehicle.autopilot
    if fault != "heartbeat_lost":  # the companion landed and disarmed the vehicle (hold first on a failsafe)
        assert "disarmed" in result.timings and not ap.armed and ap.landed, result.timings
        if status == "failsafe":
            assert result.timings["hold"] < result.timings["phase_landing"]
        assert ap.failsafe_count == 0  # PX4's own offboard-loss failsafe never had to act
    else:  # the autopilot is gone: nothing is commanded over a link nobody answers (no LAND, no disarm)
        assert "disarmed" not in result.timings and "phase_landing" not in result.timings, result.timings
        assert "failsafe_handed_over" in result.timings or "link_lost" in result.timings, result.timings
    # the flight log is complete (header, cycles, events, summary) even after a crash inside the pipeline
    header, records = read_flight_log(log_path)
    records = list(records)
    assert header["config"]["runtime"]["flight_altitude_m"] == 1.0 and header["versions"]["numpy"]
    cycles = [r for r in records if r["kind"] == "cycle"]
    assert len(cycles) > 50 and all("setpoint" in r or "error" in r for r in cycles)
    if fault == "pipeline_crash":
        errors = [r for r in cycles if "error" in r]
        assert len(errors) >= 10 and "solver exploded" in errors[0]["traceback"]
    assert any(r["kind"] == "event" and r["event"] == "phase_offboard" for r in records)
    assert records[-1]["kind"] == "summary" and records[-1]["status"] == status
    # systemd: ready, watchdog pings while the loop ran, status text
    assert "READY=1" in notes and "WATCHDOG=1" in notes and "STATUS=offboard" in notes


@pytest.mark.asyncio
async def test_no_autopilot_is_an_error_not_a_crash(tmp_path):
    cfg = load_config([], ["mavlink.connect_timeout_s=0.3", f"runtime.state_dir={tmp_path}"])
    link = await MavlinkLink("udpin:127.0.0.1:0").start()
    try:
        with FlightLog(tmp_path, cfg) as fl:
            result = await CompanionDaemon(cfg, FakePipeline(cfg), link, flight_log=fl, start_mode="auto").run()
    finally:
        await link.close()
    assert result.status == "error" and "no autopilot heartbeat" in result.reason
    _, records = read_flight_log(fl.path)
    last = list(records)[-1]
    assert last["kind"] == "summary" and last["status"] == "error"


def test_run_and_fly_commands_reject_bad_input(capsys):
    from slot_companion.cli import main

    assert main(["run", "--url", "pigeon:/dev/ttyS0:921600"]) == 2
    assert "unsupported MAVLink URL" in capsys.readouterr().err
    assert main(["run", "--set", "mavlink.signing_key_hex=abc"]) == 2
    assert "64 hex digits" in capsys.readouterr().err
    assert main(["fly", "--duration", "0"]) == 2
    capsys.readouterr()
    t0 = time.monotonic()
    assert main(["fly", "--scenario", "nonexistent", "--duration", "1"]) == 2  # checked before anything starts
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown scenario 'nonexistent'" in err and time.monotonic() - t0 < 5.0


def test_fly_command_unwritable_log_dir_is_an_error_line(tmp_path, capsys):
    from slot_companion.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["fly", "--duration", "1", "--log-dir", str(blocker / "logs")]) == 2  # fails before the SITL starts
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err


def test_vision_state_source_forwards_each_new_vo_estimate_once():
    """state_source: vision -> ODOMETRY + VISION_POSITION_ESTIMATE per new, finite VO estimate; none when lost."""
    from types import SimpleNamespace

    from slot_companion.localization.visual_odometry import VoEstimate
    from slot_companion.runtime.pipeline import CycleInputs, VehicleState

    cfg = load_config([], ["runtime.state_source=vision"])
    pipeline = SimpleNamespace(vo_estimate=None)
    d = CompanionDaemon(cfg, pipeline, SimpleNamespace()).control
    n_g = cfg.gimbal.n_g
    state = VehicleState(1.0, np.array([1.0, 2.0, 1.5]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                         np.full(n_g, 0.3), np.zeros(n_g))  # fmt: skip
    inputs = CycleInputs(1.0, state, None)

    def vo(t_s, lost=False, p=(1.0, 2.0, 1.5)):
        return VoEstimate(t_s, np.array(p), np.eye(3), np.zeros(3), np.eye(6) * 1e-4, np.eye(3) * 1e-3, 80, 100,
                          lost, 0, 0, 90, np.zeros((0, 3)))  # fmt: skip

    assert d._vision_messages(inputs) == ()  # no estimate yet
    pipeline.vo_estimate = vo(0.9)
    msgs = d._vision_messages(inputs)
    assert [m.get_type() for m in msgs] == ["ODOMETRY", "VISION_POSITION_ESTIMATE"]
    assert msgs[0].time_usec == 900_000
    np.testing.assert_allclose([msgs[0].x, msgs[0].y, msgs[0].z], [2.0, 1.0, -1.5])  # ENU -> NED
    assert d._vision_messages(inputs) == ()  # the same estimate is sent once
    pipeline.vo_estimate = vo(0.95, lost=True)
    assert d._vision_messages(inputs) == ()  # a held pose is never fed to the EKF as vision
    pipeline.vo_estimate = vo(1.0, p=(np.nan, 0.0, 1.0))
    assert d._vision_messages(inputs) == () and d.counters.vision_rejected == 1
    autopilot_cfg = load_config([])
    assert CompanionDaemon(autopilot_cfg, SimpleNamespace(vo_estimate=vo(1.1)), SimpleNamespace()).control.\
        _vision_messages(inputs) == ()  # state_source: autopilot forwards nothing


def test_takeoff_altitude_is_relative_to_a_known_home_even_at_sea_level():
    from slot_companion.runtime.mission import takeoff_altitude_amsl_m

    assert takeoff_altitude_amsl_m(0.0, 1.5) == 1.5  # a home at 0 m AMSL is known (was sent as NaN)
    assert takeoff_altitude_amsl_m(488.0, 1.5) == 489.5
    assert math.isnan(takeoff_altitude_amsl_m(None, 1.5))


def test_autopilot_stamps_map_through_timesync_never_into_the_future():
    from types import SimpleNamespace

    from slot_companion.runtime.telemetry import autopilot_time_to_local

    synced = SimpleNamespace(to_local_time=lambda t: t - 100.0)  # autopilot clock 100 s ahead of ours
    assert autopilot_time_to_local(synced, 110.0, 10.2, max_early_s=0.5) == pytest.approx(10.0)
    assert autopilot_time_to_local(synced, 110.5, 10.2, max_early_s=0.5) == 10.2  # from the future: arrival
    assert autopilot_time_to_local(synced, 109.0, 10.2, max_early_s=0.5) == 10.2  # implausibly old: arrival
    assert autopilot_time_to_local(synced, 109.5, 10.2, max_early_s=1.0) == pytest.approx(9.5)
    assert autopilot_time_to_local(SimpleNamespace(to_local_time=lambda t: None), 110.0, 10.2, 0.5) == 10.2


@pytest.mark.asyncio
async def test_a_perception_process_that_dies_is_started_again(tmp_path, monkeypatch):
    """The perception process exits at once on a recording folder that is not there: the control side
    keeps running, counts it, and starts a new one (which dies too)."""
    from types import SimpleNamespace

    from slot_companion.runtime import scheduler

    monkeypatch.setattr(scheduler, "PERCEPTION_RESTART_S", 0.2)
    cfg = load_config([])
    link = SimpleNamespace(autopilot=SimpleNamespace(known=False))
    d = CompanionDaemon(cfg, FakePipeline(cfg), link, camera_url=f"folder://{tmp_path / 'nothing'}")
    task = asyncio.create_task(d.control.camera())
    try:
        for _ in range(200):
            if d.counters.perception_restarts >= 2:
                break
            await asyncio.sleep(0.05)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    assert d.counters.perception_restarts >= 2 and d.counters.frames == 0


def test_live_status_line_says_phase_distance_view_cycle_and_late_share():
    from types import SimpleNamespace

    cfg = load_config()
    t = [100.0]
    d = CompanionDaemon(cfg, SimpleNamespace(), SimpleNamespace(), clock=lambda: t[0])
    assert "distance   -  m" in d.status_line() and "object in view -" in d.status_line()
    d.set_phase("offboard")
    t[0] += 12.5
    d.control.last_status = {"ot_mpc": {"distance_m": 1.534}, "object": {"seen": True, "time_since_update_s": 0.1}}
    d.counters.solve_ms += [3.0, 12.25]
    d.counters.cycles, d.counters.missed_deadlines = 200, 5
    line = d.status_line()
    assert line.startswith("offboard") and "t   12.5 s" in line and "distance 1.53 m" in line
    assert "object in view yes" in line and "cycle 12.2 ms" in line and "late   2 %" in line
    d.control.last_status["object"]["time_since_update_s"] = 0.8
    assert "object in view no" in d.status_line()
