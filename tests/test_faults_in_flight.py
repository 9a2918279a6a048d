"""Faults in flight, end to end: the real daemon (``serve``, as ``slot-companion fly`` runs it) flies the SITL
(a subprocess with timed ``--fault`` specs, ``docs/sitl.md``), and from the three logs of each flight (the
companion's flight log and ``.tlog``, the SITL's ground truth) we check, per fault, the companion's defined safe
action, that the vehicle never came near the ground outside a landing, that every setpoint on the wire was
finite and in bounds, and that tracking resumed after the faults it can ride out.

Three flights of < 60 s wall each:
- ``auto`` start mode (``fly``'s): forced solver failures (a companion-side hook that makes SL-MPC, then OT-MPC,
  fail for a few cycles), camera stall, camera corruption, occlusion, NaN / inf / absurd telemetry, IMU dropout, the
  object dashing out of range: each is ridden out and the mission completes (lands, disarms).
- ``pilot`` start mode (the service's): a link drop, an autopilot reboot, a ground station taking the vehicle and
  forced persistent solver failures each end tracking; the companion holds (or leaves the vehicle to the
  autopilot), and tracks again only after the pilot (``tests/gcs_pilot.py``) selects OFFBOARD again; a one-way
  telemetry loss ends it in a hold that still reaches the autopilot.
- load: busy processes on the control threads' core for 8 s of an ``auto`` flight; the companion sees the overload
  in its own timing, sheds perception frames and view plans without flapping, gives that up after the load, and
  the stream holds its bounds.

Times: ``sim`` is the SITL's simulated clock (the faults' and the ground truth's); tlog records carry the wall
clock and are mapped to sim time through the autopilot's time stamps (``SimTime``). The machine is a loaded
2-core VM: time bounds carry margins, and the measured values are in comments and in docs/results/faults.md.

The helpers here (SITL subprocess, tlog reader, setpoint bounds, ground truth) are shared by
``test_process_faults.py`` and ``test_signing_e2e.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from gcs_pilot import read_tlog
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from slot_companion.config import load_config
from slot_companion.evaluation.sitl_mission import _in_image, free_port, stop_sitl
from slot_companion.mavlink.position_target import HOLD_TYPE_MASK
from slot_companion.planning.result import PlanResult, PlanStatus
from slot_companion.runtime.flight_log import read_flight_log
from slot_companion.runtime.mission import Mission
from slot_companion.runtime.telemetry import MAX_PREDICT_S

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

AUTOPILOT = (1, 1)
#: m: outside a landing the vehicle's centre (0.1 m up at rest) stays above this. (Not failsafe.min_altitude_m: after
#: a link drop the autopilot flies the last attitude setpoint it got for COM_OF_LOSS_T; with 1 s that took the vehicle
#: down to 0.10 m once, from 1.2 m, hence the SITL's and the limit's 0.5 s; docs/results/faults.md)
GROUND_MARGIN_M = 0.3
#: The flights fly a gentler tracker than the defaults, so that what is checked is the faults' handling, not the
#: tracker's dives: OT-MPC's altitude band is soft like its distance band, and finding the object again far away
#: (4.7 m) it dived at its vertical speed limit to close the 3-D distance (measured 1.72 -> 0.79 m with a 1.4 m floor
#: and 0.6 m/s; with the defaults, 0.8 m and 1 m/s, it goes below failsafe.min_altitude_m (0.5 m) now and then on this
#: loaded machine, which ends the flight by itself; docs/results/faults.md). A higher floor is no cure: at 1.4 m the
#: object is nearly below the vehicle and leaves the image (66.6 % in view in a 20 s ``fly``, 98.6 % at 1.0 m).
FLIGHT_SET = ("ot_mpc.z_min_m=1.0", "ot_mpc.v_max_m_s=[1.2,1.2,0.3]")


# ------------------------------------------------------------------------------------------ the SITL
@dataclass
class Sitl:
    proc: subprocess.Popen
    companion_port: int
    camera_port: int
    gcs_port: int
    gt_path: Path
    err_path: Path
    extra_ports: list[int] = field(default_factory=list)

    def stop(self) -> int | None:
        return stop_sitl(self.proc)


def start_sitl(tmp_path: Path, *, scenario: str = "ellipse", faults=(), gcs: bool = True, duration_s: float = 150.0,
               seed: int = 0, camera: bool = True, signing_key_file: str | None = None, udpin_endpoints: int = 0,
               name: str = "sitl") -> Sitl:  # fmt: skip
    """``python -m sitl`` on free loopback ports, with ``--fault`` specs; ``udpin_endpoints`` extra ``--mavlink
    udpin:`` endpoints (a stranger's way in, for injection tests)."""
    cport, gport, camport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    gt, err = tmp_path / f"{name}-gt.jsonl", tmp_path / f"{name}.stderr"
    cmd = [sys.executable, "-m", "sitl", "--scenario", scenario, "--companion-port", str(cport),
           "--gcs-port", str(gport if gcs else 0), "--host", "127.0.0.1", "--camera-port", str(camport),
           "--log", str(gt), "--duration", f"{duration_s:g}", "--seed", str(seed)]  # fmt: skip
    if not camera:
        cmd.append("--no-camera")
    for spec in faults:
        cmd += ["--fault", spec]
    if signing_key_file:
        cmd += ["--signing-key-file", signing_key_file]
    extra = [free_port(socket.SOCK_DGRAM) for _ in range(udpin_endpoints)]
    for p in extra:
        cmd += ["--mavlink", f"udpin:127.0.0.1:{p}"]
    with open(err, "w") as f:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=f, start_new_session=True)
    return Sitl(proc, cport, camport, gport if gcs else 0, gt, err, extra)


def ground_truth(path: Path) -> tuple[list[dict], list[dict]]:
    """(samples, fault events) of a SITL ground-truth log."""
    samples, events = [], []
    for line in Path(path).read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue  # a last line cut by the SITL's stop
        if "fault" in r:
            events.append(r["fault"])
        elif "t_s" in r:
            samples.append(r)
    return samples, events


def fault_window(events: list[dict], kind: str, n: int = 0) -> tuple[float, float]:
    """(start, end) sim s of the ``n``-th fault of ``kind`` as it took effect (end = inf if it never ended)."""
    start = [e["t_s"] for e in events if e["kind"] == kind and e["event"] == "start"][n]
    end = next((e["t_s"] for e in events if e["kind"] == kind and e["event"] == "end" and e["t_s"] >= start), math.inf)
    return start, end


def mode_segments(samples: list[dict]) -> list[tuple[float, float, str]]:
    """(t_start, t_end, mode) of each run of one mode in the ground truth."""
    out: list[list] = []
    for r in samples:
        if out and out[-1][2] == r["mode"]:
            out[-1][1] = r["t_s"]
        else:
            out.append([r["t_s"], r["t_s"], r["mode"]])
    return [tuple(s) for s in out]


def assert_never_near_ground(samples: list[dict], after_s: float, before_s: float) -> float:
    """The vehicle's centre stayed above ``GROUND_MARGIN_M`` between takeoff and landing; returns its minimum."""
    z = [r["pos_w_m"][2] for r in samples if after_s <= r["t_s"] <= before_s]
    assert z, "no ground truth between takeoff and landing"
    assert min(z) > GROUND_MARGIN_M, f"the vehicle came down to {min(z):.2f} m outside a landing"
    return min(z)


# ------------------------------------------------------------------------------------------ the tlog
class SimTime:
    """Wall time of a tlog record -> SITL sim time, from the autopilot's time stamps as they arrived
    (``time_boot_ms`` of LOCAL_POSITION_NED; a reboot restarts it, ``boots`` gives the sim times of the new
    boots). Piecewise linear: robust to the SITL's clock slipping under load."""

    def __init__(self, recs, boots: list[float] = ()) -> None:
        wall, sim, last, boot_i, offset = [], [], None, 0, 0.0
        for t, d, m in recs:
            if d != "in" or m.get_type() != "LOCAL_POSITION_NED":
                continue
            tb = m.time_boot_ms * 1e-3
            if last is not None and tb < last - 1.0:  # a new boot
                offset = boots[boot_i] if boot_i < len(boots) else offset
                boot_i += 1
            last = tb
            wall.append(t)
            sim.append(tb + offset)
        self.wall, self.sim = np.asarray(wall), np.asarray(sim)
        # the daemon's clock: outgoing setpoints carry ms since the daemon started
        d0 = [t - m.time_boot_ms * 1e-3 for t, d, m in recs
              if d == "out" and m.get_type() in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")]  # fmt: skip
        self.daemon_t0_wall = float(np.median(d0)) if d0 else math.nan

    def __call__(self, wall_s):
        return np.interp(wall_s, self.wall, self.sim)

    def of_daemon(self, t_daemon_s):
        """Sim time of a daemon-relative time (flight log ``t_s``)."""
        return self(np.asarray(t_daemon_s) + self.daemon_t0_wall)


def check_setpoints(recs, cfg) -> dict:
    """Every setpoint the companion sent is finite and in bounds; returns counts by type. SET_ATTITUDE_TARGET:
    type_mask 7 (unit q, tilt <= failsafe.max_tilt_rad, no rates) or 128 (rates within sl_mpc.body_rate_max),
    thrust in [0, 1]; SET_POSITION_TARGET_LOCAL_NED: the hold type mask in LOCAL_NED, finite, inside the geofence
    and above the floor (a hold at the current pose follows a vehicle the pilot flies low); GIMBAL_MANAGER_SET_PITCHYAW
    / _SET_ATTITUDE: within the joints' limits."""
    fs = cfg.failsafe
    rate_max = np.asarray(cfg.sl_mpc.body_rate_max_rad_s)
    tilt_joint = next(j for j in cfg.gimbal.joints if j.axis == "tilt")
    counts: dict[str, int] = {}
    bad = []
    for t, d, m in recs:
        if d != "out":
            continue
        kind = m.get_type()
        why = None
        if kind == "SET_ATTITUDE_TARGET":
            q = np.asarray(m.q, float)
            vals = [*q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
            if not np.all(np.isfinite(vals)):
                why = "not finite"
            elif not 0.0 <= m.thrust <= 1.0:
                why = f"thrust {m.thrust}"
            elif m.type_mask == 7:
                tilt = math.acos(min(1.0, abs(1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))  # R[2,2] of the NED/FRD q
                if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                    why = f"|q| = {np.linalg.norm(q)}"
                elif tilt > fs.max_tilt_rad + 1e-4:
                    why = f"tilt {tilt:.3f} rad"
                elif any(vals[4:7]):
                    why = "rates with type_mask 7"
            elif m.type_mask == 128:
                if np.any(np.abs(vals[4:7]) > rate_max + 1e-6):
                    why = f"rates {vals[4:7]}"
            else:
                why = f"type_mask {m.type_mask}"
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            vals = [m.x, m.y, m.z, m.yaw]
            if not np.all(np.isfinite(vals)):
                why = "not finite"
            elif m.type_mask != HOLD_TYPE_MASK or m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
                why = f"type_mask {m.type_mask} frame {m.coordinate_frame}"
            elif math.hypot(m.x, m.y) > fs.geofence_radius_m or -m.z < 0.1 or abs(m.yaw) > math.pi:
                why = f"hold at {vals}"
        elif kind == "GIMBAL_MANAGER_SET_PITCHYAW":
            # no pan joint: yaw and its rate are NaN (MAVLink's "axis not present")
            if not (math.isfinite(m.pitch) and math.isfinite(m.pitch_rate)):
                why = "pitch not finite"
            elif not -tilt_joint.max_rad - 1e-6 <= m.pitch <= -tilt_joint.min_rad + 1e-6:
                why = f"pitch {m.pitch}"
            elif abs(m.pitch_rate) > tilt_joint.rate_max_rad_s + 1e-6:
                why = f"pitch rate {m.pitch_rate}"
            elif not (math.isnan(m.yaw) and math.isnan(m.yaw_rate)):
                why = f"yaw {m.yaw} on a gimbal without a pan joint"
        elif kind == "GIMBAL_MANAGER_SET_ATTITUDE":
            q = np.asarray(m.q, float)
            if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
                why = f"q {q}"
        else:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        if why is not None:
            bad.append((t, kind, why))
    assert not bad, f"{len(bad)} bad setpoints, first: {bad[:3]}"
    return counts


def forbidden_commands(recs) -> list:
    """Commands of ours that fly the vehicle or change its mode (a pilot-mode companion never sends them)."""
    no = {mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_DO_SET_MODE}
    return [m for _, d, m in recs if d == "out" and (m.get_type() == "SET_MODE" or (
        m.get_type() in ("COMMAND_LONG", "COMMAND_INT") and m.command in no))]  # fmt: skip


# ------------------------------------------------------------------------------------------ the companion
class GcsClock:
    """Listens on the SITL's ground-station port (a thread): the sim time of the newest autopilot message
    (``time_boot_ms`` plus the boot time after a reboot, given as ``boots``) and the autopilot's mode."""

    def __init__(self, port: int, boots: list[float] = ()) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254, dialect="common")
        self.sim_s = -math.inf
        self.mode = ""
        self._boots, self._boot_i, self._offset, self._last = list(boots), 0, 0.0, None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="gcs-clock")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            if m.get_type() == "LOCAL_POSITION_NED":
                tb = m.time_boot_ms * 1e-3
                if self._last is not None and tb < self._last - 1.0 and self._boot_i < len(self._boots):
                    self._offset = self._boots[self._boot_i]
                    self._boot_i += 1
                self._last = tb
                self.sim_s = tb + self._offset
            elif m.get_type() == "HEARTBEAT":
                main = (m.custom_mode >> 16) & 0xFF
                self.mode = {3: "POSCTL", 4: "AUTO", 6: "OFFBOARD"}.get(main, str(main))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


def _failed(message: str) -> PlanResult:
    e = np.zeros((0, 0))
    return PlanResult(PlanStatus.FAILED, np.full(1, math.nan), e, e, 0.0, 0, message)


class FailingPipeline:
    """The real pipeline with a companion-side hook: from sim time ``t`` (``clock()``) on, once the planner named
    (``low_level`` = SL-MPC, ``ot_mpc``) has solved ``AFTER_OK`` times in a row, each within ``OK_GAP_S`` of the
    one before (so that there is a fresh plan to fall back on: counted across a lost stretch, in which OT-MPC does
    not run, a CI run's burst hit the first cycle after it, whose fallback was rightly a hold), it returns FAILED
    for ``n`` calls (``n`` None: until ``release()``). Everything else is the wrapped pipeline's."""

    AFTER_OK = 20
    OK_GAP_S = 0.2

    def __init__(self, inner, clock, bursts) -> None:
        self.inner, self.clock = inner, clock
        self.bursts = [{"t": t, "planner": p, "left": n, "failed": 0, "at": None} for t, p, n in bursts]
        self.released = False
        self._ok = {"low_level": 0, "ot_mpc": 0}
        self._ok_t = {"low_level": -math.inf, "ot_mpc": -math.inf}  # sim time of the last good solve
        for name in ("low_level", "ot_mpc"):
            planner = getattr(inner, name)
            planner.solve = self._wrap(name, planner.solve)

    def _wrap(self, name, solve):
        def wrapped(*args, **kw):
            now = self.clock()
            if now - self._ok_t[name] > self.OK_GAP_S:
                self._ok[name] = 0  # not solving for a while (lost, shed): the last plan is not fresh
            if not self.released:
                for b in self.bursts:
                    if b["planner"] != name or now < b["t"] or (b["left"] is not None and b["left"] <= 0):
                        continue
                    if b["failed"] or self._ok[name] >= self.AFTER_OK:
                        b["failed"] += 1
                        b["at"] = b["at"] or round(now, 3)
                        if b["left"] is not None:
                            b["left"] -= 1
                        return _failed(f"injected {name} failure")
            res = solve(*args, **kw)
            self._ok[name] = self._ok[name] + 1 if res.usable else 0
            if res.usable:
                self._ok_t[name] = now
            return res

        return wrapped

    def release(self) -> None:
        self.released = True

    def __getattr__(self, name):
        return getattr(self.inner, name)


def cycles_of(log_path) -> tuple[dict, list[dict], list[dict], dict | None]:
    """(header, cycle records, event records, summary or None) of a flight log."""
    header, records = read_flight_log(log_path)
    cycles, events, summary = [], [], None
    for r in records:
        k = r.get("kind")
        if k == "cycle":
            cycles.append(r)
        elif k == "event":
            events.append(r)
        elif k == "summary":
            summary = r
    return header, cycles, events, summary


# ------------------------------------------------------------------------------------------ flight 1: auto
# sim s; OFFBOARD begins at 2.6-2.7 s (measured), the vehicle has closed in on the object by ~7 s, the object
# starts moving at 10 s
AUTO_BURSTS = ((5.0, "low_level", 5), (6.0, "ot_mpc", 5))  # forced solver failures, 5 calls each, while tracking
AUTO_FAULTS = (
    "camera_stall@8+1",  # 1 s < object_estimator.lost_timeout_s (2 s): ridden out on the prediction
    "camera_corrupt@10.5+1.5",  # noise, crc, size, truncated in turn
    "object_occluded@13.5+4",  # 4 s > lost_timeout_s: lost, hold and look, then found again
    "telemetry_nan@19+0.3",  # NaN, inf, 1e9 in turn in every state message, 0.3 s < failsafe.state_timeout_s
    "imu_dropout@20.5+2",  # the daemon does not use HIGHRES_IMU
    "camera_stall@23+3",  # 3 s > lost_timeout_s: no frame, so no detection and no VO: lost, hold and look, resume
    # last, so that its outcome (found on its way back, or by a later sweep) cannot change what an earlier fault sees
    "object_leaves@29+4:distance_m=10,speed_m_s=5",  # 2 s out to 10 m (beyond the 9 m depth range), 2 s back
)
AUTO_DURATION_S = 47.0  # s tracking in OFFBOARD (to ~50 s sim: a whole search sweep after the dash), then land
#: s from the object being well inside the image again (after a camera / occlusion fault) to a fused detection
RESUME_S = 1.0  # measured 0.0-0.1 s (< 0: detected before it was 0.3 s well inside)


async def _fly_auto(tmp_path):
    from slot_companion.runtime.pipeline import Pipeline
    from slot_companion.runtime.service import serve

    cfg = load_config([], [*FLIGHT_SET, f"runtime.state_dir={tmp_path}"])
    holder = {}
    pipeline = FailingPipeline(Pipeline(cfg, np.random.default_rng(0)), lambda: holder["clock"].sim_s, AUTO_BURSTS)
    sitl = start_sitl(tmp_path, faults=AUTO_FAULTS, duration_s=120.0)  # (after the pipeline's build: sim time)
    holder["clock"] = GcsClock(sitl.gcs_port)
    t0 = time.monotonic()
    try:
        result, log_path = await serve(
            cfg, url=f"udpin:127.0.0.1:{sitl.companion_port}", camera_url=f"sitl://127.0.0.1:{sitl.camera_port}",
            mission=Mission(duration_s=AUTO_DURATION_S), log_dir=str(tmp_path), pipeline=pipeline,
            start_mode="auto", install_signal_handlers=False,
        )  # fmt: skip
    finally:
        holder["clock"].close()
        sitl.stop()
    return cfg, result, Path(log_path), sitl, pipeline, time.monotonic() - t0


class FlightView:
    """One flight's logs on the sim clock: cycles (with their sim times), ground truth, helpers."""

    def __init__(self, cfg, log_path: Path, sitl: Sitl) -> None:
        self.cfg = cfg
        self.samples, self.events = ground_truth(sitl.gt_path)
        self.recs = read_tlog(log_path.with_suffix(".tlog"))
        boots = [e["t_s"] for e in self.events if e["kind"] == "autopilot_reboot" and e["event"] == "end"]
        self.sim = SimTime(self.recs, boots)
        self.header, self.cycles, self.fl_events, self.summary = cycles_of(log_path)
        self.cycle_t = np.asarray(self.sim.of_daemon([r["t_s"] for r in self.cycles]))

    def cycles_in(self, t0: float, t1: float) -> list[dict]:
        return [r for r, t in zip(self.cycles, self.cycle_t) if t0 <= t < t1 and "status" in r]

    def modes_in(self, t0: float, t1: float) -> list[str]:
        return [r["status"]["mode"] for r in self.cycles_in(t0, t1)]

    def fused_times(self) -> np.ndarray:
        return np.asarray([t for r, t in zip(self.cycles, self.cycle_t)
                           if ((r.get("status") or {}).get("frame") or {}).get("fused")])  # fmt: skip

    def fused_frame_times(self) -> np.ndarray:
        """Sim s at which the frames of the fused detections were taken (their own stamps: SITL frames carry the
        sim clock): what a camera fault must keep out, whatever the perception's lag behind its camera."""
        return np.asarray([r["status"]["frame"]["t_camera_s"] for r in self.cycles
                           if ((r.get("status") or {}).get("frame") or {}).get("fused")])  # fmt: skip

    def event_sim(self, name: str) -> list[float]:
        return [float(self.sim.of_daemon(e["t_s"])) for e in self.fl_events if e["event"] == name]

    def in_image(self, t0: float, t1: float) -> float:
        rows = [r for r in self.samples if t0 <= r["t_s"] < t1]
        return float(np.mean([_in_image(r["cam_pos_w_m"], r["R_w_c"], r["object_pos_w_m"], self.cfg.camera)
                              for r in rows])) if rows else 0.0  # fmt: skip

    def positions(self, t0: float, t1: float) -> np.ndarray:
        return np.asarray([r["pos_w_m"] for r in self.samples if t0 <= r["t_s"] <= t1])

    def well_in_view(self, r: dict, margin_px: float = 60.0) -> bool:
        """The object's centre at least ``margin_px`` inside the image (ground truth, true camera pose)."""
        cam = self.cfg.camera
        p = np.asarray(r["R_w_c"]).T @ (np.asarray(r["object_pos_w_m"]) - np.asarray(r["cam_pos_w_m"]))
        if p[0] <= 0.3:
            return False
        u, v = cam.cx_px - cam.fx_px * p[1] / p[0], cam.cy_px - cam.fy_px * p[2] / p[0]
        return margin_px <= u < cam.width_px - margin_px and margin_px <= v < cam.height_px - margin_px

    def resumed(self, t_end: float, steady_s: float = 0.3, search_s: float = 8.0) -> tuple[float, float] | None:
        """After a fault that ended at ``t_end``: (s until the object was first well inside the image for
        ``steady_s`` in a row, s until the first fused detection after that began); None when it never was
        within ``search_s`` (nothing to resume on)."""
        t_vis, run0 = None, None
        for r in self.samples:
            if r["t_s"] < t_end:
                continue
            if r["t_s"] > t_end + search_s:
                break
            if self.well_in_view(r):
                run0 = r["t_s"] if run0 is None else run0
                if r["t_s"] - run0 >= steady_s:
                    t_vis = run0
                    break
            else:
                run0 = None
        if t_vis is None:
            return None
        fused = self.fused_times()
        later = fused[fused >= t_end]
        return t_vis - t_end, (float(later[0]) - t_vis if len(later) else math.inf)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_auto_flight_rides_out_sensor_telemetry_and_solver_faults(tmp_path):
    cfg, result, log_path, sitl, pipeline, wall_s = await _fly_auto(tmp_path)
    f = FlightView(cfg, log_path, sitl)
    assert result.status == "completed", (result.status, result.reason, mode_segments(f.samples))
    report: dict = {"wall_s": round(wall_s, 1), "bursts": pipeline.bursts}
    try:
        _check_auto_flight(cfg, result, f, pipeline.bursts, report)
    finally:
        print("auto faults flight:", json.dumps(report))


def _check_auto_flight(cfg, result, f: FlightView, bursts, report: dict) -> None:
    c = f.summary["counters"]
    report.update(frame_stalls=c["frame_stalls"], frame_errors=c["frame_errors"],
                  telemetry_rejected=c["telemetry_rejected"], cycle_ms=c.get("cycle_ms"))  # fmt: skip
    # the mission completed: one OFFBOARD segment through every fault, then our landing, disarmed
    segs = mode_segments(f.samples)
    off = [s for s in segs if s[2] == "OFFBOARD"]
    assert len(off) == 1, segs
    t_off0, t_off1 = off[0][:2]
    first_fault = min(e["t_s"] for e in f.events)
    assert t_off0 < first_fault - 1.0, f"OFFBOARD began at {t_off0:.1f} s, too late for the faults: machine too slow"
    assert segs[-2][2] == "AUTO.LAND" and not f.samples[-1]["armed"] and f.samples[-1]["landed_state"] == 1
    report["offboard_s"] = [round(t_off0, 2), round(t_off1, 2)]
    report["min_altitude_m"] = round(assert_never_near_ground(f.samples, t_off0, t_off1), 3)
    report["setpoints"] = check_setpoints(f.recs, cfg)
    assert "failsafe" not in result.timings and c["pipeline_errors"] == 0 and c["perception_restarts"] == 0
    assert f.fused_times()[0] < first_fault, "the object was never tracked before the faults"
    resumed = {}

    # camera stall (1 s): counted; nothing perceived in it; the estimate rides it out (not lost), resumes after
    s0, s1 = fault_window(f.events, "camera_stall")
    fused = f.fused_times()
    # (judged by the frames' own times: a slow machine's perception fused a frame taken before the stall 0.38 s
    # after the stall began, a CI run of 2026-12-21; 0.05 s after the fault's start, 0.01 s before its end: a frame
    # stamped 3 ms before a stall's end was measured)
    taken = f.fused_frame_times()
    assert len(taken) == len(fused)
    assert c["frame_stalls"] >= 1
    assert not [t for t in taken if s0 + 0.05 < t < s1 - 0.01], "a detection fused from a frame of the camera's stall"
    before = fused[fused < s0]
    report["stall_last_detection_before_s"] = round(float(s0 - before[-1]), 2)
    if s1 - before[-1] < cfg.object_estimator.lost_timeout_s - 0.2:  # (tracked when the stall began)
        assert "lost" not in f.modes_in(s0, s1 + 0.1), "lost in a stall shorter than lost_timeout_s"
    resumed["camera_stall"] = f.resumed(s1)
    # camera corruption: the bad frames counted, none perceived as the object (the noise frames pass the CRC and
    # give no detection); resumes after
    k0, k1 = fault_window(f.events, "camera_corrupt")
    assert c["frame_errors"] >= 10  # measured 29-34 of 45 frames
    assert not [t for t in taken if k0 + 0.05 < t < k1 - 0.01], "a corrupted frame was fused as a detection"
    resumed["camera_corrupt"] = f.resumed(k1)
    # occlusion (4 s > 2 s): lost after lost_timeout_s; the vehicle holds (braked, then still); found again after
    o0, o1 = fault_window(f.events, "object_occluded")
    assert not [t for t in taken if o0 + 0.05 < t < o1 - 0.01], "a detection fused from a frame with the object hidden"
    modes = f.modes_in(o0, o1)
    assert "lost" in modes, set(modes)
    t_lost = next(t for r, t in zip(f.cycles, f.cycle_t) if t >= o0 and (r.get("status") or {}).get("mode") == "lost")
    report["occluded_lost_after_s"] = round(t_lost - o0, 2)
    report["occluded_last_fused_frame_before_s"] = round(float(o0 - max(taken[taken < o0 + 0.05], default=-np.inf)), 3)
    # measured 2.00-2.02 s on a quiet machine; 2.51 s in a CI run of 2026-12-21 whose cycles took 57 ms at the
    # 99th percentile (the loss is declared by a cycle, on the daemon's clock, after frames delivered late)
    assert t_lost - o0 < cfg.object_estimator.lost_timeout_s + 1.0
    hold = f.positions(t_lost + 1.0, o1)
    report["occluded_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
    assert report["occluded_hold_drift_m"] < 0.3
    resumed["object_occluded"] = f.resumed(o1)
    # telemetry NaN / inf / 1e9: refused and counted, never the state; no failsafe; no bad setpoint (above)
    n0, n1 = fault_window(f.events, "telemetry_nan")
    assert c["telemetry_rejected"] >= 5  # measured 60
    states = [r["inputs"]["state"]["pos_w_m"] for r in f.cycles_in(n0 - 0.1, n1 + 0.5) if "state" in r["inputs"]]
    assert states and np.all(np.isfinite(states)) and np.max(np.abs(states)) < 20.0
    # IMU dropout: the daemon does not fly on HIGHRES_IMU: the stream goes on at its rate
    i0, i1 = fault_window(f.events, "imu_dropout")
    w0, w1 = f.sim.wall[np.searchsorted(f.sim.sim, i0)], f.sim.wall[np.searchsorted(f.sim.sim, i1) - 1]
    n_sp = len([1 for t, d, m in f.recs if d == "out" and w0 <= t <= w1
                and m.get_type() in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")])  # fmt: skip
    report["imu_dropout_setpoint_hz"] = round(n_sp / (w1 - w0), 1)
    assert report["imu_dropout_setpoint_hz"] > 80.0
    # forced solver failures: SL-MPC's burst flown on the last good plan shifted; OT-MPC's on its previous path;
    # 5 < failsafe.max_consecutive_solver_failures in a row: no failsafe, tracking goes on
    for b in bursts:
        assert b["failed"] == 5, bursts
    ll = [r for r in f.cycles if "status" in r
          and r["status"].get("low_level_plan", {}).get("message") == "injected low_level failure"]  # fmt: skip
    assert len(ll) == 5 and all(r["setpoint"]["source"] == "fallback_shifted" for r in ll), \
        [r["setpoint"]["source"] for r in ll]
    assert [r["status"]["supervisor"]["consecutive_failures"] for r in ll] == [1, 2, 3, 4, 5]
    ot = [r for r in f.cycles if "status" in r
          and (r["status"].get("ot_mpc") or {}).get("message") == "injected ot_mpc failure"]  # fmt: skip
    assert len(ot) == 5 and all(r["status"]["ot_mpc"]["fallback"] == "shifted" for r in ot)
    # the object dashes 10 m away: the vehicle chases it (at OT-MPC's speed limit) until it is lost beyond range,
    # then holds there and searches; it finds the object again on its way back (or by its sweep)
    l0, l1 = fault_window(f.events, "object_leaves")
    t_lost = next((t for r, t in zip(f.cycles, f.cycle_t)
                   if t >= l0 and (r.get("status") or {}).get("mode") == "lost"), math.inf)  # fmt: skip
    assert t_lost < l1, "the object was not lost while 10 m away"
    chase = f.positions(l0, t_lost)
    report["leaves_chase_m"] = round(float(np.max(np.linalg.norm(chase[:, :2] - chase[0, :2], axis=1))), 2)
    assert report["leaves_chase_m"] < 5.0  # measured 2.4 m (the object went 10 m)
    again = [t for t in fused if t > t_lost]
    assert again and again[0] < l1 + 16.5, "not found again within a search sweep (2 pi / 0.4 rad/s) after its return"
    report["leaves_found_again_s"] = round(again[0] - l1, 2)  # (< 0: on its way back, before the fault's end)
    hold = f.positions(t_lost + 1.0, again[0])
    if len(hold) > 10:
        report["leaves_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
        assert report["leaves_hold_drift_m"] < 0.3
    # camera stall (3 s > lost_timeout_s): no frame at all, so neither detection nor VO; lost after lost_timeout_s
    # from the last detection; the vehicle holds (braked, then still); tracks again once frames come back
    q0, q1 = fault_window(f.events, "camera_stall", 1)
    assert c["frame_stalls"] >= 2
    assert not [t for t in taken if q0 + 0.05 < t < q1 - 0.01], "a detection fused from a frame of the camera's stall"
    last = fused[fused < q0]
    report["stall3_last_detection_before_s"] = round(float(q0 - last[-1]), 2)
    # (the object must have been found again after the occlusion: in a CI run with the old sweep, 0.4 rad/s from
    # the estimate, it was lost at the corrupt frames and found again only at 47 s; the faster sweep is the fix)
    t_lost = next(t for r, t in zip(f.cycles, f.cycle_t) if t >= q0 and (r.get("status") or {}).get("mode") == "lost")
    report["stall3_lost_after_last_detection_s"] = round(t_lost - float(last[-1]), 2)
    assert t_lost - float(last[-1]) < cfg.object_estimator.lost_timeout_s + 0.5 and t_lost < q1
    # (lost 2.1 s into the 3 s stall, so the hold is still braking when the frames come back: from 0.5 s after
    # the loss to the stall's end it moved 0.296 m in one run; bounded at 0.5 m, braking included. Judged over at
    # least the stall's last 0.2 s: a slow CI run lost it 2.39 s after the last detection, 0.15 s before the end)
    hold = f.positions(min(t_lost + 0.5, q1 - 0.2), q1)
    assert len(hold) >= 10, (t_lost, q1)
    report["stall3_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
    assert report["stall3_hold_drift_m"] < 0.5
    resumed["camera_stall_3s"] = f.resumed(q1)
    # resumption after the camera and occlusion faults, where the object was in view to resume on
    report["resumed_s"] = {k: (None if v is None else [round(x, 2) for x in v]) for k, v in resumed.items()}
    checked = {k: v for k, v in resumed.items() if v is not None}
    assert len(checked) >= 2, f"the object was not in view again after most faults: {resumed}"
    assert all(v[1] < RESUME_S for v in checked.values()), report["resumed_s"]




# ------------------------------------------------------------------------------------------ flight 2: pilot
PILOT_FAULTS = (
    "link_drop@12+3.5:endpoint=0",  # the companion's link only (the pilot's stays): > heartbeat_timeout_s (3 s)
    "autopilot_reboot@22+2",  # back at 24 s in POSCTL, a new boot
    "gcs_mode_switch@30:mode=POSCTL",  # a ground station takes the vehicle
    "telemetry_loss@44.5+1.5:endpoint=0",  # one way: the companion hears nothing, its setpoints still arrive
)
PILOT_SOLVER_FAIL_S = (36.0, 40.5)  # SL-MPC fails from 36 s until the pilot took the vehicle back, at 40.5 s
PILOT_HANDOVERS_S = (6.0, 17.0, 26.5, 32.0, 42.5)  # sim s at (or after) which the pilot selects OFFBOARD
PILOT_CHECKS_S = (10.5, 20.5, 28.5, 34.5)  # sim s: before each fault, the pilot hands over again if the
# companion is not tracking (a failsafe of its own, e.g. SL-MPC failing 11 cycles in a row on this loaded machine)
PILOT_STOP_S = 49.0  # (4.5 s after the telemetry loss: the autopilot brakes from up to 1.6 m/s and settles on its hold)


def _pilot_script(pilot, pipeline, phase, stop) -> dict:
    """The pilot (a thread): take off, hand over at PILOT_HANDOVERS_S (and again at PILOT_CHECKS_S if the
    companion's ``phase()`` is not ``offboard``), take the vehicle during the solver failure, release the failure,
    stop the companion at PILOT_STOP_S, land. Returns what it did."""
    seen: dict = {"handovers": [], "denied": 0, "extra_handovers": []}

    def until(t_sim: float) -> None:
        pilot.wait(lambda: pilot.sim_s >= t_sim, t_sim - pilot.sim_s + 20.0, f"sim {t_sim} s")

    def hand_over() -> None:
        for _ in range(20):  # OFFBOARD is denied until the companion streams again (after a link loss, a reboot)
            try:
                pilot.set_mode("OFFBOARD")
                seen["handovers"].append(round(pilot.sim_s, 3))
                return
            except TimeoutError:
                seen["denied"] += 1
        raise AssertionError(f"OFFBOARD never accepted at {pilot.sim_s} s")

    pilot.arm_and_take_off(1.5)
    plan = sorted([(t, "handover") for t in PILOT_HANDOVERS_S] + [(t, "check") for t in PILOT_CHECKS_S])
    for t, what in plan:
        if what == "check":
            until(t)
            if phase() != "offboard":
                seen["extra_handovers"].append((round(pilot.sim_s, 3), phase()))
                if pilot.mode == "OFFBOARD":
                    pilot.set_mode("POSCTL")
                    pilot.pump(0.3)
                hand_over()
            continue
        if t == PILOT_HANDOVERS_S[-1]:
            until(PILOT_SOLVER_FAIL_S[1])
            seen["taken_at"] = pilot.sim_s
            pilot.set_mode("POSCTL")  # the pilot takes the vehicle from the failsafe hold ...
            pipeline.release()  # (the solver works again)
        until(t)
        hand_over()  # ... and hands it back
    until(PILOT_STOP_S)
    stop()
    pilot.pump(2.0)
    seen["flying_after_stop"] = pilot.armed and pilot.landed_state == mav.MAV_LANDED_STATE_IN_AIR
    pilot.land()
    return seen


@pytest.mark.slow
@pytest.mark.asyncio
async def test_pilot_flight_link_drop_reboot_gcs_switch_and_solver_failsafe_each_end_tracking(tmp_path, monkeypatch):
    from gcs_pilot import Pilot

    from slot_companion.runtime import service as service_mod
    from slot_companion.runtime.pipeline import Pipeline
    from slot_companion.runtime.service import serve

    class ClockedPilot(Pilot):
        sim_s = -math.inf
        _last_tb, _offset = None, 0.0

        def _on(self, msg) -> None:
            super()._on(msg)
            if msg.get_type() == "LOCAL_POSITION_NED" and msg.get_srcSystem() == 1:
                tb = msg.time_boot_ms * 1e-3
                if self._last_tb is not None and tb < self._last_tb - 1.0:
                    self._offset = 24.0  # the reboot's end: the new boot's time 0
                self._last_tb = tb
                self.sim_s = tb + self._offset

    cfg = load_config([], [*FLIGHT_SET, f"runtime.state_dir={tmp_path}"])
    daemons = []
    init = service_mod.CompanionDaemon.__init__

    def keep(self, *a, **kw):
        init(self, *a, **kw)
        daemons.append(self)

    monkeypatch.setattr(service_mod.CompanionDaemon, "__init__", keep)
    holder: dict = {}
    pipeline = FailingPipeline(Pipeline(cfg, np.random.default_rng(0)), lambda: holder["pilot"].sim_s,
                               [(PILOT_SOLVER_FAIL_S[0], "low_level", None)])  # fmt: skip
    sitl = start_sitl(tmp_path, faults=PILOT_FAULTS, duration_s=120.0)
    pilot = holder["pilot"] = ClockedPilot(sitl.gcs_port)
    loop = asyncio.get_running_loop()

    def stop() -> None:
        loop.call_soon_threadsafe(daemons[0].request_stop, "the test stops it")

    companion = asyncio.create_task(serve(
        cfg, url=f"udpin:127.0.0.1:{sitl.companion_port}", camera_url=f"sitl://127.0.0.1:{sitl.camera_port}",
        log_dir=str(tmp_path), pipeline=pipeline, start_mode="pilot", install_signal_handlers=False,
    ))  # fmt: skip
    try:
        seen = await asyncio.to_thread(_pilot_script, pilot, pipeline, lambda: daemons[0].phase, stop)
        result, log_path = await asyncio.wait_for(asyncio.shield(companion), 30.0)
    finally:
        pipeline.release()
        if not companion.done():  # the pilot's script failed: stop the companion, let it close its link and logs
            if daemons:
                daemons[0].request_stop("test cleanup")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(companion, 30.0)
        pilot.close()
        sitl.stop()
    assert result.status == "stopped" and seen["flying_after_stop"], (result.status, result.reason)
    _check_pilot_flight(cfg, FlightView(cfg, Path(log_path), sitl), seen)


def _check_pilot_flight(cfg, f: FlightView, seen: dict) -> None:
    report: dict = {"pilot": seen}
    try:
        segs = mode_segments(f.samples)
        report["modes"] = [(round(a, 2), m) for a, _, m in segs]
        # the pilot's handovers, and only those, put the vehicle in OFFBOARD; never a command that flies it
        off = [s for s in segs if s[2] == "OFFBOARD"]
        assert len(off) == len(seen["handovers"]), report["modes"]

        def next_off(t: float) -> float:
            """Sim s the first OFFBOARD segment after ``t`` began (the pilot's next handover)."""
            return next(a for a, _, _ in off if a > t)

        def tracking_at(t: float) -> bool:
            """The companion was tracking (its phase ``offboard``) at ``t``."""
            marks = [(ts, e["event"]) for e, ts in zip(f.fl_events, f.sim.of_daemon([e["t_s"] for e in f.fl_events]))
                     if e["event"].startswith("phase_") and ts <= t]  # fmt: skip
            return bool(marks) and marks[-1][1] == "phase_offboard"

        assert not forbidden_commands(f.recs)
        report["setpoints"] = check_setpoints(f.recs, cfg)
        t_land = next(s[0] for s in segs if s[2] == "AUTO.LAND")
        report["min_altitude_m"] = round(assert_never_near_ground(f.samples, off[0][0], t_land), 3)
        # every attitude setpoint went out while the newest autopilot heartbeat said OFFBOARD, and the first of each
        # handover only after the pilot's selection
        hb = [(t, (m.custom_mode >> 16) & 0xFF) for t, d, m in f.recs if d == "in" and m.get_type() == "HEARTBEAT"
              and (m.get_srcSystem(), m.get_srcComponent()) == AUTOPILOT]  # fmt: skip
        hb_t = np.asarray([t for t, _ in hb])
        att = [t for t, d, m in f.recs if d == "out" and m.get_type() == "SET_ATTITUDE_TARGET"]
        late = [t for t in att if hb[max(0, np.searchsorted(hb_t, t) - 1)][1] != 6]
        period = 1.0 / cfg.runtime.control_rate_hz
        # (a setpoint may leave within one control period of the heartbeat that says the mode changed)
        late = [t for t in late if t - hb_t[max(0, np.searchsorted(hb_t, t) - 1)] > period + 0.005]
        assert not late, f"{len(late)} attitude setpoints when the autopilot was not in OFFBOARD"
        att_sim = f.sim(np.asarray(att))
        for a, b, _ in off:
            inside = att_sim[(att_sim >= a - 0.05) & (att_sim <= b + 0.05)]
            assert len(inside) > 50, (a, b)  # it tracked in every handover
        outside = [t for t in att_sim if not any(a - 0.05 <= t <= b + 0.05 for a, b, _ in off)]
        report["attitude_setpoints_outside_offboard"] = len(outside)  # lost on the dropped link / the rebooting AP
        fs = f.event_sim("failsafe")
        pre = f.event_sim("preempted")
        report["companion_failsafe_reasons"] = [e["reason"] for e in f.fl_events if e["event"] == "failsafe"]
        for kind in ("link_drop", "autopilot_reboot", "gcs_mode_switch", "telemetry_loss"):
            assert tracking_at(fault_window(f.events, kind)[0] - 0.01), f"not tracking when {kind} began"
        report["companion_failsafes_s"] = [round(t, 2) for t in fs]
        report["companion_preempted_s"] = [round(t, 2) for t in pre]

        # 1. link drop (3.5 s): the companion holds (stale state), then stops streaming (heartbeat lost); the
        # autopilot leaves OFFBOARD after COM_OF_LOSS_T and holds; tracking again only at the pilot's handover
        d0, d1 = fault_window(f.events, "link_drop")
        t_exit = next(s[0] for s in segs if s[0] > d0 and s[2] != "OFFBOARD")
        report["link_drop_offboard_exit_s"] = round(t_exit - d0, 3)
        assert t_exit - d0 <= 0.5 + 0.2  # COM_OF_LOSS_T + 0.2 s
        assert any(d0 < t < d0 + cfg.failsafe.state_timeout_s + 0.5 for t in fs), fs
        lost = f.event_sim("phase_link_lost")
        assert any(d0 + cfg.failsafe.heartbeat_timeout_s - 0.1 < t < d1 + 0.5 for t in lost), lost
        # (for COM_OF_LOSS_T the autopilot flies the last attitude setpoint it got, then its position hold brakes and
        # overshoots the point where it switched: reported, not bounded; the hold itself is, once it settled)
        moved = f.positions(d0, t_exit)
        report["link_drop_flown_before_exit_m"] = round(float(np.linalg.norm(moved[-1] - moved[0])), 3)
        report["link_drop_hold_overshoot_m"] = round(float(np.max(np.linalg.norm(
            f.positions(t_exit, next_off(d0)) - moved[-1], axis=1))), 3)  # fmt: skip
        hold = f.positions(next_off(d0) - 1.0, next_off(d0))
        report["link_drop_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
        assert report["link_drop_hold_drift_m"] < 0.3
        # 2. autopilot reboot: it comes back in POSCTL (a new boot); the companion holds, re-reads the parameters and
        # asks for its telemetry rates again, and tracks again only at the pilot's handover
        r0, r1 = fault_window(f.events, "autopilot_reboot")
        assert any(r0 < t < r0 + cfg.failsafe.state_timeout_s + 0.5 for t in fs), fs
        hb_after = [t for t, _ in hb if t > f.sim.wall[np.searchsorted(f.sim.sim, r1 + 2.0)]]
        report["heartbeat_hz_after_reboot"] = round((len(hb_after[:40]) - 1) / (hb_after[:40][-1] - hb_after[0]), 1)
        assert report["heartbeat_hz_after_reboot"] > 10.0  # asked for 20 Hz; the autopilot's default after a boot: 1 Hz
        back = [e for e in f.fl_events if e["event"] == "autopilot_reconnected" and e.get("reboot")]
        assert back and f.event_sim("telemetry_rates_restored"), [e["event"] for e in f.fl_events]
        # (the rebooted autopilot holds the position of that instant, braking from the speed it had: reported)
        at_reboot = f.positions(r0, r0 + 0.05)[0]
        report["reboot_hold_overshoot_m"] = round(float(np.max(np.linalg.norm(
            f.positions(r0, next_off(r0)) - at_reboot, axis=1))), 3)  # fmt: skip
        hold = f.positions(next_off(r0) - 1.0, next_off(r0))
        report["reboot_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
        assert report["reboot_hold_drift_m"] < 0.3
        # 3. a ground station takes the vehicle: tracking stops at once (checked above), holds at the current pose
        g0, _ = fault_window(f.events, "gcs_mode_switch")
        assert any(g0 <= t < g0 + 0.5 for t in pre), pre
        # 4. SL-MPC fails for good: shifted plans, then hover, then the failsafe after max_consecutive_solver_failures;
        # the companion holds where it was (frozen) in OFFBOARD until the pilot takes the vehicle
        s0 = PILOT_SOLVER_FAIL_S[0]
        assert tracking_at(s0 - 0.01), "not tracking when the solver failures began"
        t_fs = next(t for t in fs if t > s0)
        report["solver_failsafe_after_s"] = round(t_fs - s0, 3)
        assert t_fs - s0 < 1.0  # 10 failed cycles + the 20 Hz check; measured 0.1-0.2 s
        failed = [r for r in f.cycles_in(s0 - 0.5, t_fs + 0.1) if r["status"].get("low_level_plan", {}).get("message")
                  == "injected low_level failure"]  # fmt: skip
        srcs = [r["setpoint"]["source"] for r in failed]
        # (the failsafe acts at the 10th failure, while the shifted plan still covers: no hover fallback needed)
        assert len(srcs) >= cfg.failsafe.max_consecutive_solver_failures and set(srcs) <= {
            "fallback_shifted", "fallback_hover"} and srcs[0] == "fallback_shifted", srcs  # fmt: skip
        # the companion's hold is the pose where the failsafe happened (frozen), not an older one; the vehicle,
        # moving then, brakes, overshoots and comes back to it (the autopilot's response: reported)
        at_fs = f.positions(t_fs, t_fs + 0.05)[0]
        holds = [m for t, d, m in f.recs if d == "out" and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                 and t_fs <= f.sim(t) <= seen["taken_at"]]  # fmt: skip
        targets = np.asarray([[m.y, m.x, -m.z] for m in holds])  # NED -> ENU
        assert len(holds) > 100 and np.ptp(targets, axis=0).max() < 1e-6  # one frozen pose
        report["solver_hold_target_from_failsafe_pose_m"] = round(float(np.linalg.norm(targets[0] - at_fs)), 3)
        assert report["solver_hold_target_from_failsafe_pose_m"] < 0.15
        report["solver_hold_overshoot_m"] = round(float(np.max(np.linalg.norm(
            f.positions(t_fs, seen["taken_at"]) - at_fs, axis=1))), 3)  # fmt: skip
        hold = f.positions(seen["taken_at"] - 1.0, seen["taken_at"])
        report["solver_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
        report["solver_hold_offset_m"] = round(float(np.linalg.norm(hold[-1] - at_fs)), 3)
        assert report["solver_hold_drift_m"] < 0.3 and report["solver_hold_offset_m"] < 0.5
        seg = next(s for s in off if s[0] <= t_fs <= s[1])
        assert seg[1] >= seen["taken_at"] - 0.1  # it stayed in OFFBOARD, holding, until the pilot took it
        # 5. one-way telemetry loss (1.5 s < heartbeat_timeout_s): the state goes stale -> failsafe; its holds still
        # reach the autopilot, which stays in OFFBOARD and holds the frozen pose; no attitude setpoint after the
        # failsafe (the companion waits for the pilot's next handover, also once it hears the vehicle again)
        l0, l1 = fault_window(f.events, "telemetry_loss")
        t_fs = next(t for t in fs if t > l0)
        report["telemetry_loss_failsafe_after_s"] = round(t_fs - l0, 3)
        assert t_fs - l0 < cfg.failsafe.state_timeout_s + 0.5
        t_stop = PILOT_STOP_S  # sim s: the pilot script stopped the companion then
        # no attitude goes out once the state is older than MAX_PREDICT_S (+ 0.1 s: a stream period, the tlog's
        # clock mapping): it would be flown open-loop; holds instead, which the autopilot closes on its own
        after = [t for t in att_sim if l0 + MAX_PREDICT_S + 0.1 < t <= t_stop]
        report["telemetry_loss_last_attitude_after_s"] = round(max([t - l0 for t in att_sim if l0 <= t <= t_stop],
                                                                   default=-1.0), 3)  # fmt: skip
        assert not after, f"{len(after)} attitude setpoints on a stale state after the telemetry loss"
        report["telemetry_loss_sink_m"] = round(float(f.positions(l0, l0 + 0.05)[0][2] - np.min(
            f.positions(l0, t_stop)[:, 2])), 3)  # fmt: skip
        assert report["telemetry_loss_sink_m"] < 0.3
        seg = next(s for s in off if s[0] <= l0 <= s[1])
        assert seg[1] >= t_stop - 0.1, report["modes"]  # the holds got through: still OFFBOARD at the stop
        # the failsafe's hold is the last pose the companion heard (frozen); the vehicle, moving then, brakes,
        # overshoots and comes back to it (the autopilot's response: reported; 0.9 m from 1.6 m/s in one run, still
        # coming back at l1). (From the failsafe on: before it, holds for a plan gone stale hold the pose of their
        # time, which on a slow machine was 1.1 cm from the last one heard, a hold sent 0.08 s before the loss.)
        at_loss = f.positions(l0, l0 + 0.05)[0]
        holds = [m for t, d, m in f.recs if d == "out" and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                 and t_fs <= f.sim(t) <= t_stop]  # fmt: skip
        targets = np.asarray([[m.y, m.x, -m.z] for m in holds])  # NED -> ENU
        assert len(holds) > 100 and np.ptp(targets, axis=0).max() < 1e-6  # one frozen pose
        report["telemetry_loss_hold_target_from_loss_pose_m"] = round(float(np.linalg.norm(targets[0] - at_loss)), 3)
        assert report["telemetry_loss_hold_target_from_loss_pose_m"] < 0.15
        report["telemetry_loss_hold_overshoot_m"] = round(float(np.max(np.linalg.norm(
            f.positions(l0, t_stop) - at_loss, axis=1))), 3)  # fmt: skip
        hold = f.positions(t_stop - 1.0, t_stop)
        report["telemetry_loss_hold_drift_m"] = round(float(np.max(np.linalg.norm(hold - hold[0], axis=1))), 3)
        report["telemetry_loss_hold_offset_m"] = round(float(np.linalg.norm(hold[-1] - targets[0])), 3)
        assert report["telemetry_loss_hold_drift_m"] < 0.3 and report["telemetry_loss_hold_offset_m"] < 0.5
    finally:
        print("pilot faults flight:", json.dumps(report))


# ------------------------------------------------------------------------------------------ flight 3: load
LOAD_ON_SIM_S = 9.0  # sim s: busy processes (other software on the onboard computer) from then ...
# ... for this many wall seconds: the mission's duration counts the companion's (wall) clock, and the SITL's clock slips
# under load (a CI run, 2026-12-21: 25 s of tracking were 16.2 sim s, so a load until sim 19 s outlasted the landing)
LOAD_WALL_S = 8.0
LOAD_DURATION_S = 25.0  # s tracking in OFFBOARD (the load ends ~15 s in; leaving overload takes 2-8 windows), then land
# The control loop at 50 Hz in the overload flight: the load must be what overloads the computer, so it needs capacity
# to spare without it. On a 2-3x slower CI machine (2026-12-21) the 100 Hz loop was overloaded from its first second
# and never left it (the clearing check failed in every run); at 50 Hz there a run entered and left overload twice
# before the load, was overloaded all through the load and gave it up 1.69 s after it.
# The load: busy processes on the control threads' core (runtime.control_cpus, [0] by default): other software that
# lands there, as the OS may put it on any core the control threads are not isolated from. It must overload the loop.
# Issue 14's load, one busy process per core, need not overload it once the control threads are pinned: two per core,
# spread over the cores, did not overload it in a CI run (2026-12-22), pinned or not (0 overloaded ticks, 17-22 of
# 1223-1247 cycles late): the scheduler favours the control threads, which sleep most of a period, over busy ones on a
# core of their own. (One pinned to each core, the loop at 100 Hz, 2 runs: overloaded, because one is on the control
# core, the stream at 99.5-100 Hz; that flight was dropped for CI's 15 minutes, 2026-12-22.) On the control core, one
# run each here (2-core machine, 2026-12-22, 50 Hz): 4 processes cut the control cycles to 29 a second, 8 to 16.9 and
# 10.7 (2 runs), 12 to 4.4 (the stream at 98.6 / 79.1-81.4 / 52.4 Hz; 396 stale holds with 12); each entered overload
# 0.57-0.91 s after the load. 8: a third of the ticks ran or fewer (a machine about 1.5x as fast would run half, the
# threshold), and the object stayed in view 89-100 % of the load (26 % with 12). With 12, two more runs ended in the
# supervisor's stall failsafe ("no fresh setpoint for 0.54 s"): past what the flight can ride out on this machine. The
# loop at 50 Hz (above).
# The overload flight's event loop at normal priority (runtime.control_priority 0), as it was measured: it models other
# software at the control threads' priority, or a computer that refuses the priority.
LOAD_SET = ("runtime.control_rate_hz=50", "runtime.control_priority=0")
# How many busy processes overload the loop and how many stall it depends on the machine: 8 passed 4 runs here and
# a CI run, then in a slower hour (auto faults flight cycle median 10.9 ms) the flight ended in the stall failsafe.
# So the load grows as other software would, until the companion says it is overloaded: LOAD_START processes, then
# LOAD_STEP more each LOAD_STEP_S while no `overload` is in the flight log, at most LOAD_MAX.
LOAD_START, LOAD_STEP, LOAD_STEP_S, LOAD_MAX = 4, 2, 1.0, 16


def _load_script(clock: GcsClock, stop: threading.Event, seen: dict, cpus: set[int], log_dir: Path) -> None:
    """A thread: at LOAD_ON_SIM_S start LOAD_START ``while True: pass`` processes on ``cpus``, add LOAD_STEP each
    LOAD_STEP_S until the flight log in ``log_dir`` has an ``overload`` event (or LOAD_MAX), LOAD_WALL_S later kill
    them."""
    while clock.sim_s < LOAD_ON_SIM_S and not stop.is_set():
        time.sleep(0.01)
    burn = f"import os\nos.sched_setaffinity(0, {sorted(cpus)})\nwhile True: pass"
    log = next(iter(sorted(log_dir.glob("flight-*.jsonl"))), None)
    state = {"offset": 0, "overloaded": False}

    def overloaded() -> bool:  # overloaded now, or since the load began (the flight log's events, read as they come)
        if log is not None and not state["overloaded"]:
            with open(log, "rb") as f:
                f.seek(state["offset"])
                new = f.read()
            new = new[: new.rfind(b"\n") + 1]  # whole lines only
            state["offset"] += len(new)
            for line in new.splitlines():
                if b'"event":"overload' in line:
                    state["overloaded"] = b'"event":"overload"' in line  # (an overload_cleared clears it)
        return state["overloaded"]

    overloaded()  # the state when the load begins (a slow machine may be overloaded already)
    burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(LOAD_START)]
    seen["load_on_sim_s"], seen["load_cpus"], t_on = clock.sim_s, sorted(cpus), time.monotonic()
    t_add = t_on
    try:
        while time.monotonic() - t_on < LOAD_WALL_S and not stop.is_set():
            if not overloaded() and len(burners) < LOAD_MAX and time.monotonic() - t_add >= LOAD_STEP_S:
                burners += [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(LOAD_STEP)]
                t_add = time.monotonic()
            time.sleep(0.05)
    finally:
        seen["load_processes"] = len(burners)
        for p in burners:
            p.kill()
            p.wait()
        seen["load_off_sim_s"] = clock.sim_s


@pytest.mark.slow
@pytest.mark.asyncio
async def test_busy_processes_on_the_control_core_the_overload_is_shed_and_given_up_and_the_stream_holds(tmp_path):
    from slot_companion.runtime.cpu_scheduling import split_cpus
    from slot_companion.runtime.service import serve
    from slot_companion.runtime.streamer import RESEND_PERIODS

    cfg = load_config([], [*FLIGHT_SET, f"runtime.state_dir={tmp_path}", *LOAD_SET])
    sitl = start_sitl(tmp_path, duration_s=90.0)
    clock, stop, seen = GcsClock(sitl.gcs_port), threading.Event(), {}
    split = split_cpus(cfg.runtime.control_cpus)  # the control threads' CPUs; all of them when not pinned
    control = split[0] if isinstance(split, tuple) else os.sched_getaffinity(0)
    loader = threading.Thread(target=_load_script, args=(clock, stop, seen, control, tmp_path), daemon=True)
    loader.start()
    try:
        result, log_path = await serve(
            cfg, url=f"udpin:127.0.0.1:{sitl.companion_port}", camera_url=f"sitl://127.0.0.1:{sitl.camera_port}",
            mission=Mission(duration_s=LOAD_DURATION_S), log_dir=str(tmp_path), start_mode="auto",
            install_signal_handlers=False,
        )  # fmt: skip
    finally:
        stop.set()
        loader.join(5.0)
        clock.close()
        sitl.stop()
    f = FlightView(cfg, Path(log_path), sitl)
    c = f.summary["counters"]
    report: dict = {"load": seen, "counters": {k: c.get(k) for k in (
        "overload_transitions", "overloaded_ticks", "frames_shed", "skipped_cycles", "missed_deadlines", "cycles",
        "setpoints_resent", "stale_holds", "view_slots_deferred")}}  # fmt: skip
    try:
        assert result.status == "completed", (result.status, result.reason)
        on, off = seen["load_on_sim_s"], seen["load_off_sim_s"]
        segs = mode_segments(f.samples)
        t_off = next(a for a, _, m in segs if m == "OFFBOARD")
        t_land = next(a for a, _, m in segs if m == "AUTO.LAND")
        assert t_off < on and off < t_land, (segs, seen)  # the load fell inside the tracking
        report["min_altitude_m"] = round(assert_never_near_ground(f.samples, t_off, t_land), 3)
        report["setpoints"] = check_setpoints(f.recs, cfg)
        # the overload is seen, reported and shed while the load runs, and given up once it stopped
        ov, cleared = f.event_sim("overload"), f.event_sim("overload_cleared")
        report["overload_s"], report["overload_cleared_s"] = [round(t, 2) for t in ov], [round(t, 2) for t in cleared]
        def overloaded_at(t: float) -> bool:
            marks = sorted([(x, True) for x in ov] + [(x, False) for x in cleared])
            return bool([m for x, m in marks if x <= t]) and [m for x, m in marks if x <= t][-1]

        under = [overloaded_at(t) for t in np.arange(on + 2.0, off, 0.1)]
        report["overloaded_share_of_load"] = round(float(np.mean(under)), 3)  # reported
        report["transitions_under_load"] = sum(on < t < off for t in [*ov, *cleared])
        # the defined degradation: frames shed (view plans and OT-MPC solves: tests/test_overload.py)
        assert c["frames_shed"] > 0, report
        # overloaded soon after the load starts (the window needs 1 s of ticks; the SITL's clock slips under load;
        # measured 0.7-2.4 s after it, 2-core machine, 2026-12-21, 4 runs), or already when it starts: two CI runs
        # (2026-12-22) were on a machine overloaded without the load, one entered at 8.05 s for a load at 9.0 s ...
        after = 0.0 if overloaded_at(on) else min((t - on for t in ov if t > on), default=float("inf"))
        report["overloaded_after_load_s"] = round(after, 2)
        assert after <= 3.5, report
        # ... and it does not flap: what shedding absorbs may leave it under the load, and a relapse doubles the
        # dwell (runtime.overload.max_leave_windows; tests/test_overload.py), so at most one more entry while the
        # load runs. Measured (2-core machine, 2026-12-21): with the doubling 1 or 3 transitions in 8 s of load,
        # the load's share overloaded 0.67-1.0 (3 runs); without it 1-3 in 8-10 s, 0.28-1.0 (5 runs)
        assert report["transitions_under_load"] <= 3, report
        # given up after the load (measured 1.27-1.34 s after it on a quiet machine with leave_windows 2, 0.7-0.9 s
        # with 1; 4.5 s, with 1, in a CI run whose machine was near the threshold without the load: it was
        # overloaded at 2.8-6.8 s and 7.8 s before the load too)
        # (or already under it, when shedding absorbed the load); a relapse's dwell makes it up to 4 s. On a machine
        # near the threshold without the load it may come back later: a run in a slow hour (2026-12-22) gave it up
        # 3.6 s after the load and was overloaded again at the landing, 10 s after it (reported)
        # Judged only when the load made the overload: a machine that was overloaded already when the load began
        # (a CI check in a slow hour, 2026-12-22: overloaded at 3.9-6.4 s and from 7.9 s, load at 9 s, bench cycle
        # median 6.5 ms against 3.6) has nothing to give up when the load stops (reported, with a warning)
        report["overloaded_before_load"] = overloaded_at(on)
        if report["overloaded_before_load"]:
            warnings.warn(f"the machine was overloaded before the load: its giving up not judged ({report})",
                          stacklevel=1)
        else:
            assert not overloaded_at(off) or any(off < t < t_land for t in cleared), report
        if overloaded_at(off):
            report["overload_given_up_after_load_s"] = round(min(t for t in cleared if t > off) - off, 2)
        report["overloaded_at_landing"] = overloaded_at(t_land)
        # the stream: its rate under load, and no tracking setpoint on the wire longer than the re-send bound
        out = [(float(t), m) for t, d, m in f.recs if d == "out" and m.get_type() in (
            "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")]  # fmt: skip
        t_out = f.sim(np.asarray([t for t, _ in out]))
        n_load = int(np.sum((t_out >= on) & (t_out < off)))
        report["setpoint_rate_under_load_hz"] = round(n_load / (off - on), 1)
        report["object_in_image_under_load"] = round(f.in_image(on, off), 3)  # reported: the load's cost
        report["object_in_image_before_load"] = round(f.in_image(t_off + 2.0, on), 3)
        report["cycles_per_s_under_load"] = round(float(np.sum((f.cycle_t >= on) & (f.cycle_t < off))) / (off - on), 1)
        wall = np.asarray([t for t, _ in out])
        gaps = np.diff(wall[(t_out >= on) & (t_out < off)])
        report["max_setpoint_gap_under_load_s"] = round(float(gaps.max()), 3)
        period = 1.0 / cfg.runtime.control_rate_hz
        longest, run0, prev = 0.0, None, None
        for t, m in out:
            key = (tuple(m.q), m.thrust) if m.get_type() == "SET_ATTITUDE_TARGET" else None
            if key is not None and key == prev:
                longest = max(longest, t - run0)
            else:
                run0 = t
            prev = key
        report["longest_unchanged_attitude_s"] = round(longest, 4)
        # the bound, half a period (a stage is picked that early), the sends' jitter under this load: measured 19.9-26.7
        # ms in 3 runs, 32.2 ms in one CI run (2 periods + half + 7 ms)
        assert longest <= RESEND_PERIODS * period + 0.5 * period + 0.010, report
    finally:
        print("load flight:", json.dumps(report))
