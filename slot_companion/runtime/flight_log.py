"""JSON Lines flight log: a header (configuration, versions), then one record per line.

Records have a ``kind``: ``cycle`` (one control cycle: inputs summary, setpoint, pipeline status, solve
time), ``event`` (mission and failsafe events, link and camera counters) and ``summary`` (the last line of
a run that ended normally). Every line is written through (line buffering) and the file is fsync'ed at
most once per ``sync_period_s``, so a crash of the process loses nothing and a power cut at most that much.
Safe to call from the pipeline's worker thread and the event loop at once. Values that JSON cannot hold
(NaN, inf) are written as null; numpy arrays as lists.
"""

from __future__ import annotations

import json
import math
import os
import platform
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def jsonable(x):
    """A copy of ``x`` that ``json.dumps`` takes with ``allow_nan=False``."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


def versions() -> dict:
    """Versions of what the flight depends on."""
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("slot-companion", "numpy", "casadi", "pymavlink", "opencv-python-headless", "pydantic"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    from .. import __version__

    out["slot_companion"] = __version__
    return out


class FlightLog:
    """``FlightLog(log_dir, config)`` creates ``log_dir/flight-<UTC time>-<pid>.jsonl`` and writes the header."""

    def __init__(
        self, log_dir: str | Path, config=None, header: dict | None = None, sync_period_s: float = 1.0
    ) -> None:
        d = Path(log_dir)
        d.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        self.path = d / f"flight-{stamp}-{os.getpid()}.jsonl"
        self._f = open(self.path, "w", buffering=1, encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._sync_period_s = float(sync_period_s)
        self._last_sync = time.monotonic()
        self.records = 0
        h = {"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "versions": versions()}
        if config is not None:
            h["config"] = config.model_dump(mode="json")
        h.update(header or {})
        self._write_line({"header": h})

    def _write_line(self, obj: dict) -> None:
        line = json.dumps(jsonable(obj), allow_nan=False, separators=(",", ":"))
        with self._lock:
            if self._f is None:
                return
            self._f.write(line + "\n")
            self.records += 1
            now = time.monotonic()
            if now - self._last_sync >= self._sync_period_s:
                self._f.flush()
                os.fsync(self._f.fileno())
                self._last_sync = now

    def cycle(self, record: dict) -> None:
        self._write_line({"kind": "cycle", **record})

    def event(self, t_s: float, event: str, **fields) -> None:
        self._write_line({"kind": "event", "t_s": t_s, "event": event, **fields})

    def summary(self, fields: dict) -> None:
        self._write_line({"kind": "summary", **fields})

    def close(self) -> None:
        with self._lock:
            if self._f is None:
                return
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self._f = None

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_flight_log(path: str | Path) -> tuple[dict, Iterator[dict]]:
    """(header, iterator over the records) of a flight log; a truncated last line is skipped."""
    f = open(path, encoding="utf-8")  # noqa: SIM115 - closed by the generator
    first = f.readline()
    try:
        header = json.loads(first)["header"]
    except (ValueError, KeyError, TypeError):
        f.close()
        raise ValueError(f"{path}: not a flight log (no header line)") from None

    def records() -> Iterator[dict]:
        with f:
            for line in f:
                try:
                    yield json.loads(line)
                except ValueError:
                    continue  # a line cut by a crash

    return header, records()
