"""SET_POSITION_TARGET_LOCAL_NED for holding a pose: ENU position + yaw in, NED fields out, checked.

A hold is a position + yaw setpoint (velocity, acceleration and yaw rate ignored), which PX4 holds on its
own estimate in OFFBOARD and ignores in every other mode.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mav

from ..geometry import enu_to_ned
from .convert import SetpointRejected

#: position + yaw: ignore velocity, acceleration and yaw rate (PX4's "position setpoint" type mask)
HOLD_TYPE_MASK = (mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
                  | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
                  | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                  | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # fmt: skip
MAX_ABS_POSITION_M = 1e4  # m, a local position beyond this is not a hold, it is a bug


class PositionTarget(NamedTuple):
    type_mask: int
    x: float  # m, north
    y: float  # m, east
    z: float  # m, down
    yaw: float  # rad, from north, clockwise, in [-pi, pi]


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading from east counter-clockwise (ENU/FLU) -> from north clockwise (NED/FRD), wrapped to [-pi, pi]."""
    return math.remainder(math.pi / 2.0 - yaw_enu_rad, 2.0 * math.pi)


def hold_target(pos_w_m, yaw_rad: float) -> PositionTarget:
    """The hold setpoint at ``pos_w_m`` (m, world ENU) and heading ``yaw_rad`` (ENU); raises
    ``SetpointRejected`` for a non-finite or absurd pose."""
    p = np.asarray(pos_w_m, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(yaw_rad):
        raise SetpointRejected(f"hold pose not finite: {p.tolist()}, yaw {yaw_rad}")
    if np.max(np.abs(p)) > MAX_ABS_POSITION_M:
        raise SetpointRejected(f"hold position {p.tolist()} m beyond {MAX_ABS_POSITION_M:g} m")
    n = enu_to_ned(p)
    return PositionTarget(HOLD_TYPE_MASK, float(n[0]), float(n[1]), float(n[2]), yaw_enu_to_ned(yaw_rad))


def position_target_message(t: PositionTarget, time_boot_ms: int, target_system: int, target_component: int):
    """The SET_POSITION_TARGET_LOCAL_NED message of ``t`` (MAV_FRAME_LOCAL_NED)."""
    return mav.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, mav.MAV_FRAME_LOCAL_NED, t.type_mask,
        t.x, t.y, t.z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, t.yaw, 0.0,
    )  # fmt: skip
