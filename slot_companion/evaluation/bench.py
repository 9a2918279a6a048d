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
    "sitl_camera_lab": "slot_companion.evaluation.sitl_bench:camera_lab",
    "sitl_physics": "slot_companion.evaluation.sitl_bench:physics",
    "ot_mpc": "slot_companion.evaluation.planner_bench:ot_mpc",
    "sl_mpc": "slot_companion.evaluation.planner_bench:sl_mpc",
    "view_planner": "slot_companion.evaluation.planner_bench:view_planner",
    "pampc": "slot_companion.evaluation.planner_bench:pampc",
    "cycle": "slot_companion.evaluation.planner_bench:cycle",
    "perception": "slot_companion.evaluation.perception_bench:perception",
    "vio": "slot_companion.evaluation.vio_bench:vio",
    "lockstep": "slot_companion.evaluation.lockstep:bench",
    "perception_split": "slot_companion.evaluation.realtime_bench:perception_split",
    "daemon": "slot_companion.evaluation.realtime_bench:daemon",
}


def timed(fn: Callable[[], object]) -> tuple[object, float]:
    """Run ``fn`` and return its result and wall time in seconds (perf_counter)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


#: entries that fly the bundled SITL: they get its configuration (``run``'s ``sitl_config``)
SITL_FLIGHTS = frozenset({"daemon"})


def run(config: Config, names: Iterable[str] | None = None, seed: int = 0, sitl_config: Config | None = None) -> dict:
    """Run the named entries (all by default) on ``config``, those in :data:`SITL_FLIGHTS` on ``sitl_config``
    (``config`` when None); an entry that raises reports its error."""
    selected = list(names) if names else list(ENTRIES)
    unknown = [n for n in selected if n not in ENTRIES]
    if unknown:
        raise KeyError(f"unknown bench entries {unknown}; known: {sorted(ENTRIES)}")
    out: dict = {}
    for name in selected:
        module, _, func = ENTRIES[name].partition(":")
        try:
            entry = getattr(importlib.import_module(module), func)
            cfg = sitl_config if name in SITL_FLIGHTS and sitl_config is not None else config
            out[name] = entry(cfg, np.random.default_rng(seed))
        except Exception as exc:  # report, keep benchmarking the others
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out
