"""Overload of the onboard computer, judged from the control loop's own timing (pure; clocked by its caller).

Each control tick reports whether it was late: the worker was still busy with the previous cycle (the tick
skipped), or the event loop woke the tick more than half a period after its time. Over the last
``window_s`` of ticks, a late fraction of ``enter_late_fraction`` or more enters overload; once in
overload, ``leave_windows`` windows' worth of ticks over which every full window had at most
``leave_late_fraction`` late leave it (hysteresis and a dwell, so the state does not flicker: what overload
sheds makes the ticks less late, and a single quiet window under a load that is still there left overload,
to enter it again 1 s later, in a CI run). A relapse, overload entered again within ``RELAPSE_WINDOWS``
windows of leaving it, doubles the dwell that leaves it (up to ``max_leave_windows`` windows), and that long
clear restores it: under a load that shedding alone absorbs, the ticks are quiet while shed and late again
once restored, and without the doubling the state flapped every 3-4 s, each re-entry costing a window of
late ticks (a 2-core machine, 2026-12-21: 1-3 transitions in 8-10 s of load, 5 runs).

What overload changes is the supervisor's defined degradation (:class:`~.scheduler.ControlLoop` applies
it): the view planner runs at 1 / ``view_rate_divisor`` of ``runtime.view_planner_rate_hz`` (its views are
shifted in between), and the perception process perceives every ``frame_stride``-th camera frame. The
control cycle itself (object filter, OT-MPC, SL-MPC or PAMPC, supervisor) and the setpoint stream keep
their rate; the streamer's re-send bound still holds every tracking setpoint to fresh output.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

RELAPSE_WINDOWS = 10  # windows: overload entered again this soon after leaving it is a relapse


@dataclass(frozen=True)
class OverloadChange:
    """A transition: ``overloaded`` is the new state, ``late_fraction`` the window's (0..1) that caused it."""

    overloaded: bool
    late_fraction: float


class OverloadMonitor:
    def __init__(self, control_rate_hz: float, window_s: float, enter_late_fraction: float,
                 leave_late_fraction: float, leave_windows: int = 1,
                 max_leave_windows: int | None = None) -> None:  # fmt: skip
        if not 0.0 <= leave_late_fraction < enter_late_fraction <= 1.0:
            raise ValueError("need 0 <= leave_late_fraction < enter_late_fraction <= 1")
        max_leave_windows = leave_windows if max_leave_windows is None else max_leave_windows
        if not 1 <= leave_windows <= max_leave_windows:
            raise ValueError("need 1 <= leave_windows <= max_leave_windows")
        self.n = max(1, round(window_s * control_rate_hz))
        self.enter, self.leave = enter_late_fraction, leave_late_fraction
        self.leave_windows = self._base_windows = leave_windows  # the dwell now (windows): doubles on a relapse
        self._max_windows = max_leave_windows
        self._late: deque[bool] = deque(maxlen=self.n)
        self._count = 0
        self._quiet = 0
        self._clear_ticks = -1  # ticks since overload was last left (-1: never entered, or clear long enough)
        self.overloaded = False
        self.transitions = 0

    @classmethod
    def from_config(cls, cfg) -> OverloadMonitor:
        o = cfg.runtime.overload
        return cls(cfg.runtime.control_rate_hz, o.window_s, o.enter_late_fraction, o.leave_late_fraction,
                   o.leave_windows, o.max_leave_windows)  # fmt: skip

    @property
    def late_fraction(self) -> float:
        """Late ticks / ticks in the window so far (0 before the first tick)."""
        return self._count / len(self._late) if self._late else 0.0

    def tick(self, late: bool) -> OverloadChange | None:
        """One control tick; the transition it caused, or None."""
        if len(self._late) == self.n:
            self._count -= self._late[0]
        self._late.append(bool(late))
        self._count += bool(late)
        if not self.overloaded and self._clear_ticks >= 0:
            self._clear_ticks += 1
            if self._clear_ticks >= RELAPSE_WINDOWS * self.n:  # clear long enough: the dwell comes back down
                self.leave_windows, self._clear_ticks = self._base_windows, -1
        if len(self._late) < self.n:
            return None
        f = self.late_fraction
        self._quiet = self._quiet + 1 if self.overloaded and f <= self.leave else 0
        leave_ticks = (self.leave_windows - 1) * self.n + 1  # consecutive quiet full windows' ends
        if (not self.overloaded and f >= self.enter) or self._quiet >= leave_ticks:
            self.overloaded = not self.overloaded
            self.transitions += 1
            if self.overloaded and self._clear_ticks >= 0:  # a relapse
                self.leave_windows = min(2 * self.leave_windows, self._max_windows)
            self._clear_ticks = -1 if self.overloaded else 0
            self._late.clear()  # judge the new state on a window of its own
            self._count = self._quiet = 0
            return OverloadChange(self.overloaded, f)
        return None
