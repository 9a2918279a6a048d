"""The setpoint streamer: at ``mavlink.setpoint_rate_hz``, either tracking setpoints or hold setpoints.

States:
- ``off``: nothing is sent (on the ground, link lost, stopped).
- ``hold``: SET_POSITION_TARGET_LOCAL_NED at the current pose (position + yaw). Outside OFFBOARD the pose
  follows the vehicle (PX4 ignores these setpoints there, and their stream lets the pilot select OFFBOARD);
  in OFFBOARD it is frozen where the hold began (the pose at the first hold after tracking, or after the
  mode became OFFBOARD), so the autopilot holds there on its own estimate; never a pose from before.
- ``track``: the newest planner output as SET_ATTITUDE_TARGET (type_mask 7 or 128) and, while the
  companion owns the gimbal, GIMBAL_MANAGER_SET_PITCHYAW. Only fresh output goes on the wire: the newest
  cycle's setpoint, or the same plan's next stages once their time has come (a late cycle); a stage stays
  on the wire (re-sent) at most ``RESEND_PERIODS`` control periods. Beyond that the autopilot gets holds at
  the current pose until a fresh output comes (``stale_holds``; the failsafe's stall rule acts if it
  lasts). Sent only while the autopilot's last heartbeat says OFFBOARD: on the heartbeat that shows a mode
  other than OFFBOARD (the daemon calls :meth:`send_once` at once), and at every send, a hold at the current
  pose goes out instead, and the streamer stays in ``hold`` (``preemptions``). Nor while the vehicle state
  is older than ``telemetry.MAX_PREDICT_S`` (telemetry stopped): an attitude and thrust planned on a state
  that old would be flown open-loop, so holds at the last pose go out instead, which the autopilot closes on
  its own estimate (``stale_state_holds``), until fresh state comes (or the failsafe's ``state_timeout_s``).

The thrust of a tracking setpoint is re-mapped through the online hover-thrust estimate before it is
encoded. A setpoint that ``mavlink.convert`` refuses (non-finite, out of bounds) is never sent; the
previous one stays (``rejected_setpoints``). Times on the daemon's clock (s).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mav

from ..geometry import quat_to_euler
from ..mavlink import convert
from ..mavlink.position_target import hold_target, position_target_message
from .hover_thrust import FlownThrust
from .telemetry import MAX_PREDICT_S
from .wake import WakeTimer

STATES = ("off", "hold", "track")
RESEND_PERIODS = 2.0  # control periods a plan stage may stay on the wire (re-sent) before it is stale


class SetpointStreamer:
    def __init__(self, cfg, link, telemetry, counters, clock: Callable[[], float], t0: float,
                 hover=None) -> None:  # fmt: skip
        self.cfg, self.link, self.telemetry, self.counters = cfg, link, telemetry, counters
        self.clock, self.t0, self.hover = clock, t0, hover
        self.state = "off"
        self.gimbal_owned = False
        self.plan: tuple | None = None  # (cycle, [(t_s, att, gim), ...]): the newest output and its next stages
        self._ahead: tuple = ((), ())  # the plan's later stages still to encode, and their times (s)
        self.encoded_t = -math.inf  # when the last valid tracking setpoint was made
        self.flown_thrust = FlownThrust()  # the thrust of each send (None: a hold or the stream stopped)
        self.hold = None  # the current hold's PositionTarget (NED)
        self._sent_cycle = -1
        self._last_send: float | None = None
        self.first_send: float | None = None
        self.stream_s = 0.0  # s spent streaming (sum of send intervals)
        self.stream_sends = 0
        self.last_hold_t = -math.inf
        self.last_track_t = -math.inf

    # ------------------------------------------------------------------ control
    def set_state(self, state: str) -> None:
        if state not in STATES:
            raise ValueError(f"unknown streamer state {state!r}")
        if state != "track":
            self.flown_thrust.record(self.clock(), None)
        if state == "off":
            self._last_send = None
        if state == "track" and self.state != "track":
            self.plan, self.encoded_t = None, -math.inf  # never a setpoint planned before this handover
        if state != self.state:
            self.hold = None  # a hold after this change is made at the pose of its first send
        self.state = state

    @property
    def streaming(self) -> bool:
        return self.state != "off"

    def offer(self, index: int, sp, ahead=()) -> str | None:
        """Encode a planner setpoint (``runtime.supervisor.Setpoint``, for ``sp.t_s`` on our clock) for tracking;
        the same plan's later stages ``ahead`` (a sequence of setpoints, or None past the plan's end, with their
        ``times_s``) are read and encoded only once their time comes (:meth:`current`). Why ``sp`` was refused,
        or None."""
        try:
            first = self._encode(sp)
        except convert.SetpointRejected as exc:
            self.counters.rejected_setpoints += 1
            return str(exc)
        self.plan = (index, [(float(sp.t_s), *first)])
        times = getattr(ahead, "times_s", None)
        self._ahead = (ahead, tuple(float(a.t_s) for a in ahead) if times is None else tuple(times))
        self.encoded_t = self.clock()
        return None

    def _next_stage_t(self, plan: list, k: int) -> float | None:
        """When plan stage ``k`` + 1 is due: encoded already, or (``k`` the last encoded) still to be read from the
        offered stages."""
        if k + 1 < len(plan):
            return plan[k + 1][0]
        _, times = self._ahead
        return times[k] if k < len(times) else None

    def _encode_stage(self, plan: list, k: int) -> bool:
        """Read and encode plan stage ``k`` (= len(plan)) from the offered stages; False (no more stages) when
        the plan no longer covers it or the encoder refuses it."""
        ahead, times = self._ahead
        sp = ahead[k - 1]
        try:
            if sp is None:
                raise convert.SetpointRejected("past the plan")
            plan.append((float(sp.t_s), *self._encode(sp)))
            return True
        except convert.SetpointRejected:
            self._ahead = ((), ())
            return False

    def _encode(self, sp) -> tuple:
        rt, fs = self.cfg.runtime, self.cfg.failsafe
        thrust = sp.thrust_norm
        if self.hover is not None and math.isfinite(thrust):
            thrust = self.hover.to_autopilot(thrust, self.cfg.vehicle.hover_thrust)
        att = convert.attitude_target(_with_thrust(sp, thrust), rt.setpoint_type, fs.max_tilt_rad,
                                      self.cfg.sl_mpc.body_rate_max_rad_s)  # fmt: skip
        gim = convert.gimbal_pitchyaw(sp.gimbal_angles_rad, sp.gimbal_rates_rad_s, self.cfg.gimbal.joints)
        return att, gim

    def current(self) -> tuple | None:
        """The plan entry for now: (key, att, gim), the latest stage whose time has come, or the first one; None
        when the newest one is more than ``RESEND_PERIODS`` periods old (stale: no tracking setpoint)."""
        if self.plan is None:
            return None
        index, plan = self.plan
        now = self.clock()
        period = 1.0 / self.cfg.runtime.control_rate_hz
        k = 0
        while (t_next := self._next_stage_t(plan, k)) is not None and t_next <= now + 0.5 * period:
            if k + 1 == len(plan) and not self._encode_stage(plan, k + 1):
                break
            k += 1
        if now - plan[k][0] > RESEND_PERIODS * period:
            return None
        return (index, k), plan[k][1], plan[k][2]

    # ------------------------------------------------------------------ the stream
    async def run(self) -> None:
        """The stream at ``mavlink.setpoint_rate_hz``, woken at each send's time by a timerfd (:mod:`.wake`)."""
        period = 1.0 / self.cfg.mavlink.setpoint_rate_hz
        wake = WakeTimer(self.clock)
        next_t = self.clock()
        try:
            while True:
                self.send_once()
                next_t += period
                if next_t - self.clock() < -period:
                    next_t = self.clock()
                await wake.until(next_t)
        finally:
            wake.close()

    def send_once(self) -> None:
        if self.state == "track" and self.link.autopilot.mode != "OFFBOARD":
            self.counters.preemptions += 1
            self.set_state("hold")  # someone else has the vehicle: from now on only holds at the current pose
        if self.state == "track":
            entry = self.current()
            if entry is not None and self.telemetry.age_s() > MAX_PREDICT_S:  # flown open-loop: hold instead
                self.counters.stale_state_holds += 1
                self._send_hold()
            elif entry is not None:
                self._send_tracking(*entry)
            elif self.plan is not None:  # planner output too old: the autopilot holds until a fresh one comes
                self.counters.stale_holds += 1
                self._send_hold()
            else:  # before the first output of this handover
                self._send_hold()
        elif self.state == "hold":
            self._send_hold()

    def _send_hold(self) -> None:
        follow = self.link.autopilot.mode != "OFFBOARD"
        if follow or self.hold is None:
            pose = self._current_pose()
            if pose is None:
                return
            try:
                self.hold = hold_target(*pose)
            except convert.SetpointRejected:
                self.counters.rejected_setpoints += 1
                return
        m = self.cfg.mavlink
        self.link.send(position_target_message(self.hold, self._t_ms(), m.target_system, m.target_component))
        self.counters.hold_setpoints_sent += 1
        self.last_hold_t = self.clock()
        self.flown_thrust.record(self.last_hold_t, None)  # the autopilot's position controller picks the thrust
        self._count_send(None)

    def _current_pose(self) -> tuple | None:
        t = self.telemetry
        if t.pos is None or t.att is None:
            return None
        return t.pos[2], float(quat_to_euler(t.att[2])[2])

    def _send_tracking(self, key, att, gim) -> None:
        m = self.cfg.mavlink
        self.link.send(mav.MAVLink_set_attitude_target_message(
            self._t_ms(), m.target_system, m.target_component, att.type_mask, att.q,
            att.body_roll_rate, att.body_pitch_rate, att.body_yaw_rate, att.thrust))  # fmt: skip
        if self.gimbal_owned:
            self.link.send(mav.MAVLink_gimbal_manager_set_pitchyaw_message(
                m.target_system, m.target_component, gim.flags, m.gimbal_device_id,
                gim.pitch, gim.yaw, gim.pitch_rate, gim.yaw_rate))  # fmt: skip
        self.last_track_t = self.clock()
        self.flown_thrust.record(self.last_track_t, att.thrust)
        self.hold = None  # the vehicle moved on: a hold after this (a stale plan) holds where it is then
        self._count_send(key)

    def _t_ms(self) -> int:
        return int((self.clock() - self.t0) * 1e3) & 0xFFFFFFFF

    def _count_send(self, key) -> None:
        now = self.clock()
        c = self.counters
        c.setpoints_sent += 1
        if key is not None:
            if key == self._sent_cycle:
                c.setpoints_resent += 1
            self._sent_cycle = key
        if self._last_send is not None:
            gap = now - self._last_send
            c.max_setpoint_gap_s = max(c.max_setpoint_gap_s, gap)
            if len(c.gap_ms) < 500_000:
                c.gap_ms.append(gap * 1e3)
            self.stream_s += gap
            self.stream_sends += 1
        elif self.first_send is None:
            self.first_send = now
        self._last_send = now

    @property
    def rate_hz(self) -> float | None:
        """Mean send rate over the time spent streaming, or None before two sends."""
        return self.stream_sends / self.stream_s if self.stream_s > 0 else None


def _with_thrust(sp, thrust: float):
    return sp if thrust == sp.thrust_norm else dataclasses.replace(sp, thrust_norm=thrust)
