"""``slot-companion fly``: the SITL mission. Start the bundled SITL (``python -m sitl``) as a subprocess on
free loopback ports, fly the daemon against it over MAVLink (UDP) and the camera socket (TCP), stop both
cleanly, and summarise the flight log and the SITL's ground-truth log.

The summary is computed from ground truth only after the flight (the companion never reads it):
mode timeline, time in OFFBOARD, altitude, vehicle-object distance and how often the object was in the
image while in OFFBOARD, and whether the vehicle ended landed and disarmed.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..mavlink.link import LinkError
from ..runtime.cpu_scheduling import pin, split_cpus
from ..runtime.flight_log import read_flight_log
from ..runtime.mission import Mission, MissionResult
from ..runtime.pipeline import Pipeline
from ..runtime.service import serve
from ..timing import timing_summary

SITL_START_TIMEOUT_S = 20.0
SITL_STOP_TIMEOUT_S = 10.0


def free_port(kind: int) -> int:
    """A currently free loopback port (``socket.SOCK_DGRAM`` or ``SOCK_STREAM``)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sitl_pythonpath() -> str:
    import sitl

    root = str(Path(sitl.__file__).resolve().parent.parent)
    old = os.environ.get("PYTHONPATH", "")
    return root if not old else root + os.pathsep + old


def start_sitl(scenario: str, companion_port: int, camera_port: int, gt_log: Path, duration_s: float,
               seed: int | None, stderr_path: Path, gcs_port: int = 0, faults=()) -> subprocess.Popen:  # fmt: skip
    """The bundled SITL as a subprocess on loopback (``gcs_port`` 0: no ground-station endpoint); ``faults``:
    its timed fault specs (``KIND@T[+DURATION][:KEY=VALUE,...]``, docs/sitl.md)."""
    cmd = [sys.executable, "-m", "sitl", "--scenario", scenario, "--companion-port", str(companion_port),
           "--gcs-port", str(gcs_port), "--host", "127.0.0.1", "--camera-port", str(camera_port), "--log", str(gt_log),
           "--duration", f"{duration_s:g}"]  # fmt: skip
    if seed is not None:
        cmd += ["--seed", str(seed)]
    for spec in faults:
        cmd += ["--fault", spec]
    env = dict(os.environ, PYTHONPATH=_sitl_pythonpath())
    with open(stderr_path, "w") as err:
        # its own session: a Ctrl-C in the terminal reaches only the companion, which lands, then stops the SITL
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True)


def stop_sitl(proc: subprocess.Popen) -> int | None:
    """SIGINT (the SITL stops cleanly), then SIGKILL after ``SITL_STOP_TIMEOUT_S``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(SITL_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode


# ------------------------------------------------------------------------------------------ summaries
def _in_image(cam_pos, R_w_c, obj, cam_cfg) -> bool:
    p = np.asarray(R_w_c).T @ (np.asarray(obj) - np.asarray(cam_pos))  # paper camera frame: +x optical axis
    if p[0] <= 0.05:
        return False
    u = cam_cfg.cx_px - cam_cfg.fx_px * p[1] / p[0]
    v = cam_cfg.cy_px - cam_cfg.fy_px * p[2] / p[0]
    return 0.0 <= u < cam_cfg.width_px and 0.0 <= v < cam_cfg.height_px


def ground_truth_summary(path: str | Path, cam_cfg) -> dict:
    """What the SITL's ground truth says about the flight (times in simulated seconds)."""
    modes: list[tuple[float, str]] = []
    t_armed = t_disarmed = None
    off_t, off_slip, dist, dist_xy, seen, alt = [], [], [], [], [], []
    from sitl.runner import ground_truth_samples

    last = None
    for r in ground_truth_samples(path):
        last = r
        if not modes or modes[-1][1] != r["mode"]:
            modes.append((r["t_s"], r["mode"]))
        if r["armed"] and t_armed is None:
            t_armed = r["t_s"]
        if not r["armed"] and t_armed is not None and t_disarmed is None:
            t_disarmed = r["t_s"]
        alt.append(r["pos_w_m"][2])
        if r["mode"] == "OFFBOARD":
            off_t.append(r["t_s"])
            off_slip.append(r.get("slipped_s", 0.0))
            if r["object_pos_w_m"] is not None:
                d = np.asarray(r["object_pos_w_m"]) - np.asarray(r["pos_w_m"])
                dist.append(float(np.linalg.norm(d)))
                dist_xy.append(float(np.linalg.norm(d[:2])))
                seen.append(_in_image(r["cam_pos_w_m"], r["R_w_c"], r["object_pos_w_m"], cam_cfg))
    if last is None:
        raise ValueError(f"{path}: no ground-truth samples")
    out = {
        "modes": [[round(t, 2), m] for t, m in modes],
        "t_armed_s": t_armed, "t_disarmed_s": t_disarmed,
        "offboard_s": round(off_t[-1] - off_t[0], 2) if off_t else 0.0,  # simulated s
        # simulated s the SITL's clock slipped in OFFBOARD (too slow a machine): the companion's wall clock ran
        # offboard_s + this; what it flew in them the simulation never saw
        "offboard_slipped_s": round(off_slip[-1] - off_slip[0], 2) if off_t else 0.0,
        "max_altitude_m": round(max(alt), 3),
        "final": {"armed": last["armed"], "landed_state": last["landed_state"], "mode": last["mode"],
                  "altitude_m": round(last["pos_w_m"][2], 3)},
    }  # fmt: skip
    if dist:
        out["offboard_distance_m"] = {"mean": round(float(np.mean(dist)), 3), "min": round(min(dist), 3),
                                      "max": round(max(dist), 3), "mean_horizontal": round(float(np.mean(dist_xy)), 3)}
        out["object_in_image_pct"] = round(100.0 * float(np.mean(seen)), 1)
    return out


def flight_log_summary(path: str | Path) -> dict:
    """Counts from the companion's flight log: cycles, modes and setpoint sources, cycle time."""
    _, records = read_flight_log(path)
    sources: dict[str, int] = {}
    modes: dict[str, int] = {}
    cycle_ms, errors, summary = [], 0, None
    tr_p = []
    series: dict[str, list] = {"state_age_ms": [], "state_predicted_ms": [], "frame_age_ms": [], "ot_mpc_ms": [],
                               "low_level_ms": []}  # fmt: skip
    for r in records:
        kind = r.get("kind")
        if kind == "cycle":
            cycle_ms.append(r.get("cycle_ms", math.nan))
            if "error" in r:
                errors += 1
                continue
            sp, st = r.get("setpoint"), r.get("status") or {}
            inp = r.get("inputs") or {}
            ot_ms, ll_ms = (st.get("ot_mpc") or {}).get("solve_ms"), (st.get("low_level_plan") or {}).get("solve_ms")
            for key, v_s in (("state_age_ms", inp.get("state_age_s")), ("frame_age_ms", inp.get("frame_age_s")),
                             ("state_predicted_ms", inp.get("state_predicted_s")),
                             ("ot_mpc_ms", None if ot_ms is None else ot_ms / 1e3),
                             ("low_level_ms", None if ll_ms is None else ll_ms / 1e3)):  # all in s here
                if v_s is not None:
                    series[key].append(v_s)
            if sp is not None:
                sources[sp["source"]] = sources.get(sp["source"], 0) + 1
            m = st.get("mode")
            modes[m] = modes.get(m, 0) + 1
            obj = st.get("object") or {}
            if obj.get("tr_p_m2") is not None and m == "track":
                tr_p.append(obj["tr_p_m2"])
        elif kind == "summary":
            summary = r
    finite_s = [c / 1e3 for c in cycle_ms if c is not None and math.isfinite(c)]
    out = {"cycles": len(cycle_ms), "pipeline_errors": errors, "setpoint_sources": sources, "pipeline_modes": modes,
           "complete": summary is not None}  # fmt: skip
    if finite_s:
        out["cycle_ms"] = timing_summary(finite_s)
    for key, samples in series.items():  # ages at each solve (s) and the planners' solve times, as ms summaries
        if samples:
            out[key] = timing_summary(samples)
    if tr_p:
        out["tracking_tr_p_m2_mean"] = float(np.mean(tr_p))
    return out


# ------------------------------------------------------------------------------------------ the mission
def _pin_sitl(config, cpus: set[int], pid: int) -> list[int] | str:
    """Pin the SITL (``pid``) to perception's ``cpus``, off the control CPUs: it stands in for the autopilot's own
    board. Not when perception is the navigation (``runtime.state_source: vision``): then the SITL is left to the
    OS scheduler, which also gives it the control core's spare time. Pinned beside the VIO on a 2-core machine
    (2026-12-22, 10 s ``ellipse``), the SITL and the perception process overran their core: frames took 26-28 ms
    (median) against 16 ms, the estimate reached the planners 0.41-0.51 s old, and both flights ended in the
    minimum-altitude failsafe; not pinned, both completed (estimate at most 0.11 s old). Flying on the autopilot's
    state, pinning it keeps the control core's event-loop lag p99 at 3.1-3.3 ms against 6.2-8.9 ms (2 runs each).
    Returns the CPUs, or why not pinned."""
    if config.runtime.state_source == "vision":
        return "not pinned: flying on vision"
    return sorted(cpus) if pin(cpus, pid=pid) is not None else "refused"


def fly(
    config,
    *,
    scenario: str = "ellipse",
    duration_s: float = 20.0,
    seed: int | None = None,
    log_dir: str | None = None,
    on_status=None,
    faults: tuple[str, ...] = (),
) -> tuple[MissionResult, dict]:
    """Fly the SITL mission; returns (result, summary). ``on_status(line)``: the daemon's live status line
    twice a second, then ``on_status(None)`` at the end. ``faults``: the SITL's timed faults (specs as its
    ``--fault``, on its clock). ``summary["ok"]``: mission completed, OFFBOARD held for the duration and the
    vehicle ended landed and disarmed (by ground truth). ``summary["cpus"]``: the CPUs of the control threads,
    of perception and of the SITL (``runtime.control_cpus``; None: not pinned; a refusal's text)."""
    from sitl.faults import check_schedule, parse_fault_spec
    from sitl.scenario import load_scenario  # the mission runner may import sitl

    load_scenario(scenario)  # a bad scenario is a one-line ScenarioError (ValueError) before anything starts
    check_schedule([parse_fault_spec(f) for f in faults])  # a bad spec: one-line FaultError (ValueError)
    out_dir = Path(log_dir or config.runtime.log_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # each mission flies a fresh SITL boot: its restart-guard markers live with its logs
    config = config.model_copy(update={"runtime": config.runtime.model_copy(update={"state_dir": str(out_dir)})})
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    gt_path, err_path = out_dir / f"sitl-{stamp}-{os.getpid()}.jsonl", out_dir / f"sitl-{stamp}-{os.getpid()}.stderr"
    mav_port, cam_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    mission = Mission(duration_s=duration_s)
    sitl_duration = duration_s + mission.takeoff_timeout_s + mission.land_timeout_s + 30.0
    t0 = time.monotonic()
    # built before the SITL starts, whose world runs from its start: a first run compiles the planners (~30 s)
    pipeline = Pipeline(config, np.random.default_rng(0 if seed is None else seed))
    proc = start_sitl(scenario, mav_port, cam_port, gt_path, sitl_duration, seed, err_path, faults=faults)
    split = split_cpus(config.runtime.control_cpus)
    cpus: dict | str | None = split if not isinstance(split, tuple) else {
        "control": sorted(split[0]), "perception": sorted(split[1]), "sitl": _pin_sitl(config, split[1], proc.pid)}
    try:
        result, log_path = asyncio.run(serve(
            config, url=f"udpin:127.0.0.1:{mav_port}", camera_url=f"sitl://127.0.0.1:{cam_port}",
            mission=mission, log_dir=str(out_dir), start_mode="auto",
            on_status=on_status, pipeline=pipeline,
        ))  # fmt: skip
        if on_status is not None:
            on_status(None)  # end the live line
    finally:
        sitl_rc = stop_sitl(proc)
    summary: dict = {"result": result.status, "reason": result.reason, "wall_s": round(time.monotonic() - t0, 1),
                     "flight_log": log_path, "ground_truth_log": str(gt_path), "sitl_exit": sitl_rc,
                     "timings_s": result.timings, "cpus": cpus, "daemon": {k: result.counters.get(k) for k in (
                         "setpoint_rate_hz", "setpoints_sent", "setpoints_resent", "hold_setpoints_sent",
                         "stale_holds", "stale_state_holds", "max_setpoint_gap_s", "setpoint_interval_ms", "cycles",
                         "skipped_cycles", "rephased_cycles", "missed_deadlines", "on_time_share", "control_slips",
                         "loop_lag_ms", "pipeline_errors", "rejected_setpoints", "frames", "frames_skipped", "cycle_ms",
                         "perception_ms", "view_planner_ms", "view_slots_deferred", "overload_transitions",
                         "overloaded_ticks", "frames_shed", "frames_stale", "frames_state_old", "imu_forwarded",
                         "imu_rejected", "hover_thrust")}}  # fmt: skip
    try:
        summary["flight_log_summary"] = flight_log_summary(log_path)
        gt = ground_truth_summary(gt_path, config.camera)
        summary["ground_truth"] = gt
        landed = not gt["final"]["armed"] and gt["final"]["landed_state"] == 1
        summary["ok"] = bool(result.ok and landed and gt["offboard_s"] + gt["offboard_slipped_s"] >= 0.9 * duration_s)
        summary["plot"] = _plot(log_path, gt_path, config)
    except (OSError, ValueError, KeyError) as exc:
        summary["summary_error"] = str(exc)
        summary["ok"] = False
        try:
            summary["sitl_stderr"] = err_path.read_text()[-2000:]
        except OSError:
            pass
    return result, summary


def _plot(log_path, gt_path, config) -> str | None:
    """The flight's figure next to its log (``evaluation.plots``); None (and the reason logged) if it fails."""
    import logging

    from .plots import fig_flight, load_flight

    try:
        track = load_flight(log_path, gt_path)
        oc = config.ot_mpc
        return fig_flight(track, Path(log_path).with_suffix(".png"), (oc.d_min_m, oc.d_max_m))
    except Exception as exc:  # noqa: BLE001 - a figure must never cost the mission its summary
        logging.getLogger(__name__).warning("no flight plot: %s: %s", type(exc).__name__, exc)
        return None


def _live_line(line: str | None) -> None:
    """The terminal's one-line status, rewritten in place; None ends it."""
    if line is None:
        print(file=sys.stderr)
    else:
        print("\r" + line[:160], end="", file=sys.stderr, flush=True)


def fly_command(config, args) -> int:
    """``slot-companion fly``: print the summary; exit 0 when ``summary["ok"]``, 1 otherwise, 2 bad input."""
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not args.duration > 0:
        print("error: --duration must be > 0", file=sys.stderr)
        return 2
    live = None if args.json or not sys.stderr.isatty() else _live_line
    try:
        _, summary = fly(config, scenario=args.scenario, duration_s=args.duration, seed=args.seed,
                         log_dir=args.log_dir, on_status=live, faults=tuple(args.fault or ()))  # fmt: skip
    except (LinkError, ValueError, OSError) as exc:  # e.g. an unwritable log directory: one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary) if args.json else json.dumps(summary, indent=2))
    return 0 if summary["ok"] else 1
