"""CPU scheduling of the control path's threads (the event loop and the control worker): priority and cores.

Priority: ``runtime.control_priority`` P > 0 puts the event loop's thread under SCHED_FIFO at P and the control
worker at P - 1 (:func:`worker_priority`; 0: normal scheduling), with SCHED_RESET_ON_FORK so that nothing they
start (the perception process, a SITL) inherits it. The event loop above the worker: its setpoint stream and
telemetry preempt a solve at once (at one priority, FIFO lets a running solve finish first: event-loop lag p99
8.7-9.9 ms, docs/results/realtime.md). Only with the control threads pinned (``runtime.control_cpus``): on
cores shared with perception, FIFO threads that run first whenever they are runnable starved it (the caller
refuses the priority then). Both threads sleep between cycles, and a hung solver blocks (the watchdog acts);
Linux's RT throttling leaves the rest of the system 5 % of a core regardless. Needs root, CAP_SYS_NICE or an
RLIMIT_RTPRIO of at least P (the systemd unit's LimitRTPRIO); refused, the thread keeps its normal scheduling
and the caller says so.

Cores: ``runtime.control_cpus`` (CPU numbers; empty = not pinned) pins the control threads to those CPUs and
the perception process (and a SITL that ``fly`` starts) to the others the process may use (:func:`split_cpus`),
so that neither waits for a core the other holds. Linux applies an affinity to the calling thread; threads it
starts later inherit it. A CPU the process may not use is refused like a priority (the caller says so).
"""

from __future__ import annotations

import os


def raise_to_realtime(priority: int) -> tuple[int, int] | str | None:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread. Returns the previous (policy, priority), to
    hand to :func:`restore`; None when ``priority`` is 0 (off); the refusal's text when the OS refused."""
    if priority <= 0:
        return None
    if not hasattr(os, "sched_setscheduler"):
        return "real-time scheduling is not available on this OS"
    try:
        previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:  # EPERM without the privilege: keep the normal scheduling
        return f"SCHED_FIFO {priority} refused: {exc.strerror or exc}"
    return previous


def restore(previous: tuple[int, int] | str | None) -> None:
    """Put the calling thread back to what :func:`raise_to_realtime` returned (no-op for None or a refusal)."""
    if isinstance(previous, tuple):
        try:
            os.sched_setscheduler(0, previous[0], os.sched_param(previous[1]))
        except OSError:
            pass


def split_cpus(control_cpus) -> tuple[set[int], set[int]] | str | None:
    """(CPUs of the control threads, CPUs of the rest) for ``runtime.control_cpus``; None when it is empty
    (not pinned); the refusal's text when a CPU is not one this process may use, or none would be left."""
    want = {int(c) for c in control_cpus}
    if not want:
        return None
    if not hasattr(os, "sched_getaffinity"):
        return "CPU affinity is not available on this OS"
    allowed = os.sched_getaffinity(0)
    if not want <= allowed:
        return f"control_cpus {sorted(want)} not all in the CPUs this process may use, {sorted(allowed)}"
    if not allowed - want:
        return f"control_cpus {sorted(want)} leave no CPU of {sorted(allowed)} for perception"
    return want, allowed - want


def pin(cpus: set[int] | None, pid: int = 0) -> set[int] | None:
    """Pin ``pid`` (0: the calling thread) to ``cpus``; returns its previous CPUs (for :func:`unpin`), None when
    ``cpus`` is None or the OS refused (the thread then runs where it did)."""
    if not cpus:
        return None
    try:
        previous = os.sched_getaffinity(pid)
        os.sched_setaffinity(pid, cpus)
    except OSError:
        return None
    return previous


def unpin(previous: set[int] | None) -> None:
    """Put the calling thread back on the CPUs :func:`pin` returned (no-op for None)."""
    if previous:
        try:
            os.sched_setaffinity(0, previous)
        except OSError:
            pass


def worker_priority(priority: int) -> int:
    """The control worker's SCHED_FIFO priority for ``runtime.control_priority`` (0: normal scheduling): one below
    the event loop's thread."""
    return max(0, int(priority) - 1)


def control_thread_init(priority: int, cpus: set[int] | None) -> None:
    """Initializer of the control worker thread: its priority (:func:`worker_priority` of ``priority``, the
    event loop's), then the cores (refusals are reported by the event loop's thread, which asks for the same)."""
    raise_to_realtime(worker_priority(priority))
    pin(cpus)
