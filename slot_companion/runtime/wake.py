"""Wake-ups of the event loop at an instant, at the kernel timer's precision: the 100 Hz jobs' clock.

``asyncio.sleep`` wakes through ``epoll_wait``, whose timeout is in whole milliseconds, rounded up: on an idle
loop here a 100 Hz sleep to an absolute deadline woke 1.3 ms late at the median and 2.4 ms at the p99, a jitter
that each setpoint interval carries. A Linux ``timerfd`` armed at the deadline (``TFD_TIMER_ABSTIME`` on
``CLOCK_MONOTONIC``, the clock of :func:`time.monotonic`) becomes readable at it: 0.2 ms late at the median,
0.4 ms at the p99. Where there is no timerfd (not Linux) or the caller's clock is not ``time.monotonic``,
:class:`WakeTimer` sleeps with asyncio instead.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
import math
import os
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

_CLOCK_MONOTONIC = 1
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.timerfd_create.argtypes = (ctypes.c_int, ctypes.c_int)
        libc.timerfd_settime.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p)
        return libc
    except (OSError, AttributeError):  # no C library here, or one without timerfd
        return None


class WakeTimer:
    """``await until(t_s)`` returns at ``t_s`` (s on ``clock``) or as soon after it as the event loop runs; one
    waiter at a time. Opened on the running loop at the first wait; :meth:`close` gives the descriptor back."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future | None = None
        self._usable = clock is time.monotonic  # the timerfd's clock is CLOCK_MONOTONIC
        self._libc = None

    @property
    def precise(self) -> bool:
        """Whether the waits run on a timerfd (else on asyncio's sleep)."""
        return self._fd is not None

    def _open(self) -> bool:
        self._usable = False  # tried once
        libc = _libc()
        if libc is None:
            return False
        fd = libc.timerfd_create(_CLOCK_MONOTONIC, os.O_NONBLOCK | os.O_CLOEXEC)
        if fd < 0:
            log.info("timerfd unavailable (%s): the 100 Hz jobs sleep with asyncio", os.strerror(ctypes.get_errno()))
            return False
        self._libc, self._fd, self._loop = libc, fd, asyncio.get_running_loop()
        self._loop.add_reader(fd, self._on_expiry)
        return True

    def _on_expiry(self) -> None:
        with contextlib.suppress(BlockingIOError, InterruptedError):
            os.read(self._fd, 8)  # the expiry count: the wait is over however many
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def until(self, t_s: float) -> None:
        delay = t_s - self.clock()
        if not delay > 0.0:  # due (or NaN): give the loop one turn, as asyncio.sleep(0)
            await asyncio.sleep(0)
            return
        if self._fd is None and not (self._usable and self._open()):
            await asyncio.sleep(delay)
            return
        sec, nsec = divmod(math.ceil(t_s * 1e9), 1_000_000_000)  # rounded up: never before t_s
        spec = _Itimerspec(_Timespec(0, 0), _Timespec(sec, nsec))
        if self._libc.timerfd_settime(self._fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            await asyncio.sleep(delay)
            return
        self._waiter = self._loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    def close(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(RuntimeError, ValueError, OSError):  # the loop may be closed already
            self._loop.remove_reader(self._fd)
        os.close(self._fd)
        self._fd = None
        self._usable = self.clock is time.monotonic  # a later wait opens another
