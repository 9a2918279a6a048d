"""CPU scheduling of the control path's threads (the event loop and the control worker): priority and cores.

Priority: ``runtime.control_priority`` P > 0 puts the event loop's thread (telemetry, the control ticks, the
setpoint stream) under SCHED_FIFO at P, with SCHED_RESET_ON_FORK so that nothing it starts (the perception
process, a SITL) inherits it. The control worker keeps normal scheduling. A woken stream preempts a running solve
at once, and the solve shares the rest of the core with whatever else runs there. Measured on 2 cores
(docs/results/realtime.md), 40 s ``fly`` runs: setpoint interval p99 10.7-10.9 ms, against 11.4-12.8 ms at
normal scheduling. A FIFO worker one below the loop was no better for the stream, and it took the control core
from a SITL that was not pinned (the VIO flight's estimate twice as old). Only with the control threads pinned
(``runtime.control_cpus``): a FIFO loop on perception's cores would take them first (the caller refuses the
priority then). The loop sleeps between its events, and a hung solver runs at normal scheduling. RT throttling
is no safety net: where ``sched_rt_runtime_us`` equals its period (the development machine), a FIFO thread that
never slept would keep its core. Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least P (the systemd unit's
LimitRTPRIO). Refused, the thread keeps its normal scheduling and the caller says so.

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


def control_thread_init(cpus: set[int] | None) -> None:
    """Initializer of the control worker thread: its cores (a refusal is reported by the event loop's thread,
    which asks for the same). Its scheduling stays normal (the module docstring)."""
    pin(cpus)
