"""The experiments layer: cells, the Failed criterion, seed aggregation, TUM files against evo,
determinism across processes, and the same rows from a local pool and a Dask cluster."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from slot_companion.config import load_config, sitl_config_files
from slot_companion.evaluation import experiments as ex
from slot_companion.evaluation.artifacts import read_tum, write_tum
from slot_companion.evaluation.eval_cli import split_values
from slot_companion.evaluation.executors import LocalExecutor, run_all
from slot_companion.evaluation.metrics import ate_rmse, rpe_rmse
from slot_companion.geometry import rot_z


def _metrics(lost_s=0.0, resets=0, vo=True):
    return {"vo": {"lost_s": lost_s, "resets": resets, "ate_m": 0.02} if vo else None}


def test_failed_criterion():
    assert ex.failed_reason(_metrics(), "completed") is None
    assert ex.failed_reason(_metrics(lost_s=2.0), "completed") is None  # "more than 2 s"
    assert "lost 2.1 s" in ex.failed_reason(_metrics(lost_s=2.1), "completed")
    assert "reset 1" in ex.failed_reason(_metrics(resets=1), "completed")
    assert "crashed" in ex.failed_reason(_metrics(), "crashed")
    assert "object_lost" in ex.failed_reason(_metrics(), "object_lost")
    assert ex.failed_reason(_metrics(vo=False), "completed") == "no localization estimate"


def _row(seed, ate, failed=False, trp=0.01):
    return {"label": "x", "scenario": "s", "high": "ot_mpc", "low": "sl_mpc", "seed": seed, "seeds": 1,
            "state_source": "vision", "sets": [], "exit_status": "completed", "mean_trace_P": trp,
            "mean_distance_m": 1.6, "in_band_share": 1.0, "nees": 3.0, "object_in_image_share": 1.0,
            "ate_m": None if failed else ate, "rpe_m": None if failed else ate, "ate_even_if_failed_m": ate,
            "loc_lost_s": 0.0, "loc_resets": 0, "wall_s": 1.0, "failed": failed,
            "failed_reason": "r" if failed else None}  # fmt: skip


def test_aggregate_means_with_std_and_failed_rows_have_no_ate():
    (row,) = ex.aggregate([_row(1, 0.03, trp=0.02), _row(0, 0.01, trp=0.01)])
    assert row["seeds"] == 2 and row["seed_list"] == [0, 1]
    assert row["ate_m"] == pytest.approx(0.02) and row["ate_m_std"] == pytest.approx(0.01)
    assert row["mean_trace_P"] == pytest.approx(0.015) and not row["failed"]
    (row,) = ex.aggregate([_row(0, 0.01), _row(1, 0.5, failed=True)])
    assert row["failed"] and row["failed_seeds"] == 1 and row["ate_m"] is None and "seed 1" in row["failed_reason"]


def test_table1_ratio_is_to_the_naive_row_of_the_same_scenario():
    rows = [dict(_row(0, 0.0, trp=0.01), high="ot_mpc"), dict(_row(0, 0.0, trp=0.04), high="naive")]
    out = ex.with_ratios(ex.aggregate(rows))
    assert [r["trace_P_ratio_to_naive"] for r in out] == [pytest.approx(0.25), pytest.approx(1.0)]


def test_protocol_cells():
    t1 = ex.table1_cells(2, 10.0)
    assert len(t1) == 3 * 3 * 2 and {c.low for c in t1} == {"pampc"}
    assert {c.scenario for c in t1} == {"lab_station", "lab_line", "lab_ellipse"}
    t2 = ex.table2_cells(1, 10.0)
    assert [(c.scenario, c.high, c.low) for c in t2] == [
        ("lab_station", "ot_mpc", "sl_mpc"), ("lab_station", "ot_mpc", "pampc"),
        ("lab_ellipse", "naive", "sl_mpc"), ("lab_ellipse", "naive", "pampc"),
        ("lab_ellipse", "ot_mpc", "sl_mpc"), ("lab_ellipse", "ot_mpc", "pampc")]  # fmt: skip
    assert all(c.state_source == "vision" and not c.sets for c in t2)  # one default configuration for both tables
    flown = load_config(sitl_config_files(), t2[0].overrides())
    assert flown.runtime.state_source == "vision" and flown.runtime.vision_estimator == "vio"  # auto: on vision, vio
    assert load_config(sitl_config_files(), t1[0].overrides()).runtime.vision_estimator == "vo"
    assert "ot_mpc.w_p=0" in ex.Cell("lab_ellipse", "naive", "pampc").overrides()
    with pytest.raises(ValueError, match="--high"):
        ex.Cell("lab_ellipse", "fast", "pampc")
    grid = ex.sweep_cells("station", "ot_mpc", "sl_mpc", {"a.b": ["1", "2"], "c.d": ["[1, 2]"]}, 2, 1.0)
    assert [c.sets for c in grid[::2]] == [("a.b=1", "c.d=[1, 2]"), ("a.b=2", "c.d=[1, 2]")]


def test_sweep_values_split_outside_brackets():
    assert split_values("1,2, 3") == ["1", "2", "3"]
    assert split_values("[0.6,0.6,0.5],[1,1,1]") == ["[0.6,0.6,0.5]", "[1,1,1]"]


def test_ate_and_rpe_match_evo_on_a_saved_trajectory(tmp_path):
    """Our SE(3)-aligned ATE and TUM RPE (1 s) against evo's APE (-a) and RPE (all pairs, 30 frames at 30 Hz)."""
    evo_sync = pytest.importorskip("evo.core.sync")
    from evo.core import metrics
    from evo.core.units import Unit
    from evo.tools import file_interface

    rng = np.random.default_rng(3)
    t = np.arange(300) / 30.0
    gt_p = np.column_stack([2 * np.cos(0.3 * t), 1.5 * np.sin(0.3 * t), 1.2 + 0.1 * np.sin(t)])
    gt_R = np.array([rot_z(0.3 * x + np.pi / 2) for x in t])
    drift = np.cumsum(rng.normal(0, 0.004, (len(t), 3)), axis=0)
    est_p = (gt_p + drift) @ rot_z(0.05).T + np.array([0.3, -0.2, 0.1])  # an offset frame + drift
    est_R = np.array([rot_z(0.05) @ R @ rot_z(rng.normal(0, 0.01)) for R in gt_R])
    write_tum(tmp_path / "gt.tum", t, gt_p, gt_R)
    write_tum(tmp_path / "est.tum", t, est_p, est_R)
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=0.01)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=30, delta_unit=Unit.frames, all_pairs=True)
    rpe.process_data((ref, est))
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    tt, p_gt, _ = read_tum(tmp_path / "gt.tum")
    _, p_est, _ = read_tum(tmp_path / "est.tum")
    assert ate_rmse(p_est, p_gt) == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-4)
    assert rpe_rmse(tt, p_est, p_gt, 1.0, est_R, gt_R) == pytest.approx(
        rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-3)  # fmt: skip


def _eval_run(seed: int) -> dict:
    cmd = [sys.executable, "-m", "slot_companion", "eval", "run", "--scenario", "lab_station", "--high", "naive",
           "--low", "pampc", "--duration", "1.5", "--seed", str(seed), "--json"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True)
    (row,) = json.loads(out.stdout)["rows"]
    row.pop("wall_s")
    return row


@pytest.mark.slow
def test_a_cell_is_deterministic_across_processes_and_seeds_differ():
    a, b, c = _eval_run(0), _eval_run(0), _eval_run(1)
    assert a == b
    assert a["mean_trace_P"] is not None and a["nees"] is not None
    assert c["mean_trace_P"] != a["mean_trace_P"]


@pytest.mark.slow
def test_sweep_on_a_dask_local_cluster_gives_the_local_pool_rows():
    distributed = pytest.importorskip("distributed")
    from slot_companion.evaluation.executors import DaskExecutor

    cells = ex.sweep_cells("lab_station", "naive", "pampc", {"object_estimator.process_noise_m2_s": ["0.01", "0.05"]},
                           1, 1.5)  # fmt: skip
    jobs = ex.jobs_for(cells)
    local = run_all(ex.run_cell, jobs, LocalExecutor(1))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc:
        dask = DaskExecutor(lc)
        try:
            remote = run_all(ex.run_cell, jobs, dask)
        finally:
            dask.close()
    for r in local + remote:
        r.pop("wall_s")
    assert remote == local
    assert local[0]["mean_trace_P"] != local[1]["mean_trace_P"]  # the swept parameter acts


def test_a_cell_that_raises_gives_an_error_row_not_a_traceback(monkeypatch):
    from slot_companion.evaluation import lockstep

    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(lockstep, "run_lockstep", boom)
    row = ex.run_cell(ex.Job(ex.Cell("station", "naive", "pampc", duration_s=0.5, label="station")))
    assert row["exit_status"] == "error" and row["failed"] and "solver exploded" in row["message"]
    (agg,) = ex.aggregate([row])
    assert agg["failed"] and agg["mean_trace_P"] is None
