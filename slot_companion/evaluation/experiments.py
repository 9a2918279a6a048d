"""The paper's experiments (Sec. V-B, V-C) as cells of lockstep runs: Table I, Table II, sweeps.

A :class:`Cell` is one lockstep flight: a scenario, a high level (``ot_mpc``: OT-MPC with the
configured objective; ``ot_mpc_trace_info``: OT-MPC with the paper's own -log tr(S); ``naive``:
naive chasing, ``ot_mpc.w_p`` = 0), a low level (``sl_mpc`` or ``pampc``), a seed, and extra
``KEY=VALUE`` settings. :func:`run_cell` flies it in the calling process and returns its row, a flat
JSON-able dict; it is a top-level function of picklable inputs so that a process pool or a Dask
cluster can run it (``evaluation.executors``).

Protocol (the paper's):

- **Table I** (object tracking): ``lab_station``, ``lab_line``, ``lab_ellipse``, each with OT-MPC,
  OT-MPC with the paper's objective and naive chasing, all with PAMPC as the low level.
- **Table II** (self-localization): scenario 1 ``lab_station`` with OT-MPC, 2 ``lab_ellipse`` with
  naive chasing, 3 ``lab_ellipse`` with OT-MPC; each with SL-MPC and with PAMPC. By default the
  vehicle flies on its own visual-inertial estimate (``runtime.state_source: vision``, with which the
  default ``runtime.vision_estimator: auto`` is ``vio``).

**Failed** (Table II; defined here once): the localization declared itself lost for more than
``FAILED_LOST_S`` in total, or re-anchored (reset) at least once after its start-up (the first 1 s
localized without a break, ``lockstep.STEADY_FIX_S``), or the flight did not complete (a failsafe
landing, OFFBOARD lost, the geofence, a crash). A failed row has no ATE / RPE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import load_config

#: s, total time the localization may declare itself lost before the run counts as Failed
FAILED_LOST_S = 2.0
#: s, default simulated duration of a table cell
DEFAULT_DURATION_S = 40.0

HIGH_LEVELS: dict[str, tuple[str, ...]] = {
    "ot_mpc": (),
    "ot_mpc_trace_info": ("ot_mpc.objective=trace_info",),
    "naive": ("ot_mpc.w_p=0",),
}
LOW_LEVELS = ("sl_mpc", "pampc")


@dataclass(frozen=True)
class Cell:
    """One lockstep flight of an experiment."""

    scenario: str
    high: str
    low: str
    seed: int = 0
    duration_s: float = DEFAULT_DURATION_S
    state_source: str | None = None  # None: the configuration's
    sets: tuple[str, ...] = ()  # extra KEY.PATH=VALUE settings (sweeps)
    label: str = ""  # the table's name of the scenario, e.g. "2 ellipse, naive"

    def __post_init__(self) -> None:
        if self.high not in HIGH_LEVELS:
            raise ValueError(f"--high must be one of {sorted(HIGH_LEVELS)}, got {self.high!r}")
        if self.low not in LOW_LEVELS:
            raise ValueError(f"--low must be one of {list(LOW_LEVELS)}, got {self.low!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"--duration must be a positive number of seconds, got {self.duration_s}")

    def overrides(self) -> tuple[str, ...]:
        out = HIGH_LEVELS[self.high] + (f"runtime.low_level={self.low}",)
        if self.state_source is not None:
            out += (f"runtime.state_source={self.state_source}",)
        return out + self.sets

    @property
    def key(self) -> tuple:
        """Cells that differ only in the seed share a key (one table row)."""
        return (self.label, self.scenario, self.high, self.low, self.state_source, self.sets)

    @property
    def slug(self) -> str:
        """A file-name stem unique per cell."""
        parts = [Path(self.scenario).stem, self.high, self.low]
        if self.state_source:
            parts.append(self.state_source)
        parts += [s.replace("=", "-").replace(".", "_").replace("/", "_") for s in self.sets]
        return "_".join(parts) + f"_s{self.seed}"


@dataclass(frozen=True)
class Job:
    """A cell with the configuration it runs under and where its files go."""

    cell: Cell
    config_files: tuple[str, ...] = ()
    config_sets: tuple[str, ...] = ()
    out_dir: str | None = None  # series, TUM trajectories, snapshots of the cell
    snapshot_times_s: tuple[float, ...] = ()
    video: str | None = None
    max_wall_s: float | None = None
    log: str | None = None  # the cell's time series as JSON Lines


def table1_cells(seeds: int, duration_s: float) -> list[Cell]:
    """Table I: three motions x (OT-MPC, OT-MPC with the paper's objective, naive), PAMPC low level."""
    return [Cell(sc, high, "pampc", seed, duration_s, label=label)
            for label, sc in (("station", "lab_station"), ("line", "lab_line"), ("ellipse", "lab_ellipse"))
            for high in ("ot_mpc", "ot_mpc_trace_info", "naive") for seed in range(seeds)]  # fmt: skip


def table2_cells(seeds: int, duration_s: float, state_source: str = "vision") -> list[Cell]:
    """Table II: scenarios 1-3 x (SL-MPC, PAMPC), on ``state_source``."""
    scen = (("1 static, OT-MPC", "lab_station", "ot_mpc"), ("2 ellipse, naive", "lab_ellipse", "naive"),
            ("3 ellipse, OT-MPC", "lab_ellipse", "ot_mpc"))  # fmt: skip
    return [Cell(sc, high, low, seed, duration_s, state_source, label=label)
            for label, sc, high in scen for low in LOW_LEVELS for seed in range(seeds)]  # fmt: skip


def sweep_cells(scenario: str, high: str, low: str, grid: dict[str, list[str]], seeds: int,
                duration_s: float, state_source: str | None = None) -> list[Cell]:  # fmt: skip
    """Every combination of ``grid`` (key -> values) x seeds."""
    combos: list[tuple[str, ...]] = [()]
    for key, values in grid.items():
        combos = [c + (f"{key}={v}",) for c in combos for v in values]
    return [Cell(scenario, high, low, seed, duration_s, state_source, combo, label=" ".join(combo))
            for combo in combos for seed in range(seeds)]  # fmt: skip


def failed_reason(metrics: dict, exit_status: str) -> str | None:
    """Why a run counts as Failed (see the module doc), or None."""
    if exit_status != "completed":
        return f"flight ended: {exit_status}"
    vo = metrics.get("vo")
    if vo is None:
        return "no localization estimate"
    if (vo.get("lost_s") or 0.0) > FAILED_LOST_S:
        return f"localization lost {vo['lost_s']:.1f} s > {FAILED_LOST_S:.0f} s"
    if (vo.get("resets") or 0) > 0:
        return f"localization reset {vo['resets']} time(s)"
    return None


def _g(d, *keys):
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


def row_from_result(cell: Cell, result) -> dict:
    """The flat row of one flown cell."""
    m = result.metrics
    reason = failed_reason(m, result.exit_status.value)
    return {
        "label": cell.label, "scenario": cell.scenario, "high": cell.high, "low": cell.low, "seed": cell.seed,
        "seeds": 1, "state_source": m["state_source"], "objective": m["objective"], "w_p": m["w_p"],
        "sets": list(cell.sets), "duration_s": cell.duration_s, "exit_status": result.exit_status.value,
        "message": result.message,
        "mean_trace_P": _g(m, "tr_p_m2", "mean"), "mean_distance_m": _g(m, "distance_m", "mean"),
        "in_band_share": _g(m, "distance_m", "near_band_share_after_settle"),
        "nees": _g(m, "object_nees", "mean"), "object_in_image_share": m.get("object_in_image_share"),
        "ate_m": None if reason else _g(m, "vo", "ate_m"), "rpe_m": None if reason else _g(m, "vo", "rpe_1s_m"),
        "ate_even_if_failed_m": _g(m, "vo", "ate_m"), "loc_lost_s": _g(m, "vo", "lost_s"),
        "loc_resets": _g(m, "vo", "resets"), "failed": reason is not None, "failed_reason": reason,
        "wall_s": _g(m, "timing", "wall_s"),
    }  # fmt: skip


def error_row(cell: Cell, message: str) -> dict:
    """The row of a cell whose flight raised: exit status ``error``, Failed, no figures."""
    row = {"label": cell.label, "scenario": cell.scenario, "high": cell.high, "low": cell.low, "seed": cell.seed,
           "seeds": 1, "state_source": cell.state_source, "objective": None, "w_p": None, "sets": list(cell.sets),
           "duration_s": cell.duration_s, "exit_status": "error", "message": message,
           "failed": True, "failed_reason": f"flight ended: error ({message[:120]})"}  # fmt: skip
    row.update({k: None for k in NUMERIC})
    return row


def run_cell(job: Job) -> dict:
    """Fly ``job.cell`` in lockstep in this process; its row (and its files when ``job.out_dir``)."""
    from . import artifacts
    from .lockstep import run_lockstep

    cell = job.cell
    config = load_config(job.config_files, job.config_sets + cell.overrides())
    recorder = artifacts.FrameRecorder(config, job.snapshot_times_s, job.video,
                                       None if job.out_dir is None else Path(job.out_dir) / "snapshots",
                                       cell.slug)  # fmt: skip
    try:
        result = run_lockstep(config, cell.scenario, cell.duration_s, seed=cell.seed, log_path=job.log,
                              max_wall_s=job.max_wall_s, on_frame=recorder if recorder.active else None)  # fmt: skip
    except OSError:
        raise  # an unwritable log or output: the command reports it
    except Exception as exc:  # a bug in one cell must not lose the others' rows: an error row, said
        return error_row(cell, f"{type(exc).__name__}: {exc}")
    finally:
        recorder.close()
    row = row_from_result(cell, result)
    if job.out_dir is not None:
        row["files"] = artifacts.write_cell(Path(job.out_dir), cell.slug, result)
        row["files"] += recorder.files
    return row


NUMERIC = ("mean_trace_P", "mean_distance_m", "in_band_share", "nees", "object_in_image_share", "ate_m", "rpe_m",
           "ate_even_if_failed_m", "loc_lost_s", "loc_resets", "wall_s")  # fmt: skip


def aggregate(rows: list[dict]) -> list[dict]:
    """One row per cell key over its seeds: the mean of each figure with ``<name>_std`` beside it.

    A row is Failed when any seed failed (``failed_seeds`` counts them); its ATE / RPE are then None.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["label"], r["scenario"], r["high"], r["low"], r["state_source"], tuple(r["sets"]))
        groups.setdefault(key, []).append(r)
    out = []
    for group in groups.values():
        group.sort(key=lambda r: r["seed"])
        row = {k: v for k, v in group[0].items() if k not in NUMERIC and k not in ("seed", "message", "files")}
        row["seeds"] = len(group)
        row["seed_list"] = [r["seed"] for r in group]
        n_failed = sum(bool(r["failed"]) for r in group)
        row["failed_seeds"] = n_failed
        row["failed"] = n_failed > 0
        reasons = [f"seed {r['seed']}: {r['failed_reason']}" for r in group if r["failed"]]
        row["failed_reason"] = "; ".join(reasons) or None
        row["exit_status"] = sorted({r["exit_status"] for r in group})
        for k in NUMERIC:
            vals = [r[k] for r in group if r[k] is not None]
            row[k] = float(np.mean(vals)) if vals and len(vals) == len(group) else None
            row[k + "_std"] = float(np.std(vals)) if vals and len(vals) == len(group) and len(group) > 1 else None
        if row["failed"]:
            row["ate_m"] = row["rpe_m"] = row["ate_m_std"] = row["rpe_m_std"] = None
        out.append(row)
    return out


def with_ratios(rows: list[dict], baseline_high: str = "naive") -> list[dict]:
    """Table I: each row's tr(P) and distance as a ratio to the naive row of the same scenario and low level."""
    base = {(r["scenario"], r["low"], r["state_source"], tuple(r["sets"])): r for r in rows
            if r["high"] == baseline_high}  # fmt: skip
    out = []
    for r in rows:
        b = base.get((r["scenario"], r["low"], r["state_source"], tuple(r["sets"])))
        r = dict(r)
        ok = b is not None and r["mean_trace_P"] is not None and b["mean_trace_P"]
        r["trace_P_ratio_to_naive"] = r["mean_trace_P"] / b["mean_trace_P"] if ok else None
        okd = b is not None and r["mean_distance_m"] is not None and b["mean_distance_m"]
        r["distance_ratio_to_naive"] = r["mean_distance_m"] / b["mean_distance_m"] if okd else None
        out.append(r)
    return out


def cell_from_row(row: dict) -> Cell:
    """The cell a (single-seed) row came from."""
    return Cell(row["scenario"], row["high"], row["low"], row["seed"], row["duration_s"], row["state_source"],
                tuple(row["sets"]), row["label"])  # fmt: skip


def jobs_for(cells: list[Cell], config_files=(), config_sets=(), out_dir: str | None = None,
             snapshot_times_s: tuple[float, ...] = (), max_wall_s: float | None = None) -> list[Job]:  # fmt: skip
    cells_dir = None if out_dir is None else str(Path(out_dir) / "cells")
    return [Job(c, tuple(config_files), tuple(config_sets), cells_dir, snapshot_times_s, None, max_wall_s)
            for c in cells]  # fmt: skip

