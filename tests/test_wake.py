"""The event loop's wake-ups at an instant (runtime/wake.py): never early, on a timerfd where Linux has one."""

from __future__ import annotations

import asyncio
import os
import sys
import time

import numpy as np
import pytest

from slot_companion.runtime.wake import WakeTimer


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux's")
def test_waits_end_at_their_instant_never_before_and_the_descriptor_is_given_back():
    async def run():
        wake = WakeTimer()
        late = []
        t = time.monotonic()
        for _ in range(30):
            t += 0.005
            await wake.until(t)
            late.append(time.monotonic() - t)
        precise, fd = wake.precise, wake._fd
        wake.close()
        return np.asarray(late), precise, fd

    late, precise, fd = asyncio.run(run())
    assert precise  # on the timerfd, not asyncio's millisecond-rounded sleep
    assert late.min() >= 0.0, late.min()  # never early
    with pytest.raises(OSError):
        os.fstat(fd)  # closed


def test_another_clock_or_a_due_instant_sleeps_with_asyncio():
    fake = [100.0]

    async def run():
        wake = WakeTimer(clock=lambda: fake[0])
        await wake.until(100.002)  # 2 ms on the fake clock
        await wake.until(float("nan"))  # due: one turn of the loop
        await wake.until(99.0)
        return wake.precise

    t0 = time.monotonic()
    assert asyncio.run(run()) is False
    assert time.monotonic() - t0 < 1.0
