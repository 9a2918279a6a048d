"""What a session flies and how it ended: :class:`Mission`, :class:`MissionResult`, and the sequencer's
constants and errors (shared by the daemon and the sequencer)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

MONITOR_HZ = 20.0  # Hz, failsafe checks and sequencer polling
FAILSAFE_HOLD_S = 5.0  # s in hold (auto mode) after a failsafe before landing, if nobody took over
WATCHDOG_STALE_S = 1.0  # s without a fresh control output before the systemd watchdog is starved
HEARTBEAT_RATE_HZ = 20.0  # Hz requested for the autopilot's HEARTBEAT: its mode is what the streamer obeys
STATUSES = ("completed", "stopped", "preempted", "failsafe", "refused", "error")


class DaemonError(RuntimeError):
    """The session could not go on (what failed is in the message)."""


class Stopped(Exception):
    """request_stop() was called."""


@dataclass
class Mission:
    """What the daemon flies. ``duration_s``: time tracking in OFFBOARD (s) in ``auto`` mode, None = until
    stopped (``pilot`` mode always runs until stopped)."""

    duration_s: float | None = 30.0
    preflight_stream_s: float = 1.0  # s of setpoints before asking for OFFBOARD (PX4 wants proof of life)
    offboard_confirm_s: float = 3.0  # s for OFFBOARD to show in HEARTBEAT
    takeoff_timeout_s: float = 30.0
    land_timeout_s: float = 60.0
    state_timeout_s: float = 5.0  # s for the first vehicle state after connecting
    vision_ready_s: float = 10.0  # s after the take-off for a visual estimate to fly on (``state_source: vision``)


@dataclass
class MissionResult:
    status: str  # one of STATUSES
    reason: str = ""
    timings: dict = field(default_factory=dict)  # event -> s since the daemon started
    counters: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "completed"


def takeoff_altitude_amsl_m(home_amsl_m: float | None, altitude_m: float) -> float:
    """MAV_CMD_NAV_TAKEOFF param 7: ``altitude_m`` above home (m AMSL); NaN (the autopilot's default) if home
    is unknown. A home at 0 m AMSL is a known home."""
    return math.nan if home_amsl_m is None else home_amsl_m + altitude_m

