"""Tests run in parallel (pytest-xdist, ``-n 2`` in pyproject), except those marked ``realtime``: each of those
runs alone, with no other test beside it on the machine.

A ``realtime`` test flies the companion's closed loop against the wall clock (the daemon with the SITL, and the
flight judged): a CPU-bound test on the other core would starve it and change what it measures. Every other test
is clocked by its caller (lockstep, seeded) or judges only protocol and messages (MAVLink and camera over
sockets, generous timeouts), and gives the same result at any speed. Ordinary tests run first, on both workers;
the realtime ones after them, one at a time.

The exclusion is a readers-writer lock on a file shared by the session's workers, held from a test's setup (its
module's fixtures included) to its teardown: an ordinary test holds it shared, a realtime test exclusively. An
ordinary test does not wait behind a realtime one that waits (flock grants a shared lock while an exclusive one
waits): the ordinary tests, all sorted first, are done on both workers before the realtime ones run.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Ordinary tests first (both workers busy), realtime ones last (one at a time): no worker waits idle for a
    realtime test while the other has ordinary tests left."""
    items.sort(key=lambda item: item.get_closest_marker("realtime") is not None)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem):
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run_id is None:  # one process: nothing runs beside a test
        return (yield)
    d = Path(tempfile.gettempdir()) / f"slot-companion-tests-{run_id}"
    d.mkdir(exist_ok=True)
    realtime = item.get_closest_marker("realtime") is not None
    with open(d / "run.lock", "a+") as run:
        fcntl.flock(run, fcntl.LOCK_EX if realtime else fcntl.LOCK_SH)  # realtime: once nothing else runs
        try:
            return (yield)
        finally:
            fcntl.flock(run, fcntl.LOCK_UN)
