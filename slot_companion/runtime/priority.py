"""Real-time priority for the control path's threads (the event loop and the control worker).

``runtime.control_priority`` > 0 puts the calling thread under SCHED_FIFO at that priority, with
SCHED_RESET_ON_FORK so that nothing it starts (the perception process, a SITL) inherits it. The cores are
shared with perception (and, in SITL missions, the simulator): under SCHED_FIFO the 100 Hz cycle runs first
whenever it is runnable, instead of waiting its turn. Both threads sleep between cycles, and a hung solver
blocks (the watchdog acts); Linux's RT throttling leaves the rest of the system 5 % of a core regardless.
Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority (the systemd unit's LimitRTPRIO);
refused, the thread keeps its normal scheduling and the caller says so.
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
