"""The one timing summary of the package: median, 99th percentile, max and count of durations.

Used by ``bench``, the lockstep evaluator, the daemon's statistics and ``fly``'s summary, so that
every timing figure the package prints means the same thing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def timing_summary(samples_s: Iterable[float]) -> dict:
    """``median_ms``, ``p99_ms``, ``max_ms`` (ms) and ``n`` of durations given in seconds.

    Non-finite samples are dropped (a missing measurement, not a duration); raises ``ValueError``
    when no finite sample remains.
    """
    arr = np.asarray([s for s in samples_s if s is not None and math.isfinite(s)], dtype=float) * 1e3
    if arr.size == 0:
        raise ValueError("no timing samples")
    return {
        "median_ms": round(float(np.median(arr)), 4),
        "p99_ms": round(float(np.percentile(arr, 99)), 4),
        "max_ms": round(float(arr.max()), 4),
        "n": int(arr.size),
    }
