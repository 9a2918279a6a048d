"""Tests run in parallel (pytest-xdist, ``-n 2`` in pyproject), except those marked ``realtime``: each of those
runs alone, with no other test beside it on the machine.

A ``realtime`` test flies the companion's closed loop against the wall clock (the daemon with the SITL, and the
flight judged): a CPU-bound test on the other core would starve it and change what it measures. Every other test
is clocked by its caller (lockstep, seeded) or judges only protocol and messages (MAVLink and camera over
sockets, generous timeouts), and gives the same result at any speed. Ordinary tests run first, on both workers;
the realtime ones after them, one at a time.

The exclusion is a readers-writer lock on two files shared by the session's workers, held from a test's setup
(its module's fixtures included) to its teardown: an ordinary test holds the ``run`` lock shared, a realtime
test exclusively; a realtime test first takes the ``turn`` lock, which an ordinary test passes through before it
starts, so that a waiting realtime test is not starved by a stream of short tests on the other worker.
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
    with open(d / "turn.lock", "a+") as turn, open(d / "run.lock", "a+") as run:
        if realtime:
            fcntl.flock(turn, fcntl.LOCK_EX)  # no ordinary test starts from now on ...
            fcntl.flock(run, fcntl.LOCK_EX)  # ... and the one running has ended
        else:
            fcntl.flock(turn, fcntl.LOCK_SH)  # waits while a realtime test runs or waits to
            fcntl.flock(run, fcntl.LOCK_SH)
            fcntl.flock(turn, fcntl.LOCK_UN)
        try:
            return (yield)
        finally:
            fcntl.flock(run, fcntl.LOCK_UN)
            if realtime:
                fcntl.flock(turn, fcntl.LOCK_UN)
