"""Telemetry and time mapping: the latest vehicle state from the autopilot's messages, on our clock.

- Position, velocity (LOCAL_POSITION_NED) and attitude, rates (ATTITUDE_QUATERNION) are stamped in the
  autopilot's time (``time_boot_ms``) mapped to our monotonic clock through TIMESYNC (the link accepts
  TIMESYNC from the autopilot only); the arrival time until TIMESYNC has answered.
- Gimbal joint angles from GIMBAL_DEVICE_ATTITUDE_STATUS; who controls the gimbal from
  GIMBAL_MANAGER_STATUS. No gimbal status means no vehicle state (never silent zero angles).
- EXTENDED_SYS_STATE's landed state; HOME_POSITION's local position and altitude; STATUSTEXT.
- An autopilot reboot shows as ``time_boot_ms`` going back by more than ``REBOOT_STEP_S``, confirmed by a
  later message that continues the new count (``reboots`` counts them; the sequencer re-reads the autopilot's
  parameters then). A lone message from the past (a replayed or stray one: the link is unsigned) is refused,
  so that it cannot make the companion forget the vehicle's state.
- Values no vehicle can have are refused like non-finite ones (counted in ``rejected``; the last good
  sample stays, and ages): a position beyond ``MAX_ABS_POSITION_M`` from the local origin, a speed above
  ``MAX_SPEED_M_S``, a body rate above ``convert.MAX_RATE_RAD_S`` (a corrupted or absurd message must not
  become the vehicle state: it would move the hold setpoints, trip the geofence or seed the MPC).

:func:`predict_state` carries a state forward by its age plus the expected solve time before it seeds
the MPC (constant velocity and body rates). Frames: world ENU, body FLU (NED/FRD only in ``mavlink``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mav

from ..geometry import quat_to_rot, quat_turned_by_body_rate
from ..mavlink import convert
from ..mavlink.position_target import MAX_ABS_POSITION_M
from .pipeline import VehicleState

TELEMETRY = ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "GIMBAL_DEVICE_ATTITUDE_STATUS",
             "GIMBAL_MANAGER_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "STATUSTEXT")  # fmt: skip
REBOOT_STEP_S = 1.0  # s, time_boot_ms going back by more than this is a reboot
MAX_PREDICT_S = 0.1  # s, a state is never predicted further than this (an older one is stale anyway)
MAX_SPEED_M_S = 100.0  # m/s, a faster velocity in telemetry is corrupt [chosen: 3x a racing quadrotor]


def _plausible(name: str, values: np.ndarray, bound: float, unit: str) -> np.ndarray:
    if float(np.max(np.abs(values))) > bound:
        raise convert.TelemetryRejected(f"{name} beyond {bound:g} {unit}: {np.asarray(values).tolist()}")
    return values


def autopilot_time_to_local(link, t_autopilot_s: float, arrival_s: float, max_early_s: float) -> float:
    """An autopilot-clock stamp (s) on our clock through TIMESYNC, never later than ``arrival_s`` (the sync has
    sub-ms errors); ``arrival_s`` itself before the sync has answered or when the mapped time is implausible
    (``max_early_s`` or more before arrival)."""
    t = link.to_local_time(t_autopilot_s)
    if t is None or not arrival_s - max_early_s < t:
        return arrival_s
    return min(t, arrival_s)


def predict_state(state: VehicleState, dt_s: float) -> VehicleState:
    """``state`` carried ``dt_s`` (s, clipped to [0, MAX_PREDICT_S]) forward: position by the velocity,
    attitude by the body rates, gimbal by its rates; ``t_s`` advanced by the same amount."""
    dt = min(max(float(dt_s), 0.0), MAX_PREDICT_S)
    if dt == 0.0:
        return state
    return dataclasses.replace(
        state, t_s=state.t_s + dt, pos_w_m=state.pos_w_m + state.vel_w_m_s * dt,
        q_wb=quat_turned_by_body_rate(state.q_wb, state.omega_b_rad_s, dt),
        gimbal_angles_rad=state.gimbal_angles_rad + state.gimbal_rates_rad_s * dt,
    )  # fmt: skip


class Telemetry:
    """Latest vehicle state assembled from the autopilot's telemetry. Times on the daemon's clock (s)."""

    def __init__(self, axes: tuple[str, ...], link, clock: Callable[[], float]) -> None:
        self.axes, self.link, self.clock = axes, link, clock
        self.pos = self.att = None  # (t_s, arrival_s, values...)
        self.gimbal: tuple[float, np.ndarray, np.ndarray] | None = None  # (time s, joint angles rad, rates rad/s)
        self.gimbal_primary: tuple[int, int] | None = None  # GIMBAL_MANAGER_STATUS primary control (sys, comp)
        self.gimbal_status_t: float = -math.inf  # arrival of the last GIMBAL_MANAGER_STATUS
        self.landed_state = mav.MAV_LANDED_STATE_UNDEFINED
        self.home_amsl_m: float | None = None
        self.home_w_m: np.ndarray | None = None  # HOME_POSITION's local position (m, world ENU)
        self.rejected = 0
        self.reboots = 0
        self.boot_ms: int | None = None  # the autopilot's latest time_boot_ms
        self._reboot_ms: int | None = None  # time_boot_ms of a step back not yet confirmed as a reboot
        self.status_texts: list[str] = []

    def _stamp(self, time_boot_ms: int, arrival: float) -> float:
        if self.boot_ms is not None and time_boot_ms < self.boot_ms - REBOOT_STEP_S * 1e3:
            if self._reboot_ms is None or not self._reboot_ms < time_boot_ms < self._reboot_ms + REBOOT_STEP_S * 1e3:
                self._reboot_ms = int(time_boot_ms)  # a reboot, if the next message continues from here
                raise convert.TelemetryRejected(f"time_boot_ms went back to {time_boot_ms} (unconfirmed reboot)")
            self.reboots += 1
            self.pos = self.att = None  # nothing from before the reboot describes the vehicle now
        self._reboot_ms = None
        self.boot_ms = int(time_boot_ms)
        return autopilot_time_to_local(self.link, time_boot_ms * 1e-3, arrival, max_early_s=0.5)

    def on_message(self, msg) -> None:
        now = self.clock()
        ap = self.link.autopilot
        if ap.known and (msg.get_srcSystem(), msg.get_srcComponent()) != (ap.system_id, ap.component_id):
            return
        name = msg.get_type()
        try:
            if name == "LOCAL_POSITION_NED":
                p, v = convert.local_position_ned(msg)
                _plausible("LOCAL_POSITION_NED position", p, MAX_ABS_POSITION_M, "m")
                _plausible("LOCAL_POSITION_NED velocity", v, MAX_SPEED_M_S, "m/s")
                self.pos = (self._stamp(msg.time_boot_ms, now), now, p, v)
            elif name == "ATTITUDE_QUATERNION":
                q, w = convert.attitude_quaternion(msg)
                _plausible("ATTITUDE_QUATERNION rates", w, convert.MAX_RATE_RAD_S, "rad/s")
                self.att = (self._stamp(msg.time_boot_ms, now), now, q, w)
            elif name == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                q_wb = self.att[2] if self.att is not None else None
                g, gr = convert.gimbal_device_attitude(msg, self.axes, q_wb)
                # its own time (the arrival when implausible, e.g. a device that leaves it 0); not a reboot sign
                self.gimbal = (autopilot_time_to_local(self.link, msg.time_boot_ms * 1e-3, now, 0.5), g, gr)
            elif name == "GIMBAL_MANAGER_STATUS":
                self.gimbal_primary = (int(msg.primary_control_sysid), int(msg.primary_control_compid))
                self.gimbal_status_t = now
            elif name == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
            elif name == "HOME_POSITION":
                home, amsl = convert.home_position(msg)
                _plausible("HOME_POSITION local position", home, MAX_ABS_POSITION_M, "m")
                self.home_w_m, self.home_amsl_m = home, amsl
            elif name == "STATUSTEXT":
                text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
                self.status_texts.append(text.split("\x00", 1)[0])
                del self.status_texts[:-20]
        except (convert.TelemetryRejected, ValueError):
            self.rejected += 1

    @property
    def in_air(self) -> bool:
        return self.landed_state == mav.MAV_LANDED_STATE_IN_AIR

    @property
    def on_ground(self) -> bool:
        return self.landed_state == mav.MAV_LANDED_STATE_ON_GROUND

    def vehicle_state(self) -> VehicleState | None:
        """The newest state, or None before position, attitude and gimbal have all arrived: at the older of the
        position's and the attitude's times, the attitude and the gimbal angles (each stamped by its own message)
        carried to it by their rates (clipped to +-MAX_PREDICT_S). A frame's camera rotation is composed from
        them: the gimbal's status (50 Hz) taken as of the state's time was up to 20 ms off, 0.01-0.04 rad in a
        gimbal sweep, which the VIO's gate refuses."""
        if self.pos is None or self.att is None or self.gimbal is None:
            return None
        t = min(self.pos[0], self.att[0])
        t_g, g, gr = self.gimbal
        dt_a = float(np.clip(t - self.att[0], -MAX_PREDICT_S, MAX_PREDICT_S))
        dt_g = float(np.clip(t - t_g, -MAX_PREDICT_S, MAX_PREDICT_S))
        q = quat_turned_by_body_rate(self.att[2], self.att[3], dt_a)
        return VehicleState(t, self.pos[2], self.pos[3], q, self.att[3], g + gr * dt_g, gr)

    def vertical_thrust(self, thrust_norm: float) -> float | None:
        """T cos(tilt) of a collective thrust ``thrust_norm`` at the current attitude; None without one."""
        if self.att is None:
            return None
        return float(thrust_norm * quat_to_rot(self.att[2])[2, 2])

    def age_s(self) -> float:
        """s since the older of position and attitude arrived (inf before both)."""
        if self.pos is None or self.att is None:
            return math.inf
        return self.clock() - min(self.pos[1], self.att[1])
