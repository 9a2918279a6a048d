"""runtime.priority: the control threads under SCHED_FIFO, children at normal scheduling, a refusal reported."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from slot_companion.runtime.priority import raise_to_realtime, restore


def _in_a_thread(fn):
    out = {}
    th = threading.Thread(target=lambda: out.update(result=fn()))
    th.start()
    th.join()
    return out["result"]


def test_off_is_a_no_op():
    assert _in_a_thread(lambda: (raise_to_realtime(0), os.sched_getscheduler(0))) == (None, os.SCHED_OTHER)


def test_a_refusal_is_reported_and_leaves_the_thread_alone(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    result, policy = _in_a_thread(lambda: (raise_to_realtime(10), os.sched_getscheduler(0)))
    assert "refused" in result and "not permitted" in result and policy == os.SCHED_OTHER
    restore(result)  # a refusal restores nothing


def test_fifo_for_the_thread_normal_for_its_children_and_restored():
    def run():
        previous = raise_to_realtime(7)
        if isinstance(previous, str):
            return previous, None, None, None
        mine = (os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(0).sched_priority)
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        restore(previous)
        return previous, mine, int(child), os.sched_getscheduler(0)

    previous, mine, child, after = _in_a_thread(run)
    if isinstance(previous, str):
        pytest.skip(f"this machine refuses real-time scheduling: {previous}")
    assert mine == (os.SCHED_FIFO, 7) and child == os.SCHED_OTHER and after == os.SCHED_OTHER
