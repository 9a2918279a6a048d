"""The mission / mode sequencer: what the companion does, and when, in each start mode.

``pilot`` (the default, and the systemd unit's): the companion never arms, takes off, requests a mode or
lands. It connects, waits until the vehicle is armed and in the air, then streams hold-at-the-current-pose
setpoints (PX4 needs a live stream before OFFBOARD can be selected). When the pilot selects OFFBOARD (and
the autopilot's offboard-loss parameters pass the ``failsafe`` limits) it resets the planners and tracks
the object. When the mode leaves OFFBOARD, for any reason, the streamer stops tracking at its next send
and holds at the current pose again; a failsafe in OFFBOARD holds there (frozen) until the pilot takes the
vehicle and hands it back. It runs until stopped (SIGTERM): then it stops streaming, so the autopilot
holds on its own (COM_OBL_RC_ACT) or the pilot flies, and it releases the gimbal.

``auto`` (``fly`` and tests, named explicitly): arm, take off, hold stream, OFFBOARD, track for the
duration, land, disarm. It refuses to arm a vehicle that is armed, in the air, or has flown since the
autopilot booted (:mod:`.restart_guard`), or whose offboard-loss parameters are laxer than the limits.
Every command first checks that the vehicle is in the mode the sequence expects (nothing is sent over a
pilot who took the vehicle: that ends the mission as ``preempted``). Failsafes: hold (AUTO.LOITER) for
``FAILSAFE_HOLD_S``, then land unless someone took over; a lost link commands nothing (PX4's own
offboard-loss failsafe acts).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

import numpy as np
from pymavlink.dialects.v20 import common as mav

from ..mavlink.link import LinkError
from . import mission as _d
from .autopilot_params import offboard_refusal
from .failsafe import Action, Decision, Limits, Snapshot, decide
from .restart_guard import boot_wall_time_s, flown_since_boot, mark_armed

log = logging.getLogger(__name__)

HANDBACK_HOLD_S = 0.2  # s of hold setpoints before a stopped pilot-mode session goes quiet in OFFBOARD
GIMBAL_STATUS_GRACE_S = 0.5  # s after taking the gimbal before GIMBAL_MANAGER_STATUS must show us
OURS_AFTER_TAKEOFF = ("AUTO.TAKEOFF", "AUTO.LOITER")  # modes a takeoff of ours goes through


def sequencer_for(d):
    return PilotSequencer(d) if d.start_mode == "pilot" else AutoSequencer(d)


class _Sequencer:
    def __init__(self, d) -> None:
        self.d, self.cfg = d, d.cfg
        self.gimbal_taken_t: float | None = None
        self.home_w_m: np.ndarray | None = None
        self._rates_for_reboots = 0  # telemetry.reboots when the telemetry rates were last asked for

    # ------------------------------------------------------------------ connect and configure
    async def connect(self):
        d, cfg = self.d, self.cfg
        d.set_phase("connecting")
        ap = await d.abortable(d.link.wait_autopilot(cfg.mavlink.connect_timeout_s))
        d.mark("autopilot", system_id=ap.system_id, component_id=ap.component_id, mode=ap.mode, armed=ap.armed)
        d.notifier.notify("READY=1")
        d.set_phase("configuring")
        await self.request_telemetry_rates()
        await d.read_params()
        await self.discover_gimbal()
        await d.wait_for(lambda: d.telemetry.vehicle_state() is not None, d.mission.state_timeout_s,
                         "vehicle state (LOCAL_POSITION_NED + ATTITUDE_QUATERNION + GIMBAL_DEVICE_ATTITUDE_STATUS)")
        return d.link.autopilot

    async def request_telemetry_rates(self) -> None:
        """SET_MESSAGE_INTERVAL for the telemetry the companion flies on (``LinkError`` if the state messages
        are refused; the others are logged). Asked at connect and again after an autopilot reboot, which
        brings back the autopilot's default rates (PX4's: HEARTBEAT 1 Hz, so a mode change would be seen
        up to 1 s late)."""
        d = self.d
        self._rates_for_reboots = d.telemetry.reboots
        rate = self.cfg.runtime.control_rate_hz
        rates = [
            (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, rate, True),
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate, True),
            (mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, min(rate, 50.0), False),
            (mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS, 5.0, False),
            (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, False),
            (mav.MAVLINK_MSG_ID_HEARTBEAT, _d.HEARTBEAT_RATE_HZ, False),
        ]
        if self.cfg.runtime.vision_estimator == "vio":  # the visual-inertial estimator's IMU
            rates.append((mav.MAVLINK_MSG_ID_HIGHRES_IMU, self.cfg.mavlink.imu_rate_hz, True))
        for msg_id, hz, needed in rates:
            try:
                await d.link.set_message_interval(msg_id, hz)
            except LinkError as exc:
                if needed:
                    raise
                d.mark("telemetry_rate_refused", message=str(exc))

    async def after_reboot(self) -> None:
        """Once the autopilot is back after a reboot the companion has not handled yet: ask for its telemetry
        rates again (once per reboot; never raises)."""
        d = self.d
        if d.telemetry.reboots == self._rates_for_reboots or d.link.autopilot_age_s() > 1.0:
            return
        try:
            await self.request_telemetry_rates()
            d.mark("telemetry_rates_restored", reboots=d.telemetry.reboots)
        except LinkError as exc:
            d.mark("telemetry_rates_not_restored", message=str(exc))

    async def discover_gimbal(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE GIMBAL_MANAGER_INFORMATION; a clear error when no manager answers."""
        d = self.d
        sub = d.link.subscribe(["GIMBAL_MANAGER_INFORMATION"], maxsize=4)  # before asking: it may beat the ACK
        try:
            await d.link.command(mav.MAV_CMD_REQUEST_MESSAGE, [mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION])
            info = await sub.get(1.5)
        except LinkError as exc:
            raise _d.DaemonError(f"no gimbal manager on the autopilot (GIMBAL_MANAGER_INFORMATION: {exc})") from None
        finally:
            sub.close()
        d.mark("gimbal_manager", device_id=int(info.gimbal_device_id), cap_flags=int(info.cap_flags))

    # ------------------------------------------------------------------ gimbal ownership
    async def take_gimbal(self) -> None:
        d, m = self.d, self.cfg.mavlink
        await d.link.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                             [m.system_id, m.component_id, -1, -1, math.nan, math.nan, m.gimbal_device_id])
        d.streamer.gimbal_owned = True
        self.gimbal_taken_t = d.clock()
        d.mark("gimbal_control")

    def watch_gimbal(self) -> None:
        """Stop commanding the gimbal (and say why) once GIMBAL_MANAGER_STATUS shows another controller."""
        d, m, t = self.d, self.cfg.mavlink, self.d.telemetry
        if not d.streamer.gimbal_owned or self.gimbal_taken_t is None:
            return
        if t.gimbal_status_t < self.gimbal_taken_t + GIMBAL_STATUS_GRACE_S or t.gimbal_primary is None:
            return
        if t.gimbal_primary != (m.system_id, m.component_id):
            d.streamer.gimbal_owned = False
            d.counters.gimbal_lost += 1
            d.mark("gimbal_lost", primary_sysid=t.gimbal_primary[0], primary_compid=t.gimbal_primary[1])
            log.warning("gimbal taken by %s/%s: no more gimbal setpoints", *t.gimbal_primary)

    async def release_gimbal(self) -> None:
        """Give the gimbal back (DO_GIMBAL_MANAGER_CONFIGURE -3: remove control if we have it); never raises."""
        d, m = self.d, self.cfg.mavlink
        if self.gimbal_taken_t is None:
            return
        owned, d.streamer.gimbal_owned, self.gimbal_taken_t = d.streamer.gimbal_owned, False, None
        if not owned or not d.link.autopilot.known or d.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s:
            return
        try:
            await d.link.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                                 [-3, -3, -1, -1, math.nan, math.nan, m.gimbal_device_id], retries=1)
            d.mark("gimbal_released")
        except LinkError as exc:
            d.mark("gimbal_release_failed", message=str(exc))

    # ------------------------------------------------------------------ tracking
    def snapshot(self, nav_invalid_for_s: float) -> Snapshot:
        d = self.d
        st = d.telemetry.vehicle_state()
        home = d.telemetry.home_w_m if d.telemetry.home_w_m is not None else self.home_w_m
        dist = height = None
        if st is not None and home is not None:
            dist = float(np.linalg.norm(st.pos_w_m[:2] - home[:2]))
            height = float(st.pos_w_m[2] - home[2])
        status = d.control.last_status
        obj = status.get("object") or {}
        sup = status.get("supervisor") or {}
        return Snapshot(
            heartbeat_age_s=d.link.autopilot_age_s(), mode=d.link.autopilot.mode, state_age_s=d.telemetry.age_s(),
            setpoint_age_s=d.clock() - d.streamer.encoded_t,
            consecutive_pipeline_errors=d.control.consecutive_errors,
            consecutive_solver_failures=int(sup.get("consecutive_failures", 0) or 0),
            nav_invalid_for_s=nav_invalid_for_s, horizontal_from_home_m=dist, height_above_home_m=height,
            object_lost=bool(obj.get("seen") and obj.get("lost")),
        )  # fmt: skip

    async def track(self, duration_s: float | None) -> Decision | None:
        """Track in OFFBOARD (the streamer in ``track``) until the policy acts (its decision) or the
        duration ends (None). The first check waits one setpoint-stall bound for the first output."""
        d = self.d
        lim = Limits.from_config(self.cfg)
        t_start = d.clock()
        d.streamer.encoded_t = max(d.streamer.encoded_t, t_start)  # the stall bound runs from the handover
        nav_invalid_since: float | None = None
        while duration_s is None or d.clock() - t_start < duration_s:
            d.check_stop()
            self.watch_gimbal()
            now = d.clock()
            if d.control.last_status.get("mode") == "nav_invalid":
                nav_invalid_since = nav_invalid_since or now
            else:
                nav_invalid_since = None
            dec = decide(self.snapshot(0.0 if nav_invalid_since is None else now - nav_invalid_since), lim)
            if dec.action is not Action.CONTINUE:
                return dec
            await asyncio.sleep(1.0 / _d.MONITOR_HZ)
        d.mark("duration_reached")
        return None

    async def safe_end(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------- pilot
class PilotSequencer(_Sequencer):
    """The pilot hands the vehicle over (armed, in the air, OFFBOARD) and can take it back at any time."""

    async def run(self):
        d = self.d
        await self.connect()
        # after a failsafe or a refusal in OFFBOARD, or when the vehicle is already in OFFBOARD as this process
        # starts (someone else's stream, or ours before a restart): only a fresh selection by the pilot tracks
        wait_for_new_handover = d.link.autopilot.mode == "OFFBOARD"
        if wait_for_new_handover:
            d.mark("offboard_at_start", note="not ours: tracking waits for the pilot to select OFFBOARD again")
        handovers = 0
        while True:
            d.check_stop()
            await self.after_reboot()
            ap = d.link.autopilot
            if d.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s:
                if d.streamer.streaming:
                    d.stop_streaming()
                    d.set_phase("link_lost")
                await d.sleep(1.0 / _d.MONITOR_HZ)
                continue
            if not (ap.armed and d.telemetry.in_air):
                if d.phase != "waiting_for_flight":
                    d.stop_streaming()
                    d.set_phase("waiting_for_flight")
                await d.sleep(1.0 / _d.MONITOR_HZ)
                continue
            if d.streamer.state == "off":
                d.start_control()
                d.streamer.set_state("hold")
                d.set_phase("standby")
            if ap.mode != "OFFBOARD":
                wait_for_new_handover = False
                if d.phase != "standby":
                    d.set_phase("standby")
                await d.sleep(1.0 / _d.MONITOR_HZ)
                continue
            if wait_for_new_handover:
                await d.sleep(1.0 / _d.MONITOR_HZ)
                continue
            refusal = offboard_refusal(d.params, self.cfg.failsafe)
            if refusal is not None:
                d.mark("offboard_refused", reason=refusal)
                log.error("offboard refused: %s; holding until the pilot takes the vehicle", refusal)
                wait_for_new_handover = True
                continue
            handovers += 1
            await d.control.reset()
            try:
                await self.take_gimbal()
            except LinkError as exc:
                d.mark("gimbal_refused", message=str(exc))
            if d.link.autopilot.mode != "OFFBOARD":  # taken back while we prepared
                continue
            d.streamer.set_state("track")
            d.set_phase("offboard")
            dec = await self.track(None)
            if dec.action is Action.LINK_LOST:
                d.stop_streaming()
            elif d.streamer.state == "track":
                d.streamer.set_state("hold")
            # logged when decided and acted on (the gimbal's release may wait up to 1 s for an ACK)
            if dec.action is Action.PREEMPTED:
                d.mark("preempted", reason=dec.reason, handover=handovers)
            elif dec.action is Action.LINK_LOST:
                d.mark("link_lost", reason=dec.reason)
            else:
                d.mark("failsafe", reason=dec.reason, handover=handovers)
                log.warning("failsafe: %s; holding until the pilot takes the vehicle", dec.reason)
                d.set_phase("failsafe_hold")
                wait_for_new_handover = True
            await self.release_gimbal()

    async def safe_end(self) -> None:
        """Stop commanding: the autopilot holds on its own (or the pilot flies). Never a mode, never LAND.

        Stopped while tracking in OFFBOARD, it first streams holds at the current pose for ``HANDBACK_HOLD_S``,
        so that the setpoint PX4 keeps flying for ``COM_OF_LOSS_T`` is a position hold, not a tilted attitude."""
        d = self.d
        if d.streamer.state == "track" and d.link.autopilot.mode == "OFFBOARD" and (
                d.link.autopilot_age_s() <= self.cfg.failsafe.heartbeat_timeout_s):  # fmt: skip
            d.streamer.set_state("hold")
            await asyncio.sleep(HANDBACK_HOLD_S)
            d.mark("handback_hold", hold_setpoints=d.counters.hold_setpoints_sent)
        d.stop_streaming()


# ---------------------------------------------------------------------------------------------- auto
class AutoSequencer(_Sequencer):
    """The whole mission by itself: for the SITL and tests only."""

    def __init__(self, d) -> None:
        super().__init__(d)
        self.armed_by_us = False
        self.ours: set[str] = set()  # modes this sequence put the vehicle in

    def _expect(self, modes) -> None:
        mode = self.d.link.autopilot.mode
        if mode not in modes:
            raise _Preempted(f"the autopilot is in {mode}, not {' / '.join(sorted(modes))}: someone took the vehicle")

    async def run(self):
        try:
            return await self._run()
        except _Preempted as exc:
            self.d.stop_streaming()
            self.d.mark("preempted", reason=str(exc))
            return _d.MissionResult("preempted", str(exc))

    async def _run(self):
        d, cfg, ms = self.d, self.cfg, self.d.mission
        ap = await self.connect()
        refusal = self._arming_refusal(ap)
        if refusal is not None:
            d.mark("refused", reason=refusal)
            return _d.MissionResult("refused", refusal)

        d.set_phase("arming")
        d.check_stop()
        mark_armed(cfg.runtime.state_dir, ap.system_id, self._boot_wall_s())
        await d.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1], done=lambda: d.link.autopilot.armed)
        await d.wait_for(lambda: d.link.autopilot.armed, 3.0, "armed in HEARTBEAT")
        self.armed_by_us = True
        d.mark("armed")
        self.home_w_m = d.telemetry.vehicle_state().pos_w_m.copy()
        home_amsl = await self._home_amsl()

        d.set_phase("takeoff")
        mode_armed = d.link.autopilot.mode
        self._expect({mode_armed, *OURS_AFTER_TAKEOFF})
        alt = cfg.runtime.flight_altitude_m
        self.ours.update(OURS_AFTER_TAKEOFF)
        await d.link.command(mav.MAV_CMD_NAV_TAKEOFF, [math.nan] * 6 + [_d.takeoff_altitude_amsl_m(home_amsl, alt)],
                             done=lambda: d.link.autopilot.mode == "AUTO.TAKEOFF")  # fmt: skip

        def climbed() -> bool:
            self._expect({mode_armed, *OURS_AFTER_TAKEOFF})
            st = d.telemetry.vehicle_state()
            return st is not None and st.pos_w_m[2] - self.home_w_m[2] >= alt - 0.1

        await d.wait_for(climbed, ms.takeoff_timeout_s, f"takeoff to {alt:g} m")
        d.mark("takeoff_complete")

        d.set_phase("offboard_entry")
        d.start_control()
        d.streamer.set_state("hold")
        await d.wait_for(lambda: self._expect(OURS_AFTER_TAKEOFF) or (
            d.streamer.first_send is not None and d.clock() - d.streamer.first_send >= ms.preflight_stream_s),
            ms.preflight_stream_s + 2.0, "the pre-offboard stream")  # fmt: skip
        refusal = offboard_refusal(d.params, cfg.failsafe)  # (re-read after a reboot: checked again here)
        if refusal is None and cfg.runtime.state_source == "vision":  # flown on vision: not before it is there
            try:
                await d.wait_for(lambda: self._expect(OURS_AFTER_TAKEOFF) or d.control.vision_ready(
                    cfg.failsafe.state_timeout_s), ms.vision_ready_s, "a visual estimate")  # fmt: skip
            except _d.DaemonError:
                refusal = (f"no visual estimate to fly on {ms.vision_ready_s:g} s after the take-off "
                           "(runtime.state_source: vision): the camera, perception or the VO")  # fmt: skip
        if refusal is not None:
            d.mark("offboard_refused", reason=refusal)
            await self._land({*OURS_AFTER_TAKEOFF})
            return _d.MissionResult("refused", refusal)
        self._expect(OURS_AFTER_TAKEOFF)
        self.ours.add("OFFBOARD")
        await d.link.set_mode_px4("OFFBOARD", done=lambda: d.link.autopilot.mode == "OFFBOARD")
        await d.wait_for(lambda: d.link.autopilot.mode == "OFFBOARD", ms.offboard_confirm_s, "OFFBOARD in HEARTBEAT")
        await d.control.reset()
        await self.take_gimbal()
        d.streamer.set_state("track")
        d.set_phase("offboard")

        dec = await self.track(ms.duration_s)
        if dec is None:
            await self._land({"OFFBOARD"})
            return _d.MissionResult("completed")
        if dec.action is Action.PREEMPTED:
            d.stop_streaming()
            d.mark("preempted", reason=dec.reason)
            return _d.MissionResult("preempted", dec.reason)
        await self._failsafe(dec)
        return _d.MissionResult("failsafe", dec.reason)

    def _boot_wall_s(self) -> float:
        boot_ms = self.d.telemetry.boot_ms
        return boot_wall_time_s(time.time(), 0 if boot_ms is None else boot_ms)

    def _arming_refusal(self, ap) -> str | None:
        d, cfg = self.d, self.cfg
        if ap.armed:
            return "the vehicle is already armed: slot-companion does not take over a flying vehicle"
        if d.telemetry.in_air:
            return "the vehicle reports it is in the air: slot-companion does not take over a flying vehicle"
        if flown_since_boot(cfg.runtime.state_dir, ap.system_id, self._boot_wall_s()):
            return ("the vehicle has flown since the autopilot booted (armed by slot-companion before): "
                    "check it, then reboot the autopilot to fly again in auto mode")  # fmt: skip
        return offboard_refusal(d.params, cfg.failsafe)

    async def _home_amsl(self) -> float | None:
        """Home altitude AMSL (m) from HOME_POSITION (requested after arming, which sets home), for the
        takeoff altitude; None if unknown."""
        d = self.d
        d.telemetry.home_amsl_m = None
        with contextlib.suppress(LinkError, _d.DaemonError):
            await d.link.command(mav.MAV_CMD_REQUEST_MESSAGE, [mav.MAVLINK_MSG_ID_HOME_POSITION])
            await d.wait_for(lambda: d.telemetry.home_amsl_m is not None, 1.5, "HOME_POSITION")
            return d.telemetry.home_amsl_m
        d.mark("home_unknown", note="takeoff to the autopilot's MIS_TAKEOFF_ALT")
        return None

    async def _failsafe(self, dec: Decision) -> None:
        d = self.d
        d.mark("failsafe", reason=dec.reason)
        log.warning("failsafe: %s", dec.reason)
        d.stop_streaming()
        await self.release_gimbal()
        if dec.action is Action.LINK_LOST:
            d.mark("link_lost", note="nothing commanded: the autopilot's offboard-loss failsafe acts")
            return
        if dec.action is Action.HOLD:
            try:
                self._expect({"OFFBOARD"})
                self.ours.add("AUTO.LOITER")
                await d.link.set_mode_px4("AUTO", "LOITER", done=lambda: d.link.autopilot.mode == "AUTO.LOITER")
                await d.wait_for(lambda: d.link.autopilot.mode == "AUTO.LOITER", 3.0, "AUTO.LOITER in HEARTBEAT")
                d.mark("hold")
                await d.sleep(_d.FAILSAFE_HOLD_S)
            except (LinkError, _d.DaemonError, _Preempted) as exc:
                d.mark("hold_refused", message=str(exc))
            expected = {"AUTO.LOITER"}
        else:
            expected = {"OFFBOARD"}
        if d.link.autopilot.mode not in expected:
            d.mark("failsafe_handed_over", mode=d.link.autopilot.mode)
            return  # someone else took over: leave it to them
        try:
            await self._land(expected)
        except (LinkError, _d.DaemonError, _Preempted) as exc:  # the autopilot runs its own failsafes from here
            d.mark("land_failed", message=str(exc))
            log.error("failsafe landing failed: %s", exc)

    async def _land(self, expected) -> None:
        d = self.d
        self._expect(expected)
        d.set_phase("landing")
        self.ours.add("AUTO.LAND")
        # (resent for up to LAND_RETRIES + 1 ACK timeouts: a landing is not given up after 2 s of a flooded link; the
        # autopilot's own failsafes act if it never gets through)
        await d.link.command(mav.MAV_CMD_NAV_LAND, retries=LAND_RETRIES,
                             done=lambda: d.link.autopilot.mode == "AUTO.LAND")  # fmt: skip
        await d.wait_for(lambda: d.link.autopilot.mode == "AUTO.LAND", 3.0, "AUTO.LAND in HEARTBEAT",
                         stoppable=False)  # fmt: skip
        d.stop_streaming()
        await d.wait_for(lambda: d.telemetry.on_ground or not d.link.autopilot.armed,
                         d.mission.land_timeout_s, "touchdown", stoppable=False)  # fmt: skip
        d.mark("landed")
        await self._disarm()

    async def _disarm(self) -> None:
        d = self.d
        if d.link.autopilot.armed:
            with contextlib.suppress(LinkError, _d.DaemonError):  # PX4 may have auto-disarmed meanwhile
                await d.wait_for(lambda: not d.link.autopilot.armed, 3.0, "auto-disarm", stoppable=False)
            if d.link.autopilot.armed:
                await d.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0], done=lambda: not d.link.autopilot.armed)
                await d.wait_for(lambda: not d.link.autopilot.armed, 3.0, "disarmed in HEARTBEAT",
                                 stoppable=False)  # fmt: skip
        d.mark("disarmed")
        d.set_phase("done")

    async def safe_end(self) -> None:
        """After a stop or an error: land if flying in a mode of ours, disarm if we armed it and it is on the
        ground; leave a vehicle someone else took alone; never raises."""
        d = self.d
        d.stop_streaming()
        ap = d.link.autopilot
        if not self.armed_by_us or not ap.known or d.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s:
            return
        if not ap.armed:
            return
        try:
            if d.telemetry.on_ground and ap.mode != "AUTO.TAKEOFF":
                await d.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0], done=lambda: not d.link.autopilot.armed)
                d.mark("disarmed")
            elif ap.mode == "AUTO.LAND":
                await d.wait_for(lambda: not d.link.autopilot.armed, d.mission.land_timeout_s, "touchdown",
                                 stoppable=False)  # fmt: skip
                d.mark("landed")
            elif ap.mode in self.ours:
                await self._land(self.ours)
            else:
                d.mark("safe_end_handed_over", mode=ap.mode)
        except (LinkError, _d.DaemonError, _Preempted) as exc:
            d.mark("safe_end_failed", message=str(exc))
            log.error("could not land / disarm: %s", exc)


#: times LAND is resent (0.5 s apart) before the landing counts as failed: 5 s in all (under the fuzz flight's
#: 10 000 packets/s on a 2-3x slower machine, 4 tries in 2 s all went unanswered and the mission ended in error)
LAND_RETRIES = 9


class _Preempted(Exception):
    """The vehicle is not in the mode the auto sequence expects: someone else has it."""
