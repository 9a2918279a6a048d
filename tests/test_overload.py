"""The overload monitor (runtime.overload): a window of late control ticks enters overload, a quiet one leaves
it, nothing in between flickers; and the scheduler's degradation follows it."""

from __future__ import annotations

import pytest

from slot_companion.config import ConfigError, load_config
from slot_companion.runtime.overload import OverloadMonitor


def _feed(m: OverloadMonitor, late_every: int, n: int) -> list:
    """n ticks, every ``late_every``-th late (0: none); the transitions."""
    return [c for i in range(n) if (c := m.tick(late_every > 0 and i % late_every == 0)) is not None]


def test_a_late_window_enters_overload_and_a_quiet_one_leaves_it():
    m = OverloadMonitor(100.0, 1.0, 0.3, 0.1)
    assert _feed(m, 5, 1000) == [] and not m.overloaded  # 20 % late: below the entry
    changes = _feed(m, 2, 100)  # 50 % late: in within a window, once the sliding share reaches 30 %
    assert [c.overloaded for c in changes] == [True] and 0.3 <= changes[0].late_fraction < 0.32
    assert _feed(m, 5, 1000) == [] and m.overloaded  # 20 %: not quiet enough to leave
    changes = _feed(m, 20, 100)  # 5 % late: out after one full window
    assert [c.overloaded for c in changes] == [False] and not m.overloaded
    assert m.transitions == 2


def test_leaving_needs_leave_windows_of_quiet_ticks():
    """leave_windows 2: one quiet window between loaded ones (what shedding does under a load still there)
    stays in overload; two windows' worth of quiet ticks leave it."""
    m = OverloadMonitor(100.0, 1.0, 0.3, 0.1, leave_windows=2)
    _feed(m, 1, 100)
    assert m.overloaded
    assert _feed(m, 0, 100) == [] and m.overloaded  # one quiet window: still in
    assert _feed(m, 1, 50) == [] and m.overloaded  # loaded again
    left = [i for i in range(300) if m.tick(False) is not None]
    # out once the window has been at most 10 % late for 101 ticks: 90 quiet ticks after the load, + 100
    assert left == [189] and not m.overloaded
    assert load_config([]).runtime.overload.leave_windows == 2


def _quiet_ticks_to_leave(m: OverloadMonitor) -> int:
    """From in overload: quiet ticks until it leaves."""
    assert m.overloaded
    return next(i + 1 for i in range(10_000) if m.tick(False) is not None)


def test_a_relapse_doubles_the_dwell_that_leaves_overload_and_a_long_clear_restores_it():
    """What shedding alone absorbs: quiet while shed, late once restored. Each re-entry within RELAPSE_WINDOWS
    windows of leaving doubles the quiet ticks that leave (2, 4, then the cap 6 windows); a long clear brings
    the dwell back to 2 windows."""
    from slot_companion.runtime.overload import RELAPSE_WINDOWS

    m = OverloadMonitor(100.0, 1.0, 0.3, 0.1, leave_windows=2, max_leave_windows=6)
    dwell = []
    for _ in range(4):
        _feed(m, 1, 100)  # late again right after leaving: a relapse (the first entry is none)
        dwell.append(_quiet_ticks_to_leave(m))
    assert dwell == [200, 400, 600, 600]  # a window to judge + (windows - 1) * 100 + 1 ticks, less the first
    assert _feed(m, 0, RELAPSE_WINDOWS * 100) == [] and m.leave_windows == 2  # clear long enough
    _feed(m, 1, 100)  # in at the 30th late tick (a full window 30 % late): 70 late ticks in its own window
    assert _quiet_ticks_to_leave(m) == 190  # 2 windows again: 90 ticks to bring the window to 10 %, + 100
    assert load_config([]).runtime.overload.max_leave_windows >= load_config([]).runtime.overload.leave_windows
    with pytest.raises(ValueError):
        OverloadMonitor(100.0, 1.0, 0.3, 0.1, leave_windows=3, max_leave_windows=2)
    with pytest.raises(ConfigError, match="max_leave_windows"):
        load_config([], ["runtime.overload.leave_windows=9", "runtime.overload.max_leave_windows=8"])


def test_each_state_is_judged_on_a_full_window_of_its_own():
    m = OverloadMonitor(100.0, 1.0, 0.3, 0.1)
    _feed(m, 1, 100)  # all late: in
    assert m.overloaded
    assert _feed(m, 0, 99) == []  # 99 quiet ticks: not yet a window of the new state
    assert [c.overloaded for c in _feed(m, 0, 1)] == [False]


def test_the_limits_are_validated():
    with pytest.raises(ValueError):
        OverloadMonitor(100.0, 1.0, 0.1, 0.3)
    with pytest.raises(ConfigError, match="leave_late_fraction"):
        load_config([], ["runtime.overload.leave_late_fraction=0.5", "runtime.overload.enter_late_fraction=0.4"])
    with pytest.raises(ConfigError, match="frame_stride"):
        load_config([], ["runtime.overload.frame_stride=0"])


def test_the_scheduler_sheds_the_view_planner_ot_mpc_and_frames_while_overloaded_and_restores_them():
    from types import SimpleNamespace

    from slot_companion.runtime.overload import OverloadChange
    from slot_companion.runtime.scheduler import ControlLoop

    cfg = load_config([])
    rates, strides, marks, every = [], [], [], []
    pipeline = SimpleNamespace(set_view_rate_hz=rates.append, set_ot_mpc_every=every.append)
    counters = SimpleNamespace(overload_transitions=0)
    loop = ControlLoop(cfg, pipeline, None, None, None, counters, lambda: 0.0, 0.0,
                       mark=lambda name, **kw: marks.append((name, kw)))  # fmt: skip
    loop.perception_worker = SimpleNamespace(set_frame_stride=strides.append)
    loop._on_overload(OverloadChange(True, 0.42))
    loop._on_overload(OverloadChange(False, 0.05))
    o, hz = cfg.runtime.overload, cfg.runtime.view_planner_rate_hz
    assert rates == [hz / o.view_rate_divisor, hz] and strides == [o.frame_stride, 1]
    assert every == [o.ot_mpc_divisor, 1] and o.ot_mpc_divisor > 1
    assert [n for n, _ in marks] == ["overload", "overload_cleared"] and marks[0][1]["late_fraction"] == 0.42
    assert counters.overload_transitions == 2
    loop.close()
    # flown on vision, perception is the navigation: never shed
    vision = load_config([], ["runtime.state_source=vision", "runtime.vision_estimator=vio"])
    strides.clear()
    loop = ControlLoop(vision, pipeline, None, None, None, counters, lambda: 0.0, 0.0)
    loop.perception_worker = SimpleNamespace(set_frame_stride=strides.append)
    loop._on_overload(OverloadChange(True, 0.6))
    assert strides == [1] and vision.runtime.overload.frame_stride > 1
    loop.close()
