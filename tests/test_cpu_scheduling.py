"""runtime.cpu_scheduling: the event loop's thread under SCHED_FIFO (the control worker and children at normal
scheduling), the control threads on their own CPUs (the perception process on the others); refusals reported."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from slot_companion.runtime.cpu_scheduling import (
    control_thread_init,
    pin,
    raise_to_realtime,
    restore,
    split_cpus,
    unpin,
)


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


ALLOWED = sorted(os.sched_getaffinity(0))
two_cpus = pytest.mark.skipif(len(ALLOWED) < 2, reason="needs 2 CPUs this process may use")


def test_the_split_gives_the_control_cpus_and_the_rest_or_says_why_not():
    assert split_cpus(()) is None
    assert "not all in the CPUs" in split_cpus((ALLOWED[-1] + 1,))
    assert "leave no CPU" in split_cpus(tuple(ALLOWED))
    if len(ALLOWED) >= 2:
        assert split_cpus((ALLOWED[0],)) == ({ALLOWED[0]}, set(ALLOWED[1:]))


@two_cpus
def test_a_pinned_thread_and_the_threads_it_starts_run_on_its_cpus_and_it_is_restored():
    def run():
        before = pin({ALLOWED[0]})
        inner = _in_a_thread(lambda: os.sched_getaffinity(0))  # started after the pin: inherits it
        mine = os.sched_getaffinity(0)
        unpin(before)
        return before, mine, inner, os.sched_getaffinity(0)

    before, mine, inner, after = _in_a_thread(run)
    assert before == set(ALLOWED) and mine == inner == {ALLOWED[0]} and after == set(ALLOWED)
    assert os.sched_getaffinity(0) == set(ALLOWED)  # the test's own thread was never touched
    assert _in_a_thread(lambda: (pin(None), os.sched_getaffinity(0))) == (None, set(ALLOWED))


@two_cpus
def test_the_control_worker_initializer_pins_its_thread():
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, initializer=control_thread_init, initargs=({ALLOWED[-1]},)) as ex:
        assert ex.submit(os.sched_getaffinity, 0).result() == {ALLOWED[-1]}


@two_cpus
def test_the_perception_process_pins_itself_to_the_other_cpus():
    import time

    from slot_companion.config import load_config
    from slot_companion.runtime.perception_worker import PerceptionProcess

    cfg = load_config([], [])
    # no camera there: the child keeps reporting the closed source, pinned from its start
    worker = PerceptionProcess(cfg, "sitl://127.0.0.1:9", cpus={ALLOWED[-1]})
    worker.start()
    try:
        deadline, seen = time.monotonic() + 20.0, None
        while time.monotonic() < deadline and seen != {ALLOWED[-1]}:
            time.sleep(0.05)
            seen = os.sched_getaffinity(worker.proc.pid)
        assert seen == {ALLOWED[-1]}
    finally:
        worker.close()


@two_cpus
def test_the_worker_stays_at_normal_scheduling_under_a_fifo_loop_and_only_pinned_loops_get_fifo():
    """The event loop's thread at ``runtime.control_priority``; the control worker, started from it, at normal
    scheduling (a FIFO worker took the control core from an unpinned SITL); no real-time priority for unpinned
    control threads, which starved perception on its cores."""
    from slot_companion.config import load_config
    from slot_companion.runtime.scheduler import ControlLoop

    def policy():
        return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(0).sched_priority

    def loop(cpus):
        cfg = load_config([], ["runtime.control_priority=10", f"runtime.control_cpus={cpus}"])
        return ControlLoop(cfg, None, None, None, None, None, clock=lambda: 0.0, t0=0.0)

    c = loop("[]")
    assert c.priority == 0 and "not pinned" in c.priority_refusal
    c.worker.shutdown()

    def run():  # the event loop's thread raised first; the worker thread starts from it at its first cycle
        c = loop(f"[{ALLOWED[0]}]")
        previous = raise_to_realtime(c.priority)
        if isinstance(previous, str):
            c.worker.shutdown()
            return previous, None, None
        try:
            return c, policy(), c.worker.submit(policy).result()
        finally:
            restore(previous)
            c.worker.shutdown()

    c, loop_policy, worker_policy = _in_a_thread(run)
    if isinstance(c, str):
        pytest.skip(f"this machine refuses real-time scheduling: {c}")
    assert c.priority == 10 and c.priority_refusal is None
    assert loop_policy == (os.SCHED_FIFO, 10) and worker_policy == (os.SCHED_OTHER, 0)
