"""The failsafe policy: a pure function from a snapshot of the vehicle and the companion to an action.

Checked at the sequencer's monitor rate while the companion is tracking in OFFBOARD. The first rule that
fires wins, in this order (the most fundamental first):

1. the autopilot's heartbeat lost -> ``LINK_LOST`` (stop streaming: PX4's COM_OBL_RC_ACT takes over);
2. the autopilot left OFFBOARD (pilot, ground station, PX4's own failsafe) -> ``PREEMPTED``;
3. the vehicle state stale, no fresh setpoint (pipeline stalled), pipeline errors or solver failures in a
   row, navigation invalid for longer than ``state_timeout_s``, outside the geofence or below the minimum
   altitude -> ``HOLD``;
4. the object lost with ``object_lost_action: land`` -> ``LAND``.

What an action means depends on the start mode and lives in the sequencer: in ``pilot`` mode ``HOLD`` and
``LAND`` both become hold-at-the-current-pose setpoints (the companion never requests a mode or lands);
in ``auto`` mode ``HOLD`` is AUTO.LOITER then a landing, ``LAND`` a landing.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class Action(enum.Enum):
    CONTINUE = "continue"
    LINK_LOST = "link_lost"
    PREEMPTED = "preempted"
    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class Decision:
    action: Action
    reason: str = ""


CONTINUE = Decision(Action.CONTINUE)


@dataclass(frozen=True)
class Snapshot:
    """What the policy looks at; ages and durations in s, positions in m (world ENU, relative to home)."""

    heartbeat_age_s: float
    mode: str  # the autopilot's mode in its last heartbeat, e.g. "OFFBOARD"
    state_age_s: float  # age of the older of position and attitude
    setpoint_age_s: float  # s since the last fresh (valid, encoded) planner output
    consecutive_pipeline_errors: int
    consecutive_solver_failures: int
    nav_invalid_for_s: float  # 0 while the navigation state is valid
    horizontal_from_home_m: float | None  # None before home is known
    height_above_home_m: float | None
    object_lost: bool  # the object had been seen and is lost now


@dataclass(frozen=True)
class Limits:
    """The ``failsafe`` group's limits the policy needs, plus the control period (s)."""

    heartbeat_timeout_s: float
    state_timeout_s: float
    max_consecutive_failures: int
    geofence_radius_m: float
    min_altitude_m: float
    object_lost_action: str  # "hold" | "land"
    control_period_s: float

    @classmethod
    def from_config(cls, cfg) -> Limits:
        fs = cfg.failsafe
        return cls(fs.heartbeat_timeout_s, fs.state_timeout_s, fs.max_consecutive_solver_failures,
                   fs.geofence_radius_m, fs.min_altitude_m, fs.object_lost_action,
                   1.0 / cfg.runtime.control_rate_hz)  # fmt: skip


def decide(s: Snapshot, lim: Limits) -> Decision:
    """The action for snapshot ``s`` under ``lim`` (see the module docstring for the rules and their order)."""
    if not s.heartbeat_age_s <= lim.heartbeat_timeout_s:
        return Decision(Action.LINK_LOST, f"autopilot heartbeat lost for {s.heartbeat_age_s:.1f} s")
    if s.mode != "OFFBOARD":
        return Decision(Action.PREEMPTED, f"the autopilot left OFFBOARD for {s.mode}")
    if not s.state_age_s <= lim.state_timeout_s:
        return Decision(Action.HOLD, f"vehicle state stale ({s.state_age_s:.2f} s)")
    stall_s = max(lim.state_timeout_s, 5 * lim.control_period_s)
    if not s.setpoint_age_s <= stall_s:
        return Decision(Action.HOLD, f"no fresh setpoint for {s.setpoint_age_s:.2f} s (pipeline stalled)")
    if s.consecutive_pipeline_errors >= lim.max_consecutive_failures:
        return Decision(Action.HOLD, f"{s.consecutive_pipeline_errors} pipeline errors in a row")
    if s.consecutive_solver_failures >= lim.max_consecutive_failures:
        return Decision(Action.HOLD, f"{s.consecutive_solver_failures} solver failures in a row")
    if s.nav_invalid_for_s > lim.state_timeout_s:
        return Decision(Action.HOLD, "navigation state invalid (VO lost or stale)")
    d, h = s.horizontal_from_home_m, s.height_above_home_m
    if d is not None and not (math.isfinite(d) and d <= lim.geofence_radius_m):
        return Decision(Action.HOLD, f"outside the geofence ({d:.1f} m > {lim.geofence_radius_m} m from home)")
    if h is not None and not (math.isfinite(h) and h >= lim.min_altitude_m):
        return Decision(Action.HOLD, f"below the minimum altitude ({h:.2f} m < {lim.min_altitude_m} m)")
    if s.object_lost and lim.object_lost_action == "land":
        return Decision(Action.LAND, "object lost")  # ("hold": the pipeline holds and searches by itself)
    return CONTINUE
