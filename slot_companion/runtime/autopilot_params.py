"""The autopilot's parameters the companion depends on, read over the PARAM protocol, and their checks.

- ``MPC_THR_HOVER`` (normalized thrust) seeds the hover-thrust estimator's thrust map;
- ``COM_OF_LOSS_T`` (s): how long PX4 waits after the last offboard setpoint before its failsafe;
- ``COM_OBL_RC_ACT``: what PX4 does then (0 position, 1 altitude, 2 stabilized, 3 return, 4 land,
  5 hold, 6 terminate, 7 disarm).

Read at connect and again after an autopilot reboot. :func:`offboard_refusal` is pure: it says why the
companion must not fly offboard with these values under the ``failsafe`` limits (None = fine).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

NAMES = ("MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT")
_INT_TYPES = {mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT32,
              mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_UINT32}  # fmt: skip


@dataclass(frozen=True)
class AutopilotParams:
    hover_thrust: float | None = None  # MPC_THR_HOVER
    offboard_loss_timeout_s: float | None = None  # COM_OF_LOSS_T
    offboard_loss_action: int | None = None  # COM_OBL_RC_ACT

    def as_dict(self) -> dict:
        return {"MPC_THR_HOVER": self.hover_thrust, "COM_OF_LOSS_T": self.offboard_loss_timeout_s,
                "COM_OBL_RC_ACT": self.offboard_loss_action}  # fmt: skip


def param_value(msg) -> float:
    """PARAM_VALUE's value, with PX4's bytewise encoding for integer types (the int's bytes in the float)."""
    if msg.param_type in _INT_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
    return float(msg.param_value)


def param_id(msg) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode(errors="replace")
    return pid.split("\x00", 1)[0]


async def read_params(link, timeout_s: float = 1.0, retries: int = 2) -> AutopilotParams:
    """PARAM_REQUEST_READ each of :data:`NAMES` from the autopilot (None for a parameter that never came)."""
    from ..mavlink.link import LinkError

    values: dict[str, float] = {}
    for name in NAMES:
        for _ in range(retries + 1):
            link.send(mav.MAVLink_param_request_read_message(
                link.target_system, link.target_component, name.encode(), -1))  # fmt: skip
            try:
                msg = await link.wait_message("PARAM_VALUE", timeout_s, lambda m, n=name: param_id(m) == n)
            except LinkError:
                continue
            v = param_value(msg)
            if math.isfinite(v):
                values[name] = v
            break
    act = values.get("COM_OBL_RC_ACT")
    return AutopilotParams(values.get("MPC_THR_HOVER"), values.get("COM_OF_LOSS_T"),
                           None if act is None else int(act))  # fmt: skip


def offboard_refusal(p: AutopilotParams, failsafe_cfg) -> str | None:
    """Why offboard must be refused with these parameters (laxer than the configured limits), or None."""
    fs = failsafe_cfg
    if p.offboard_loss_timeout_s is None or p.offboard_loss_action is None:
        return "the autopilot's COM_OF_LOSS_T / COM_OBL_RC_ACT could not be read"
    if not p.offboard_loss_timeout_s <= fs.max_offboard_loss_timeout_s:
        return (f"COM_OF_LOSS_T {p.offboard_loss_timeout_s:g} s is longer than failsafe.max_offboard_loss_timeout_s "
                f"{fs.max_offboard_loss_timeout_s:g} s")  # fmt: skip
    if p.offboard_loss_action not in fs.offboard_loss_actions:
        return (f"COM_OBL_RC_ACT {p.offboard_loss_action} is not one of failsafe.offboard_loss_actions "
                f"{list(fs.offboard_loss_actions)}")  # fmt: skip
    return None


def hover_seed(p: AutopilotParams, default: float) -> float:
    """MPC_THR_HOVER when the autopilot gave a plausible one (0.05..0.95), else ``default``."""
    h = p.hover_thrust
    return h if h is not None and 0.05 <= h <= 0.95 else default
