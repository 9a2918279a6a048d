"""``slot-companion bench``: timing of the numeric cores on this machine.

Each entry is a function ``(config, rng) -> dict`` (``median_ms``, ``p99_ms``, ``n``, plus what
else it measured), registered in :data:`ENTRIES` by import path so that a broken or slow entry
costs nothing until it is asked for.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Iterable

import numpy as np

from ..config import Config

#: entry name -> "module:function"
ENTRIES: dict[str, str] = {
    "sitl_camera": "slot_companion.evaluation.sitl_bench:camera",
    "sitl_physics": "slot_companion.evaluation.sitl_bench:physics",
    "ot_mpc": "slot_companion.planning.ot_mpc:bench",
    "sl_mpc": "slot_companion.planning.sl_mpc:bench",
    "view_planner": "slot_companion.planning.view_planner:bench",
    "pampc": "slot_companion.planning.pampc:bench",
    "cycle": "slot_companion.planning.sl_mpc:bench_cycle",
    "perception": "slot_companion.evaluation.perception_bench:perception",
    "lockstep": "slot_companion.evaluation.lockstep:bench",
}


def timing_summary(samples_s: Iterable[float]) -> dict:
    """Median, 99th percentile and count of durations given in seconds, reported in ms."""
    arr = np.asarray(list(samples_s), dtype=float) * 1e3
    if arr.size == 0:
        raise ValueError("no timing samples")
    return {
        "median_ms": round(float(np.median(arr)), 4),
        "p99_ms": round(float(np.percentile(arr, 99)), 4),
        "max_ms": round(float(arr.max()), 4),
        "n": int(arr.size),
    }


def timed(fn: Callable[[], object]) -> tuple[object, float]:
    """Run ``fn`` and return its result and wall time in seconds (perf_counter)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def run(config: Config, names: Iterable[str] | None = None, seed: int = 0) -> dict:
    """Run the named entries (all by default); an entry that raises reports its error."""
    selected = list(names) if names else list(ENTRIES)
    unknown = [n for n in selected if n not in ENTRIES]
    if unknown:
        raise KeyError(f"unknown bench entries {unknown}; known: {sorted(ENTRIES)}")
    out: dict = {}
    for name in selected:
        module, _, func = ENTRIES[name].partition(":")
        try:
            entry = getattr(importlib.import_module(module), func)
            out[name] = entry(config, np.random.default_rng(seed))
        except Exception as exc:  # report, keep benchmarking the others
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out
