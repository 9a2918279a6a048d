"""Process faults: the companion killed with SIGKILL mid-flight and started again, and a solver that hangs.

- kill -9: ``slot-companion run --start-mode auto`` (a subprocess, no camera: its pipeline holds the position with
  attitude setpoints, as it does while searching) flies the SITL (a subprocess); in OFFBOARD it is killed. The SITL
  leaves OFFBOARD within COM_OF_LOSS_T + 0.2 s and holds (ground truth); the flight log and the ``.tlog`` are
  readable up to the last second before the kill; a new ``auto`` process refuses the armed vehicle (exit 5, no
  command that flies it); a ``pilot`` process streams holds only, and tracks again only after the pilot
  (``tests/gcs_pilot.py``) selects OFFBOARD.
- A hung solver (a pipeline whose step never returns): the setpoint stream falls back to holds at the current
  pose, the failsafe's stall rule holds the vehicle (AUTO.LOITER) and lands it, and the systemd watchdog stops
  being fed (systemd would kill and restart the service), while the vehicle stays where it was.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from gcs_pilot import Pilot
from pymavlink.dialects.v20 import common as mav
from test_daemon import _notify_socket
from test_faults_in_flight import (
    FLIGHT_SET,
    SimTime,
    assert_never_near_ground,
    check_setpoints,
    forbidden_commands,
    ground_truth,
    mode_segments,
    read_tlog,
    start_sitl,
)

from slot_companion.config import load_config
from slot_companion.geometry import quat_to_euler
from slot_companion.planning.sl_mpc import attitude_from_thrust_axis
from slot_companion.runtime.flight_log import read_flight_log
from slot_companion.runtime.pipeline import CycleOutputs, Setpoint

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

HOLD_RADIUS_M = 0.3  # m, the brief's bound on the autopilot's hold after the companion is gone
LOSS_MARGIN_S = 0.2  # s beyond COM_OF_LOSS_T for the autopilot to leave OFFBOARD


class TimedPilot(Pilot):
    """The scripted pilot, also keeping the autopilot's clock (time_boot_ms of LOCAL_POSITION_NED as it arrives)."""

    sim_s = -math.inf
    _heard = (math.nan, -math.inf)  # (UNIX time of arrival, time_boot_ms s)

    def _on(self, msg) -> None:
        super()._on(msg)
        if msg.get_type() == "LOCAL_POSITION_NED" and msg.get_srcSystem() == 1:
            self.sim_s = msg.time_boot_ms * 1e-3
            self._heard = (time.time(), self.sim_s)

    def sim_at(self, wall_s: float) -> float:
        """The autopilot's clock at UNIX time ``wall_s`` (its newest stamp carried forward in real time)."""
        return self._heard[1] + (wall_s - self._heard[0])


def _run_cmd(tmp_path: Path, sitl, mode: str, log_dir: Path, *extra: str) -> list[str]:
    """``slot-companion run`` against ``sitl``, without a camera: the pipeline searches (holds its position and
    sweeps the gimbal) and streams SET_ATTITUDE_TARGET as when tracking."""
    sets = [*FLIGHT_SET, f"runtime.state_dir={tmp_path / 'state'}"]
    cmd = [sys.executable, "-m", "slot_companion", "run", "--start-mode", mode, "--url",
           f"udpin:127.0.0.1:{sitl.companion_port}", "--camera", "none", "--log-dir", str(log_dir), *extra]  # fmt: skip
    for s in sets:
        cmd += ["--set", s]
    return cmd


def _tlog_records(path: Path) -> tuple[list[float], int]:
    """(UNIX times of the complete records, bytes left over: a record cut by the kill) of a .tlog."""
    data, times, i = path.read_bytes(), [], 0
    while i + 8 + 12 <= len(data):
        n = 12 + data[i + 9] + (13 if data[i + 10] & mav.MAVLINK_IFLAG_SIGNED else 0)
        if i + 8 + n > len(data) or data[i + 8] != mav.PROTOCOL_MARKER_V2:
            break
        times.append(struct.unpack(">Q", data[i:i + 8])[0] * 1e-6)
        i += 8 + n
    return times, len(data) - i


@pytest.mark.slow
def test_kill_9_mid_flight_then_a_restart_neither_flies_nor_tracks_by_itself(tmp_path):
    cfg = load_config([])
    (tmp_path / "state").mkdir()
    dirs = {k: tmp_path / k for k in ("killed", "auto2", "pilot")}
    for p in dirs.values():
        p.mkdir()
    sitl = start_sitl(tmp_path, scenario="none", camera=False, duration_s=150.0)
    pilot = TimedPilot(sitl.gcs_port)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []
    out: dict[str, str] = {}
    try:
        # 1. the companion flies the mission by itself; in OFFBOARD for 4 s it is killed with SIGKILL
        a = subprocess.Popen(_run_cmd(tmp_path, sitl, "auto", dirs["killed"], "--duration", "60"),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
        procs.append(a)
        pilot.wait(lambda: pilot.mode == "OFFBOARD", 60.0, "OFFBOARD by the auto companion")
        pilot.pump(4.0)
        assert pilot.mode == "OFFBOARD" and a.poll() is None
        a.send_signal(signal.SIGKILL)
        t_kill_wall = time.time()
        t_kill_sim = pilot.sim_at(t_kill_wall)
        out["killed"] = a.communicate(timeout=10)[0]
        # 2. the autopilot's own offboard-loss failsafe (COM_OBL_RC_ACT 0: position hold)
        pilot.pump(4.0)
        assert pilot.mode == "POSCTL" and pilot.armed and pilot.landed_state == mav.MAV_LANDED_STATE_IN_AIR
        # 3. a new auto process refuses the armed vehicle in the air
        t_b0 = pilot.sim_s
        b = subprocess.run(_run_cmd(tmp_path, sitl, "auto", dirs["auto2"], "--duration", "10"), capture_output=True,
                           text=True, timeout=90, env=env)  # fmt: skip
        out["auto2"] = b.stdout + b.stderr
        pilot.pump(0.2)
        t_b1 = pilot.sim_s
        # 4. a pilot-mode process: holds only, until the pilot selects OFFBOARD
        c = subprocess.Popen(_run_cmd(tmp_path, sitl, "pilot", dirs["pilot"]), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
        procs.append(c)
        pilot.pump(8.0)  # it connects, sees the vehicle in the air and streams holds; it must not take OFFBOARD
        assert pilot.mode == "POSCTL"
        pilot.set_mode("OFFBOARD")
        pilot.pump(4.0)
        assert pilot.mode == "OFFBOARD" and c.poll() is None
        c.send_signal(signal.SIGTERM)
        out["pilot"] = c.communicate(timeout=30)[0]
        pilot.pump(1.0)
        pilot.land()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        pilot.close()
        sitl.stop()
    samples, _ = ground_truth(sitl.gt_path)
    segs = mode_segments(samples)
    report: dict = {"modes": [(round(a_, 2), m) for a_, _, m in segs]}

    # the killed process: the autopilot left OFFBOARD after COM_OF_LOSS_T, then held where it was
    t_exit = next(r["t_s"] for r in samples if r["t_s"] > t_kill_sim and r["mode"] != "OFFBOARD")
    report["offboard_exit_after_kill_s"] = round(t_exit - t_kill_sim, 3)
    assert t_exit - t_kill_sim <= 0.5 + LOSS_MARGIN_S, report  # COM_OF_LOSS_T = 0.5 s
    assert next(r for r in samples if r["t_s"] >= t_exit)["mode"] == "POSCTL"
    hold = np.asarray([r["pos_w_m"] for r in samples if t_exit <= r["t_s"] <= t_exit + 3.5])
    at_kill = next(r["pos_w_m"] for r in samples if r["t_s"] >= t_kill_sim)
    report["hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
    report["kill_to_hold_m"] = round(float(np.linalg.norm(hold[0] - at_kill)), 3)
    assert report["hold_drift_m"] < HOLD_RADIUS_M, report
    t_land = next(r["t_s"] for r in samples if r["mode"] == "AUTO.LAND" and r["t_s"] > t_kill_sim)
    t_off0 = next(r["t_s"] for r in samples if r["mode"] == "OFFBOARD")
    report["min_altitude_m"] = round(assert_never_near_ground(samples, t_off0, t_land), 3)
    # ... and its logs are readable up to the last second before the kill (flushed / fsync'ed each second)
    tlog = next(dirs["killed"].glob("flight-*.tlog"))
    times, cut = _tlog_records(tlog)
    report["tlog_last_record_before_kill_s"] = round(t_kill_wall - times[-1], 3)
    assert t_kill_wall - times[-1] < 1.0 and cut < 300, (report, cut)
    recs = read_tlog(tlog)
    check_setpoints(recs, cfg)
    log_path = next(dirs["killed"].glob("flight-*.jsonl"))
    header, records = read_flight_log(log_path)
    records = list(records)
    assert header["start_mode"] == "auto" and not [r for r in records if r["kind"] == "summary"]
    last_wall = SimTime(recs).daemon_t0_wall + max(r["t_s"] for r in records if "t_s" in r)
    report["flight_log_last_record_before_kill_s"] = round(t_kill_wall - last_wall, 3)
    assert t_kill_wall - last_wall < 1.0, report
    assert any(r.get("event") == "phase_offboard" for r in records)

    # the second auto process: refused, exit 5, and nothing that arms, takes off, lands or changes the mode
    assert b.returncode == 5 and "refused" in out["auto2"] and "already armed" in out["auto2"], out["auto2"][-2000:]
    recs_b = read_tlog(next(dirs["auto2"].glob("flight-*.tlog")))
    assert not forbidden_commands(recs_b)
    assert {r["mode"] for r in samples if t_b0 <= r["t_s"] <= t_b1} == {"POSCTL"}

    # the pilot-mode process: holds (which let the pilot select OFFBOARD), tracking only after the pilot did
    assert c.returncode == 0 and "pilot session stopped" in out["pilot"], out["pilot"][-2000:]
    recs_c = read_tlog(next(dirs["pilot"].glob("flight-*.tlog")))
    assert not forbidden_commands(recs_c)
    check_setpoints(recs_c, cfg)
    hbs = [(t, m.custom_mode >> 16 & 0xFF) for t, d, m in recs_c if d == "in" and m.get_type() == "HEARTBEAT"
           and m.get_srcComponent() == 1]  # fmt: skip
    t_handover = next(t for t, main in hbs if main == 6)
    att = [t for t, d, m in recs_c if d == "out" and m.get_type() == "SET_ATTITUDE_TARGET"]
    holds = [t for t, d, m in recs_c if d == "out" and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert not [t for t in att if t < t_handover], "tracked before the pilot selected OFFBOARD"
    assert len([t for t in holds if t < t_handover]) > 100 and len([t for t in att if t > t_handover]) > 100
    report["pilot_first_track_after_handover_s"] = round(min(t for t in att if t > t_handover) - t_handover, 3)
    print("kill -9:", json.dumps(report))


# ------------------------------------------------------------------------------------------ a hung solver
class GotoPipeline:
    """Flies to 1.2 m east of where its first state was (a PD on attitude and thrust, level-ish), looking ahead
    with the gimbal; ``hang`` makes the next step block until ``release``."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.hang, self.release = threading.Event(), threading.Event()
        self.target = None
        self.hung_at: float | None = None

    def reset(self) -> None:
        self.target = None

    def step(self, inputs):
        if self.hang.is_set():
            self.hung_at = time.monotonic()
            self.release.wait()
        v = inputs.vehicle
        if v is None:
            return CycleOutputs(None, {"mode": "no_state", "supervisor": {"consecutive_failures": 0}})
        if self.target is None:
            self.target = v.pos_w_m + np.array([1.2, 0.0, 0.0])
        g = self.cfg.vehicle.gravity_m_s2
        a = 1.2 * (self.target - v.pos_w_m) - 1.8 * v.vel_w_m_s
        a[:2] = np.clip(a[:2], -1.5, 1.5)
        f = a + np.array([0.0, 0.0, g])
        q, _ = attitude_from_thrust_axis(f, float(quat_to_euler(v.q_wb)[2]), 0.3)
        thrust = float(np.clip(self.cfg.vehicle.hover_thrust * np.linalg.norm(f) / g, 0.0, 1.0))
        n_g = self.cfg.gimbal.n_g
        sp = Setpoint(inputs.t_s, q, np.zeros(3), thrust, np.full(n_g, 0.3), np.zeros(n_g), "sl_mpc")
        return CycleOutputs(sp, {"mode": "track", "supervisor": {"consecutive_failures": 0}})


@pytest.mark.slow
@pytest.mark.asyncio
async def test_a_hung_solver_starves_the_watchdog_and_the_vehicle_holds(tmp_path, monkeypatch):
    from sitl.runner import RunnerOptions, start_in_thread
    from slot_companion.mavlink.link import MavlinkLink
    from slot_companion.runtime import mission as mission_mod
    from slot_companion.runtime.daemon import CompanionDaemon, SystemdNotifier
    from slot_companion.runtime.flight_log import FlightLog
    from slot_companion.runtime.mission import WATCHDOG_STALE_S, Mission

    monkeypatch.setattr(mission_mod, "FAILSAFE_HOLD_S", 2.0)
    cfg = load_config([], ["runtime.flight_altitude_m=1.2", f"runtime.state_dir={tmp_path}"])
    link = await MavlinkLink("udpin:127.0.0.1:0").start()
    gt = tmp_path / "gt.jsonl"
    endpoint = f"udpout:127.0.0.1:{link.local_address[1]}"
    opts = RunnerOptions(scenario=None, endpoints=(endpoint,), camera=False, log_path=gt)
    runner, thread, stop = start_in_thread(opts)
    runner.vehicle.autopilot.params["COM_DISARM_LAND"] = 0.5
    sock, env = _notify_socket(tmp_path)
    notifier = SystemdNotifier(env)
    pipeline = GotoPipeline(cfg)
    flight_log = FlightLog(tmp_path, cfg)
    d = CompanionDaemon(cfg, pipeline, link, flight_log=flight_log, mission=Mission(duration_s=30.0),
                        notifier=notifier, start_mode="auto")  # fmt: skip
    pings: list[float] = []

    async def listen():
        while True:
            try:
                while True:
                    if "WATCHDOG=1" in sock.recv(4096).decode():
                        pings.append(time.monotonic())
            except BlockingIOError:
                await asyncio.sleep(0.01)

    listener = asyncio.create_task(listen())
    try:
        task = asyncio.create_task(d.run())
        t0 = time.monotonic()
        while d.phase != "offboard":
            assert time.monotonic() - t0 < 30.0 and not task.done(), f"stuck in {d.phase}"
            await asyncio.sleep(0.02)
        await asyncio.sleep(4.0)  # it flies 1.2 m east and settles there
        t_hang_sim, pos_hang = runner.vehicle.t_s, runner.vehicle.pos_w_m.copy()
        t_hang = time.monotonic()
        pipeline.hang.set()
        result = await asyncio.wait_for(task, 40.0)
    finally:
        pipeline.release.set()
        listener.cancel()
        stop.set()
        thread.join(5.0)
        await link.close()
        flight_log.close()
        sock.close()
        notifier.close()
        runner.close()
    samples, _ = ground_truth(gt)
    segs = mode_segments(samples)
    report: dict = {"modes": [(round(a, 2), m) for a, _, m in segs]}
    assert result.status == "failsafe" and "pipeline stalled" in result.reason, (result.status, result.reason)
    assert pipeline.hung_at is not None
    # the vehicle: it had flown away from where OFFBOARD began; the stale holds and AUTO.LOITER kept it there
    t_loiter = next(r["t_s"] for r in samples if r["t_s"] > t_hang_sim and r["mode"] == "AUTO.LOITER")
    report["hang_to_loiter_s"] = round(t_loiter - t_hang_sim, 3)
    assert t_loiter - t_hang_sim < 1.5  # stall bound max(state_timeout_s, 5 periods) = 0.5 s; measured 0.6 s
    t_land = next(r["t_s"] for r in samples if r["t_s"] > t_hang_sim and r["mode"] == "AUTO.LAND")
    held = np.asarray([r["pos_w_m"] for r in samples if t_hang_sim <= r["t_s"] <= t_land])
    report["hold_drift_m"] = round(float(np.max(np.linalg.norm(held - pos_hang, axis=1))), 3)
    entry = next(r["pos_w_m"] for r in samples if r["mode"] == "OFFBOARD")
    report["flown_from_entry_m"] = round(float(np.linalg.norm(pos_hang - np.asarray(entry))), 2)
    assert report["flown_from_entry_m"] > 0.8  # (a hold at the pre-OFFBOARD pose would pull it back)
    assert report["hold_drift_m"] < HOLD_RADIUS_M, report
    assert "disarmed" in result.timings and not runner.vehicle.armed
    # systemd: fed while the loop ran, starved for good once the solve hung (WATCHDOG_STALE_S)
    assert len([t for t in pings if t < t_hang]) >= 5, "too few watchdog pings before the hang"
    last = max(pings)
    report["last_watchdog_after_hang_s"] = round(last - t_hang, 3)
    assert last - t_hang < WATCHDOG_STALE_S + 0.2  # measured 0.8-1.0 s (a ping every 0.2 s until 1 s hung)
    assert "hold" in result.timings  # the failsafe's AUTO.LOITER, as the daemon marked it
    counters = result.counters
    assert counters["stale_holds"] > 0 and counters["skipped_cycles"] > 10
    print("hung solver:", json.dumps(report))
