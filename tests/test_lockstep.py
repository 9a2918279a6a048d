"""Lockstep evaluation: the pipeline flies the in-process SITL (rendered frames, simulated clock) and is scored.

Seeded and on a simulated clock: nothing here depends on wall time (the view planner's time budget
is replaced by its sample cap in lockstep). Each slow run takes about 6-15 s of wall time.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from sitl.scenario import load_scenario
from slot_companion.config import load_config
from slot_companion.evaluation.lockstep import ExitStatus, run_lockstep

CFG = load_config()


def _ellipse_starting_at(t_start_s: float):
    sc = load_scenario("ellipse")
    motion = dataclasses.replace(sc.robot.motion, t_start_s=t_start_s)
    return dataclasses.replace(sc, robot=dataclasses.replace(sc.robot, motion=motion))


def _check_tracked(r, max_object_error_m: float, min_near_band: float):
    m = r.metrics
    assert r.exit_status is ExitStatus.COMPLETED, r.message
    assert m["acquired_at_s"] is not None and m["acquired_at_s"] < 2.0  # found within 2 s (search from gimbal 0)
    tr = m["tr_p_m2"]
    assert tr["final"] < tr["first"] < tr["prior"]  # information accrues from the first measurement on
    assert m["object_error_predictor_m"]["mean"] < max_object_error_m
    assert m["distance_m"]["near_band_share_after_settle"] >= min_near_band
    s = r.series
    assert np.all(np.isfinite(s["thrust"])) and np.all((s["thrust"] >= 0) & (s["thrust"] <= 1))
    assert m["supervisor"]["fallback_hover"] == 0 and m["supervisor"]["rejected"] == 0
    assert m["setpoints_refused_by_autopilot"] == 0


@pytest.mark.slow
def test_station_sl_mpc_tracks_the_object_and_keeps_the_distance():
    r = run_lockstep(CFG, "station", 8.0, seed=0)
    _check_tracked(r, max_object_error_m=0.02, min_near_band=0.9)
    m = r.metrics
    assert m["object_in_image_share"] > 0.95
    assert m["solvers"]["sl_mpc"]["statuses"].get("failed", 0) == 0
    assert m["solvers"]["view_planner"]["calls"] >= 70  # 10 Hz while tracking
    assert m["vo"]["frames"] >= 230 and m["vo"]["ate_m"] is not None
    assert m["timing"]["wall_per_sim_s"] > 0


@pytest.mark.slow
def test_ellipse_moving_object_is_tracked():
    """The bundled ellipse with the robot starting to drive at t = 1 s (instead of 10 s), 10 s flown.

    With an object-dominant view weight (the paper's "rather large" w_T): at w_T = 10 and at the
    default 100 the view planner can turn the camera to nearby floor texture and the robot leaves the
    image (at 100, seeds 0 and 1 of this run lose it, 2 and 3 do not; see docs/results/closed-loop.md).
    """
    cfg = load_config([], ["view_planner.w_t=300"])
    r = run_lockstep(cfg, _ellipse_starting_at(1.0), 10.0, seed=1)
    _check_tracked(r, max_object_error_m=0.1, min_near_band=0.8)
    assert r.metrics["object_in_image_share"] > 0.95
    s = r.series
    moved = np.linalg.norm(s["obj"][-1] - s["obj"][0])
    assert moved > 1.5  # the robot really drove (0.25 m/s for 9 s along the ellipse)


@pytest.mark.slow
def test_pampc_low_level_completes_and_tracks():
    cfg = load_config([], ["runtime.low_level=pampc"])
    r = run_lockstep(cfg, "station", 6.0, seed=0)
    assert r.metrics["low_level"] == "pampc"
    assert r.exit_status is ExitStatus.COMPLETED, r.message
    assert r.metrics["acquired_at_s"] is not None
    assert r.metrics["object_error_predictor_m"]["mean"] < 0.02
    assert r.metrics["solvers"]["view_planner"]["calls"] == 0  # PAMPC replaces the view planner
    assert np.all(np.isfinite(r.series["thrust"]))


def test_short_runs_are_deterministic_and_the_log_is_json_lines(tmp_path):
    log = tmp_path / "run.jsonl"
    a = run_lockstep(CFG, "station", 0.6, seed=3, log_path=log)
    b = run_lockstep(CFG, "station", 0.6, seed=3)
    assert a.exit_status is ExitStatus.COMPLETED
    assert np.array_equal(a.series["p"], b.series["p"])
    assert np.array_equal(a.series["tr_p"], b.series["tr_p"], equal_nan=True)
    lines = log.read_text().splitlines()
    assert "header" in json.loads(lines[0]) and len(lines) == 1 + len(a.series["t"])
    row = json.loads(lines[-1])
    assert row["setpoint"]["source"] in ("sl_mpc", "fallback_shifted") and "status" in row

    def no_nan(name):
        raise ValueError(f"{name} is not JSON")

    first = json.loads(lines[1], parse_constant=no_nan)  # strict JSON: no NaN before the object is seen
    assert first["obj_est"] == [None, None, None]


def test_cli_eval_run_json_and_bad_input():
    cmd = [sys.executable, "-m", "slot_companion", "eval", "run", "--scenario", "station", "--duration", "0.5",
           "--json"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    (row,) = json.loads(p.stdout)["rows"]
    assert row["exit_status"] == "completed" and row["scenario"] == "station"
    assert {"high", "low", "seeds", "mean_trace_P", "mean_distance_m", "nees", "ate_m", "rpe_m", "failed"} <= set(row)
    p = subprocess.run(cmd[:6] + ["no_such_scenario"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "unknown scenario" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(cmd[:6] + ["/etc/passwd"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.splitlines()) == 1 and len(p.stderr) < 300, p.stderr  # a short excerpt
    p = subprocess.run(cmd[:4], capture_output=True, text=True, timeout=60)  # eval with no subcommand
    assert p.returncode == 2 and "subcommand" in p.stderr


def test_object_lost_with_land_action_ends_the_run_landing():
    """The robot jumps 11 m away at t = 1 s: tracking is lost after object_estimator.lost_timeout_s and,
    with failsafe.object_lost_action = land, the run ends as OBJECT_LOST with the autopilot landing."""
    from sitl.objects import WaypointMotion

    sc = load_scenario("station")
    jump = WaypointMotion(((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.01, 8.0, 8.0)))
    sc = dataclasses.replace(sc, robot=dataclasses.replace(sc.robot, motion=jump))
    cfg = load_config([], ["failsafe.object_lost_action=land"])
    r = run_lockstep(cfg, sc, 5.0, seed=0)
    assert r.exit_status is ExitStatus.OBJECT_LOST, r.message
    t_end = r.series["t"][-1]
    assert 1.0 + cfg.object_estimator.lost_timeout_s <= t_end < 1.0 + cfg.object_estimator.lost_timeout_s + 0.5


def test_flying_on_the_visual_inertial_estimate_holds():
    """lab_station, 4 s, naive chasing on the vision state, without the chase's localizability term: with the
    SITL's IMU, the VIO holds through the feature-poor views of the search. Measured: ATE 1.73 cm, lost 0.03 s, no
    reset. Bounds with margin: ATE <= 5 cm, lost <= 0.1 s, no reset. (VO alone: 0.93 cm, no reset, now that the
    estimate is carried to the control time by the autopilot's displacement; 7.2 cm and 3 resets when its own
    noisy velocity carried it. The VIO's bridging of a featureless stretch is shown in test_vio_sitl.py.)"""
    from slot_companion.config import SITL_SENSOR_PATH

    base = ["runtime.state_source=vision", "ot_mpc.w_p=0", "ot_mpc.w_features=0"]
    vio = run_lockstep(load_config([SITL_SENSOR_PATH], [*base, "runtime.vision_estimator=vio"]), "lab_station", 4.0)
    assert vio.exit_status is ExitStatus.COMPLETED
    a = vio.metrics["vo"]
    assert a["frames"] >= 110 and a["resets"] == 0 and a["lost_s"] <= 0.1 and a["ate_m"] <= 0.05, a


def test_resets_count_re_anchors_after_a_steady_fix_not_the_starts_anchoring_attempts():
    """A start that sees few features tries to anchor every frame, with short fixes between (the reset counter
    climbs 0..5): its initialization, not re-anchors. Once localized for 1 s (30 frames), each reset is one."""
    from slot_companion.evaluation.lockstep import _vo_metrics

    n = 80
    lost = [True] * 3 + [False] * 5 + [True] * 2 + [False] * 40 + [True] * 5 + [False] * 25
    reset = [0, 1, 2] + [2] * 5 + [3, 5] + [5] * 40 + [5, 5, 5, 5, 6] + [6] * 25
    p = [[0.01 * i, 0.0, 1.0] for i in range(n)]
    s = {"vo_p": p, "p_cam_vo": p, "t": np.arange(n) / 30.0, "vo_lost": lost, "vo_reset": reset,
         "vo_R": [None] * n, "R_cam_vo": [None] * n}  # fmt: skip
    m = _vo_metrics(s, 1.0 / 30.0)
    assert m["resets"] == 1 and m["lost_s"] == round(10 / 30.0, 2)  # the start's lost frames count
    s["vo_lost"] = [True] * n  # never localized: no re-anchor either
    assert _vo_metrics(s, 1.0 / 30.0)["resets"] == 0
