"""The failsafe policy is a pure function: each rule fires on its own, in its order, and only past its limit."""

from __future__ import annotations

import dataclasses
import math

import pytest

from slot_companion.config import load_config
from slot_companion.runtime.failsafe import Action, Limits, Snapshot, decide

CFG = load_config([])
LIM = Limits.from_config(CFG)
OK = Snapshot(heartbeat_age_s=0.1, mode="OFFBOARD", state_age_s=0.01, setpoint_age_s=0.01,
              consecutive_pipeline_errors=0, consecutive_solver_failures=0, nav_invalid_for_s=0.0,
              horizontal_from_home_m=2.0, height_above_home_m=1.5, object_lost=False)  # fmt: skip


def _with(**kw) -> Snapshot:
    return dataclasses.replace(OK, **kw)


def test_a_healthy_snapshot_continues():
    assert decide(OK, LIM).action is Action.CONTINUE
    assert decide(_with(horizontal_from_home_m=None, height_above_home_m=None), LIM).action is Action.CONTINUE


@pytest.mark.parametrize(
    ("change", "action", "reason"),
    [
        ({"heartbeat_age_s": LIM.heartbeat_timeout_s + 0.1}, Action.LINK_LOST, "heartbeat lost"),
        ({"heartbeat_age_s": math.inf}, Action.LINK_LOST, "heartbeat lost"),
        ({"mode": "POSCTL"}, Action.PREEMPTED, "left OFFBOARD for POSCTL"),
        ({"mode": "AUTO.LOITER"}, Action.PREEMPTED, "left OFFBOARD for AUTO.LOITER"),
        ({"state_age_s": LIM.state_timeout_s + 0.01}, Action.HOLD, "vehicle state stale"),
        ({"state_age_s": math.nan}, Action.HOLD, "vehicle state stale"),
        ({"setpoint_age_s": LIM.state_timeout_s + 0.01}, Action.HOLD, "pipeline stalled"),
        ({"consecutive_pipeline_errors": LIM.max_consecutive_failures}, Action.HOLD, "pipeline errors in a row"),
        ({"consecutive_solver_failures": LIM.max_consecutive_failures}, Action.HOLD, "solver failures in a row"),
        ({"nav_invalid_for_s": LIM.state_timeout_s + 0.01}, Action.HOLD, "navigation state invalid"),
        ({"horizontal_from_home_m": LIM.geofence_radius_m + 0.1}, Action.HOLD, "outside the geofence"),
        ({"horizontal_from_home_m": math.nan}, Action.HOLD, "outside the geofence"),
        ({"height_above_home_m": LIM.min_altitude_m - 0.01}, Action.HOLD, "below the minimum altitude"),
    ],
)
def test_each_rule_fires_past_its_limit(change, action, reason):
    d = decide(_with(**change), LIM)
    assert d.action is action and reason in d.reason, d


@pytest.mark.parametrize(
    "change",
    [
        {"heartbeat_age_s": LIM.heartbeat_timeout_s}, {"state_age_s": LIM.state_timeout_s},
        {"consecutive_pipeline_errors": LIM.max_consecutive_failures - 1},
        {"consecutive_solver_failures": LIM.max_consecutive_failures - 1},
        {"nav_invalid_for_s": LIM.state_timeout_s}, {"horizontal_from_home_m": LIM.geofence_radius_m},
        {"height_above_home_m": LIM.min_altitude_m},
    ],
)
def test_at_the_limit_it_still_continues(change):
    assert decide(_with(**change), LIM).action is Action.CONTINUE


def test_the_order_of_the_rules():
    # a lost link outranks everything: nothing can be commanded anyway
    assert decide(_with(heartbeat_age_s=10.0, mode="POSCTL", state_age_s=9.0), LIM).action is Action.LINK_LOST
    # someone else flying outranks our own troubles: never fight the pilot
    assert decide(_with(mode="POSCTL", state_age_s=9.0, object_lost=True), LIM).action is Action.PREEMPTED
    # a hold outranks a landing for a lost object
    lim_land = dataclasses.replace(LIM, object_lost_action="land")
    assert decide(_with(state_age_s=9.0, object_lost=True), lim_land).action is Action.HOLD


def test_object_lost_lands_only_when_configured():
    assert decide(_with(object_lost=True), LIM).action is Action.CONTINUE  # "hold": the pipeline searches
    d = decide(_with(object_lost=True), dataclasses.replace(LIM, object_lost_action="land"))
    assert d.action is Action.LAND and d.reason == "object lost"


def test_the_stall_bound_is_at_least_five_control_periods():
    lim = dataclasses.replace(LIM, state_timeout_s=0.001)
    assert decide(_with(setpoint_age_s=4.5 * lim.control_period_s, state_age_s=0.0), lim).action is Action.CONTINUE
    assert decide(_with(setpoint_age_s=5.5 * lim.control_period_s, state_age_s=0.0), lim).action is Action.HOLD
