"""The asyncio companion service: MAVLink link + telemetry + camera -> ``Pipeline.step`` -> setpoint stream.

Tasks (one event loop; the pipeline runs in ONE worker thread, never two solves at once):

- telemetry: the link's fan-out -> the latest :class:`VehicleState` pieces (``mavlink.convert``), each
  stamped on our monotonic clock (the autopilot's time_boot mapped through TIMESYNC; arrival time
  until TIMESYNC has answered).
- camera: ``FrameSource.read`` in its own thread -> the latest frame (SITL frames carry the
  simulator's clock and are mapped like telemetry; other sources already use our monotonic clock).
- control at ``runtime.control_rate_hz``: each tick hands the newest state and the frame that arrived
  since the last cycle to ``pipeline.step`` in the worker (``loop.run_in_executor``). A tick that finds
  the worker still busy is skipped (``skipped_cycles``); a cycle that took longer than its period is a
  missed deadline (``missed_deadlines``). The cycle (inputs summary, setpoint, status, solve time) is
  written to the flight log from the worker thread.
- setpoints at ``mavlink.setpoint_rate_hz``, independent of the solves: the last valid setpoint as
  SET_ATTITUDE_TARGET (type_mask 7 or 128) + GIMBAL_MANAGER_SET_PITCHYAW, resent while a solve is late.
  A setpoint that ``mavlink.convert`` refuses (non-finite, out of bounds) is never sent; the previous
  one stays (``rejected_setpoints``).
- mission (:meth:`CompanionDaemon.run`): wait for the autopilot -> telemetry rates -> gimbal control
  (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) -> arm -> takeoff to ``runtime.flight_altitude_m`` -> stream
  setpoints >= ``preflight_stream_s`` -> OFFBOARD (confirmed in HEARTBEAT) -> track for the duration ->
  land -> disarm.
- failsafes (``failsafe`` group), checked at ``MONITOR_HZ`` while in OFFBOARD: autopilot heartbeat lost
  (stop streaming; PX4's COM_OBL_RC_ACT takes over), vehicle state stale or navigation invalid, no
  fresh setpoint (pipeline stalled), ``max_consecutive_solver_failures`` failed solves or pipeline
  errors in a row, outside the geofence or below ``min_altitude_m`` -> hold (AUTO.LOITER), stop
  streaming, hold ``FAILSAFE_HOLD_S``, then land unless someone else took over. The object lost
  (``object_lost_action: land``) -> land. A mode change by someone else (pilot, ground station, PX4's
  own failsafe) ends the mission without fighting it.
- stop (SIGINT/SIGTERM via :meth:`request_stop`): land if flying, disarm if armed on the ground.
- systemd (optional): READY=1 once connected, WATCHDOG=1 every WATCHDOG_USEC / 2 while the event loop
  runs (and, once the control loop has started, while it ticks), STATUS=phase.

Frames: world ENU / body FLU everywhere here; NED/FRD only inside ``mavlink.convert``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import socket
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

from ..mavlink import convert
from ..mavlink.link import LinkError, MavlinkLink
from ..mavlink.vision_messages import vo_messages
from ..perception.frames import Frame, FrameCorrupt, FrameSourceClosed, FrameStalled
from ..timing import timing_summary
from .flight_log import FlightLog, jsonable
from .pipeline import CycleInputs, CycleOutputs, VehicleState

log = logging.getLogger(__name__)

MONITOR_HZ = 20.0  # Hz, failsafe checks and mission polling
FAILSAFE_HOLD_S = 5.0  # s in hold after a failsafe before landing (if nobody took over)
GIL_SWITCH_S = 0.001  # s, Python's thread switch interval while serving (default 0.005)
TELEMETRY = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "GIMBAL_DEVICE_ATTITUDE_STATUS", "EXTENDED_SYS_STATE",
             "HOME_POSITION", "STATUSTEXT")  # fmt: skip
LANDED_ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND


class DaemonError(RuntimeError):
    """The mission could not go on (what failed is in the message)."""


class _Stopped(Exception):
    """request_stop() was called."""


@dataclass
class Mission:
    """What the daemon flies. ``duration_s``: time in OFFBOARD (s), None = until stopped."""

    duration_s: float | None = 30.0
    preflight_stream_s: float = 1.0  # s of setpoints before asking for OFFBOARD (PX4 wants proof of life)
    offboard_confirm_s: float = 3.0  # s for OFFBOARD to show in HEARTBEAT
    takeoff_timeout_s: float = 30.0
    land_timeout_s: float = 60.0
    state_timeout_s: float = 5.0  # s for the first vehicle state after connecting


@dataclass
class MissionResult:
    status: str  # completed | failsafe | stopped | preempted | error
    reason: str = ""
    timings: dict = field(default_factory=dict)  # event -> s since the daemon started
    counters: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "completed"


# ------------------------------------------------------------------------------------------ telemetry
def autopilot_time_to_local(link: MavlinkLink, t_autopilot_s: float, arrival_s: float, max_early_s: float) -> float:
    """An autopilot-clock stamp (s) on our clock through TIMESYNC, never later than ``arrival_s`` (the sync has
    sub-ms errors); ``arrival_s`` itself before the sync has answered or when the mapped time is implausible
    (``max_early_s`` or more before arrival)."""
    t = link.to_local_time(t_autopilot_s)
    if t is None or not arrival_s - max_early_s < t:
        return arrival_s
    return min(t, arrival_s)


class Telemetry:
    """Latest vehicle state assembled from telemetry. Times on the daemon's clock."""

    def __init__(self, axes: tuple[str, ...], link: MavlinkLink, clock: Callable[[], float]) -> None:
        self.axes, self.link, self.clock = axes, link, clock
        self.pos = self.att = None  # (t_s, arrival_s, values...)
        self.gimbal: tuple[np.ndarray, np.ndarray] = (np.zeros(len(axes)), np.zeros(len(axes)))
        self.gimbal_seen = False
        self.landed_state = mav.MAV_LANDED_STATE_UNDEFINED
        self.home_amsl_m: float | None = None
        self.rejected = 0
        self.status_texts: list[str] = []

    def _stamp(self, time_boot_ms: int, arrival: float) -> float:
        return autopilot_time_to_local(self.link, time_boot_ms * 1e-3, arrival, max_early_s=0.5)

    def on_message(self, msg) -> None:
        now = self.clock()
        ap = self.link.autopilot
        if ap.known and msg.get_srcSystem() != ap.system_id:
            return
        name = msg.get_type()
        try:
            if name == "LOCAL_POSITION_NED":
                p, v = convert.local_position_ned(msg)
                self.pos = (self._stamp(msg.time_boot_ms, now), now, p, v)
            elif name == "ATTITUDE_QUATERNION":
                q, w = convert.attitude_quaternion(msg)
                self.att = (self._stamp(msg.time_boot_ms, now), now, q, w)
            elif name == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                q_wb = self.att[2] if self.att is not None else None
                self.gimbal = convert.gimbal_device_attitude(msg, self.axes, q_wb)
                self.gimbal_seen = True
            elif name == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
            elif name == "HOME_POSITION":
                self.home_amsl_m = msg.altitude * 1e-3
            elif name == "STATUSTEXT":
                text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
                self.status_texts.append(text.split("\x00", 1)[0])
                del self.status_texts[:-20]
        except (convert.TelemetryRejected, ValueError):
            self.rejected += 1

    def vehicle_state(self) -> VehicleState | None:
        if self.pos is None or self.att is None:
            return None
        g, gr = self.gimbal
        return VehicleState(min(self.pos[0], self.att[0]), self.pos[2], self.pos[3], self.att[2], self.att[3], g, gr)

    def age_s(self) -> float:
        """s since the older of position and attitude arrived (inf before both)."""
        if self.pos is None or self.att is None:
            return math.inf
        return self.clock() - min(self.pos[1], self.att[1])


# ------------------------------------------------------------------------------------------ systemd
class SystemdNotifier:
    """sd_notify(3) over the NOTIFY_SOCKET datagram socket, written by hand; a no-op outside systemd."""

    def __init__(self, env: dict | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + addr[1:]) if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ok = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        self.watchdog_period_s = int(usec) * 1e-6 / 2.0 if ok else None
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)  # never stall the event loop; a full queue drops the message

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, text: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(text.encode(), self.address)
            return True
        except OSError:
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


# ------------------------------------------------------------------------------------------ the daemon
@dataclass
class Counters:
    cycles: int = 0
    skipped_cycles: int = 0  # control ticks that found the previous solve still running
    missed_deadlines: int = 0  # cycles that took longer than one control period
    pipeline_errors: int = 0
    rejected_setpoints: int = 0
    setpoints_sent: int = 0
    setpoints_resent: int = 0  # sends of a setpoint already sent (its solve was late)
    frames: int = 0
    frames_skipped: int = 0  # frames replaced by a newer one before a cycle took them
    frame_stalls: int = 0
    frame_errors: int = 0
    control_slips: int = 0  # control ticks more than a period late (loop starved)
    vision_sent: int = 0  # ODOMETRY / VISION_POSITION_ESTIMATE messages (state_source: vision)
    vision_rejected: int = 0  # VO estimates not forwarded because they were not finite
    max_setpoint_gap_s: float = 0.0
    solve_ms: list = field(default_factory=list, repr=False)
    gap_ms: list = field(default_factory=list, repr=False)  # intervals between setpoint sends while streaming

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("solve_ms", "gap_ms")}
        for name, samples in (("cycle_ms", self.solve_ms), ("setpoint_interval_ms", self.gap_ms)):
            if samples:
                d[name] = timing_summary(np.asarray(samples) / 1e3)
        return d


class CompanionDaemon:
    """One mission (or service run) of the companion. ``await run()`` -> :class:`MissionResult`."""

    def __init__(
        self,
        config,
        pipeline,
        link: MavlinkLink,
        *,
        frame_source=None,
        frame_clock: str = "local",
        flight_log: FlightLog | None = None,
        mission: Mission | None = None,
        notifier: SystemdNotifier | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if frame_clock not in ("local", "autopilot"):
            raise ValueError(f"frame_clock must be 'local' or 'autopilot', got {frame_clock!r}")
        self.cfg, self.pipeline, self.link = config, pipeline, link
        self.frame_source, self.frame_clock = frame_source, frame_clock
        self.flight_log, self.mission = flight_log, mission or Mission()
        self.notifier = notifier or SystemdNotifier({})
        self.clock = clock
        self.t0 = clock()
        self.telemetry = Telemetry(config.gimbal.axes, link, clock)
        self.counters = Counters()
        self.timings: dict[str, float] = {}
        self.phase = "init"
        self.streaming = False
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pipeline")
        self._solve: asyncio.Future | None = None
        self._control: asyncio.Task | None = None
        self._frame: Frame | None = None
        self._encoded: tuple[int, convert.AttitudeTarget, convert.GimbalPitchYaw] | None = None  # (cycle, ...)
        self._encoded_t: float = -math.inf  # when the last valid setpoint was made
        self._sent_cycle = -1
        self._last_send: float | None = None
        self._first_send: float | None = None
        self._stream_s = 0.0  # s spent streaming (sum of send intervals)
        self._stream_sends = 0
        self._last_tick = -math.inf
        self._last_status: dict = {}
        self._consecutive_errors = 0
        self._nav_invalid_since: float | None = None
        self._home_w_m: np.ndarray | None = None
        self._cycle_index = 0
        self._vo_sent_t: float | None = None  # t_s of the last VO estimate sent to the autopilot

    # ------------------------------------------------------------------ helpers
    def now(self) -> float:
        return self.clock() - self.t0

    def _mark(self, name: str, **fields) -> None:
        t = self.now()
        self.timings.setdefault(name, round(t, 3))
        log.info("%s %s", name, fields or "")
        if self.flight_log is not None:
            self.flight_log.event(t, name, **fields)

    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        self._mark(f"phase_{phase}")
        self.notifier.notify(f"STATUS={phase}")

    def request_stop(self, reason: str = "stop requested") -> None:
        """Land / disarm and end the mission (SIGINT, SIGTERM)."""
        self._stop_reason = reason
        self._stop.set()

    def _check_stop(self) -> None:
        if self._stop.is_set():
            raise _Stopped(self._stop_reason)

    async def _wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str, stoppable: bool = True) -> None:
        deadline = self.clock() + timeout_s
        while not cond():
            if stoppable:
                self._check_stop()
            if self.clock() > deadline:
                raise DaemonError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(1.0 / MONITOR_HZ)

    async def _sleep(self, s: float) -> None:
        """Sleep, but wake (and raise _Stopped) on request_stop."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._stop.wait(), s)
        self._check_stop()

    # ------------------------------------------------------------------ tasks
    async def _telemetry_task(self) -> None:
        sub = self.link.subscribe(TELEMETRY, maxsize=512)
        try:
            while True:
                msg = await sub.queue.get()
                self.telemetry.on_message(msg)
        finally:
            sub.close()

    async def _camera_task(self) -> None:
        loop = asyncio.get_running_loop()
        reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="camera")
        timeout = self.cfg.perception.frame_timeout_s
        try:
            while True:
                try:
                    frame = await loop.run_in_executor(reader, self.frame_source.read, timeout)
                except FrameStalled:
                    self.counters.frame_stalls += 1
                    continue
                except FrameCorrupt:
                    self.counters.frame_errors += 1
                    continue
                except FrameSourceClosed as exc:
                    self.counters.frame_errors += 1
                    (log.warning if self.link.autopilot.known else log.debug)("camera: %s", exc)
                    await asyncio.sleep(1.0)
                    continue
                if self.frame_clock == "autopilot":
                    t = autopilot_time_to_local(self.link, frame.t_s, self.clock(), max_early_s=1.0)
                    frame = dataclasses.replace(frame, t_s=t)
                self.counters.frames += 1
                if self._frame is not None:
                    self.counters.frames_skipped += 1
                self._frame = frame
        finally:
            reader.shutdown(wait=False, cancel_futures=True)

    async def _control_task(self) -> None:
        period = 1.0 / self.cfg.runtime.control_rate_hz
        loop = asyncio.get_running_loop()
        next_t = self.clock()
        while True:
            now = self.clock()
            self._last_tick = now
            if self._solve is not None and not self._solve.done():
                self.counters.skipped_cycles += 1
            else:
                frame, self._frame = self._frame, None
                inputs = CycleInputs(now, self.telemetry.vehicle_state(), frame)
                self._cycle_index += 1
                self._solve = loop.run_in_executor(self._worker, self._cycle, self._cycle_index, inputs)
                self._solve.add_done_callback(self._on_cycle_done)
            next_t += period
            delay = next_t - self.clock()
            if delay < -period:
                self.counters.control_slips += 1
                next_t = self.clock()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _cycle(self, index: int, inputs: CycleInputs):
        """In the worker thread: one pipeline step, then its flight-log record."""
        t0 = time.perf_counter()
        out: CycleOutputs | None = None
        error = None
        try:
            out = self.pipeline.step(inputs)
        except Exception as exc:  # a pipeline bug must not take the service down
            error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            tb = traceback.format_exc()
        vision = self._vision_messages(inputs) if out is not None else ()
        cycle_s = time.perf_counter() - t0
        if self.flight_log is not None:
            rec = {"i": index, "t_s": inputs.t_s - self.t0, "cycle_ms": cycle_s * 1e3,
                   "inputs": _summary(inputs, self.t0)}  # fmt: skip
            if out is not None:
                rec["setpoint"] = out.setpoint.as_dict() if out.setpoint is not None else None
                rec["status"] = out.status
            else:
                rec["error"] = error
                rec["traceback"] = tb
            try:
                self.flight_log.cycle(rec)
            except (TypeError, ValueError) as exc:  # an unserialisable status must not lose the cycle
                self.flight_log.cycle({"i": index, "t_s": rec["t_s"], "log_error": str(exc)})
        return index, out, error, cycle_s, vision

    def _vision_messages(self, inputs: CycleInputs) -> tuple:
        """With ``runtime.state_source: vision``: ODOMETRY + VISION_POSITION_ESTIMATE of a VO estimate
        not forwarded before, as PX4's external-vision input expects (nothing while VO is lost).
        Stamped with our clock in us; PX4 maps it to its own through TIMESYNC."""
        if self.cfg.runtime.state_source != "vision" or inputs.vehicle is None:
            return ()
        vo = getattr(self.pipeline, "vo_estimate", None)
        if vo is None or vo.t_s == self._vo_sent_t:
            return ()
        self._vo_sent_t = vo.t_s
        try:
            return vo_messages(vo, int(vo.t_s * 1e6), inputs.vehicle.gimbal_angles_rad, self.cfg.gimbal.axes)
        except ValueError:  # a non-finite estimate is never fed to the EKF
            self.counters.vision_rejected += 1
            return ()

    def _on_cycle_done(self, fut: asyncio.Future) -> None:
        if fut.cancelled():
            return
        try:
            index, out, error, cycle_s, vision = fut.result()
        except Exception as exc:  # e.g. the log's disk is full
            self.counters.pipeline_errors += 1
            self._consecutive_errors += 1
            log.error("control cycle failed: %s", exc)
            return
        c = self.counters
        c.cycles += 1
        c.solve_ms.append(cycle_s * 1e3)
        if len(c.solve_ms) > 200_000:
            del c.solve_ms[:100_000]
        if cycle_s > 1.0 / self.cfg.runtime.control_rate_hz:
            c.missed_deadlines += 1
        if error is not None:
            c.pipeline_errors += 1
            self._consecutive_errors += 1
            if c.pipeline_errors <= 3:
                log.error("pipeline step failed: %s", error)
            return
        self._consecutive_errors = 0
        self._last_status = out.status or {}
        for msg in vision:  # sent from the event loop's thread, like every other message
            self.link.send(msg)
            c.vision_sent += 1
        sp = out.setpoint
        if sp is None:
            return
        rt, fs = self.cfg.runtime, self.cfg.failsafe
        try:
            att = convert.attitude_target(sp, rt.setpoint_type, fs.max_tilt_rad, self.cfg.sl_mpc.body_rate_max_rad_s)
            gim = convert.gimbal_pitchyaw(sp.gimbal_angles_rad, sp.gimbal_rates_rad_s, self.cfg.gimbal.joints)
        except convert.SetpointRejected as exc:
            c.rejected_setpoints += 1
            if c.rejected_setpoints <= 3:
                log.warning("setpoint refused: %s", exc)
            return
        self._encoded = (index, att, gim)
        self._encoded_t = self.clock()

    async def _setpoint_task(self) -> None:
        period = 1.0 / self.cfg.mavlink.setpoint_rate_hz
        next_t = self.clock()
        while True:
            if self.streaming and self._encoded is not None:
                self._send_setpoint()
            next_t += period
            delay = next_t - self.clock()
            if delay < -period:
                next_t = self.clock()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _send_setpoint(self) -> None:
        index, att, gim = self._encoded
        m = self.cfg.mavlink
        t_ms = int((self.clock() - self.t0) * 1e3) & 0xFFFFFFFF
        self.link.send(mav.MAVLink_set_attitude_target_message(
            t_ms, m.target_system, m.target_component, att.type_mask, att.q,
            att.body_roll_rate, att.body_pitch_rate, att.body_yaw_rate, att.thrust))  # fmt: skip
        self.link.send(mav.MAVLink_gimbal_manager_set_pitchyaw_message(
            m.target_system, m.target_component, gim.flags, m.gimbal_device_id,
            gim.pitch, gim.yaw, gim.pitch_rate, gim.yaw_rate))  # fmt: skip
        now = self.clock()
        c = self.counters
        c.setpoints_sent += 1
        if index == self._sent_cycle:
            c.setpoints_resent += 1
        self._sent_cycle = index
        if self._last_send is not None:
            gap = now - self._last_send
            c.max_setpoint_gap_s = max(c.max_setpoint_gap_s, gap)
            if len(c.gap_ms) < 500_000:
                c.gap_ms.append(gap * 1e3)
            self._stream_s += gap
            self._stream_sends += 1
        elif self._first_send is None:
            self._first_send = now
        self._last_send = now

    def _stop_streaming(self) -> None:
        """No more setpoints, and no more cycles (the autopilot flies on its own now)."""
        self.streaming = False
        self._last_send = None
        if self._control is not None:
            self._control.cancel()

    async def _watchdog_task(self) -> None:
        period = self.notifier.watchdog_period_s
        if period is None:
            return
        stale_s = max(1.0, 10.0 / self.cfg.runtime.control_rate_hz)
        while True:  # this task running proves the event loop lives; once flying, the control loop must tick too
            control_running = self._control is not None and not self._control.done()
            if not control_running or self.clock() - self._last_tick < stale_s:
                self.notifier.notify("WATCHDOG=1")
            await asyncio.sleep(period)

    # ------------------------------------------------------------------ mission
    @property
    def setpoint_rate_hz(self) -> float | None:
        """Mean send rate over the time spent streaming, or None before two sends."""
        return self._stream_sends / self._stream_s if self._stream_s > 0 else None

    async def run(self) -> MissionResult:
        """Fly the mission; never raises for link, autopilot or pipeline trouble (see the result)."""
        tasks = [asyncio.create_task(self._telemetry_task(), name="telemetry"),
                 asyncio.create_task(self._watchdog_task(), name="watchdog")]  # fmt: skip
        if self.frame_source is not None:
            tasks.append(asyncio.create_task(self._camera_task(), name="camera"))
        result = MissionResult("error")
        try:
            result = await self._mission(tasks)
        except _Stopped as exc:
            result = MissionResult("stopped", str(exc) or "stop requested")
            await self._safe_end()
        except (DaemonError, LinkError) as exc:
            result = MissionResult("error", str(exc))
            log.error("mission: %s", exc)
            await self._safe_end()
        except Exception as exc:  # a bug: still leave the vehicle safe, and say what happened
            result = MissionResult("error", f"internal error: {type(exc).__name__}: {exc}")
            log.exception("mission failed")
            await self._safe_end()
        finally:
            self._stop_streaming()
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            if self._solve is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(asyncio.shield(self._solve), 2.0)
            self._worker.shutdown(wait=False, cancel_futures=True)
            result.timings = dict(self.timings)
            result.counters = self.counters.as_dict()
            result.counters["setpoint_rate_hz"] = self.setpoint_rate_hz
            result.counters["link"] = self.link.stats.as_dict()
            result.counters["telemetry_rejected"] = self.telemetry.rejected
            if self.flight_log is not None:
                self.flight_log.summary({"t_s": self.now(), "status": result.status, "reason": result.reason,
                                         "timings": result.timings, "counters": result.counters})  # fmt: skip
            self.notifier.notify(f"STATUS=mission {result.status} {result.reason}".strip())
        return result

    async def _mission(self, tasks: list) -> MissionResult:
        cfg, ms = self.cfg, self.mission
        self._set_phase("connecting")
        ap = await self._abortable(self.link.wait_autopilot(cfg.mavlink.connect_timeout_s))
        self._mark("autopilot", system_id=ap.system_id, component_id=ap.component_id, mode=ap.mode)
        self.notifier.notify("READY=1")
        if ap.armed:
            raise DaemonError("the vehicle is already armed: slot-companion does not take over a flying vehicle")

        self._set_phase("configuring")
        rate = cfg.runtime.control_rate_hz
        for msg_id, hz, needed in (
            (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, rate, True),
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate, True),
            (mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, min(rate, 50.0), False),
            (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, False),
        ):
            try:
                await self.link.set_message_interval(msg_id, hz)
            except LinkError as exc:
                if needed:
                    raise
                self._mark("telemetry_rate_refused", message=str(exc))
        await self._wait_for(lambda: self.telemetry.age_s() < cfg.failsafe.state_timeout_s, ms.state_timeout_s,
                             "vehicle state (LOCAL_POSITION_NED + ATTITUDE_QUATERNION)")  # fmt: skip
        m = cfg.mavlink
        await self.link.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                                [m.system_id, m.component_id, -1, -1, math.nan, math.nan, m.gimbal_device_id])
        self._mark("gimbal_control")

        self._set_phase("arming")
        self._check_stop()
        await self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1])
        await self._wait_for(lambda: self.link.autopilot.armed, 3.0, "armed in HEARTBEAT")
        self._mark("armed")
        home = self.telemetry.vehicle_state()
        self._home_w_m = home.pos_w_m.copy()
        home_amsl = await self._home_amsl()

        self._set_phase("takeoff")
        alt = cfg.runtime.flight_altitude_m
        await self.link.command(mav.MAV_CMD_NAV_TAKEOFF, [math.nan] * 6 + [takeoff_altitude_amsl_m(home_amsl, alt)])

        def climbed() -> bool:
            st = self.telemetry.vehicle_state()
            return st is not None and st.pos_w_m[2] - self._home_w_m[2] >= alt - 0.1

        await self._wait_for(climbed, ms.takeoff_timeout_s, f"takeoff to {alt:g} m")
        self._mark("takeoff_complete")

        self._set_phase("offboard_entry")
        self._control = asyncio.create_task(self._control_task(), name="control")
        tasks.append(self._control)
        tasks.append(asyncio.create_task(self._setpoint_task(), name="setpoints"))
        await self._wait_for(lambda: self._encoded is not None, 5.0, "the first valid setpoint")
        self.streaming = True
        await self._wait_for(lambda: self._first_send is not None and self.clock() - self._first_send
                             >= ms.preflight_stream_s, ms.preflight_stream_s + 2.0, "the pre-offboard stream")
        await self.link.set_mode_px4("OFFBOARD")
        await self._wait_for(lambda: self.link.autopilot.mode == "OFFBOARD", ms.offboard_confirm_s,
                             "OFFBOARD in HEARTBEAT")  # fmt: skip
        self._set_phase("offboard")
        t_off = self.clock()

        reason = await self._fly(t_off)
        if reason is None:
            await self._land()
            return MissionResult("completed")
        kind, why = reason
        if kind == "preempted":
            self._stop_streaming()
            return MissionResult("preempted", why)
        await self._failsafe(why, land_now=(kind == "land"))
        return MissionResult("failsafe", why)

    async def _abortable(self, coro):
        """Await ``coro`` unless request_stop() comes first."""
        task = asyncio.ensure_future(coro)
        stop = asyncio.ensure_future(self._stop.wait())
        try:
            done, _ = await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if task not in done:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            raise _Stopped(self._stop_reason)
        return task.result()

    async def _home_amsl(self) -> float | None:
        """Home altitude AMSL (m) from HOME_POSITION (requested after arming, which sets home), for the
        takeoff altitude; None if unknown."""
        self.telemetry.home_amsl_m = None
        with contextlib.suppress(LinkError, DaemonError):
            await self.link.command(mav.MAV_CMD_REQUEST_MESSAGE, [mav.MAVLINK_MSG_ID_HOME_POSITION])
            await self._wait_for(lambda: self.telemetry.home_amsl_m is not None, 1.5, "HOME_POSITION")
            return self.telemetry.home_amsl_m
        self._mark("home_unknown", note="takeoff to the autopilot's MIS_TAKEOFF_ALT")
        return None

    async def _fly(self, t_off: float) -> tuple[str, str] | None:
        """Track in OFFBOARD for the duration; None when it ends normally, else (kind, reason)."""
        fs, ms = self.cfg.failsafe, self.mission
        ctrl_period = 1.0 / self.cfg.runtime.control_rate_hz
        while ms.duration_s is None or self.clock() - t_off < ms.duration_s:
            if self._stop.is_set():
                raise _Stopped(self._stop_reason)
            ap = self.link.autopilot
            now = self.clock()
            if self.link.autopilot_age_s() > fs.heartbeat_timeout_s:
                return "link", f"autopilot heartbeat lost for {self.link.autopilot_age_s():.1f} s"
            if ap.mode != "OFFBOARD":
                return "preempted", f"the autopilot left OFFBOARD for {ap.mode}"
            if self.telemetry.age_s() > fs.state_timeout_s:
                return "hold", f"vehicle state stale ({self.telemetry.age_s():.2f} s)"
            if now - self._encoded_t > max(fs.state_timeout_s, 5 * ctrl_period):
                return "hold", f"no fresh setpoint for {now - self._encoded_t:.2f} s (pipeline stalled)"
            if self._consecutive_errors >= fs.max_consecutive_solver_failures:
                return "hold", f"{self._consecutive_errors} pipeline errors in a row"
            status = self._last_status
            sup = status.get("supervisor") or {}
            if sup.get("consecutive_failures", 0) >= fs.max_consecutive_solver_failures:
                return "hold", f"{sup['consecutive_failures']} solver failures in a row"
            if status.get("mode") == "nav_invalid":
                self._nav_invalid_since = self._nav_invalid_since or now
                if now - self._nav_invalid_since > fs.state_timeout_s:
                    return "hold", "navigation state invalid (VO lost or stale)"
            else:
                self._nav_invalid_since = None
            st = self.telemetry.vehicle_state()
            if st is not None and self._home_w_m is not None:
                d = float(np.linalg.norm(st.pos_w_m[:2] - self._home_w_m[:2]))
                if d > fs.geofence_radius_m:
                    return "hold", f"outside the geofence ({d:.1f} m > {fs.geofence_radius_m} m from home)"
                h = float(st.pos_w_m[2] - self._home_w_m[2])
                if h < fs.min_altitude_m:
                    return "hold", f"below the minimum altitude ({h:.2f} m < {fs.min_altitude_m} m)"
            obj = status.get("object") or {}
            if obj.get("seen") and obj.get("lost") and fs.object_lost_action == "land":
                return "land", "object lost"  # ("hold": the pipeline holds and searches by itself)
            await asyncio.sleep(1.0 / MONITOR_HZ)
        self._mark("duration_reached")
        return None

    async def _failsafe(self, reason: str, land_now: bool) -> None:
        self._mark("failsafe", reason=reason)
        log.warning("failsafe: %s", reason)
        self._stop_streaming()
        if self.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s:
            try:  # probably unheard; PX4 runs COM_OBL_RC_ACT on its own
                await self.link.command(mav.MAV_CMD_NAV_LAND, retries=1)
            except LinkError as exc:
                self._mark("land_failed", message=str(exc))
            return
        if not land_now:
            try:
                await self.link.set_mode_px4("AUTO", "LOITER")
                await self._wait_for(lambda: self.link.autopilot.mode == "AUTO.LOITER", 3.0,
                                     "AUTO.LOITER in HEARTBEAT")  # fmt: skip
                self._mark("hold")
                await self._sleep(FAILSAFE_HOLD_S)
                if self.link.autopilot.mode != "AUTO.LOITER":
                    self._mark("failsafe_handed_over", mode=self.link.autopilot.mode)
                    return  # someone else took over during the hold: leave it to them
            except (LinkError, DaemonError) as exc:
                self._mark("hold_refused", message=str(exc))
        try:
            await self._land()
        except (LinkError, DaemonError) as exc:  # the autopilot runs its own failsafes from here
            self._mark("land_failed", message=str(exc))
            log.error("failsafe landing failed: %s", exc)

    async def _land(self) -> None:
        self._set_phase("landing")
        await self.link.command(mav.MAV_CMD_NAV_LAND)
        await self._wait_for(lambda: self.link.autopilot.mode == "AUTO.LAND", 3.0, "AUTO.LAND in HEARTBEAT",
                             stoppable=False)  # fmt: skip
        self._stop_streaming()
        await self._wait_for(lambda: self.telemetry.landed_state == LANDED_ON_GROUND or not self.link.autopilot.armed,
                             self.mission.land_timeout_s, "touchdown", stoppable=False)  # fmt: skip
        self._mark("landed")
        await self._disarm()

    async def _disarm(self) -> None:
        if self.link.autopilot.armed:
            with contextlib.suppress(LinkError):  # PX4 may have auto-disarmed meanwhile
                await self._wait_for(lambda: not self.link.autopilot.armed, 3.0, "auto-disarm", stoppable=False)
            if self.link.autopilot.armed:
                await self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0])
                await self._wait_for(lambda: not self.link.autopilot.armed, 3.0, "disarmed in HEARTBEAT",
                                     stoppable=False)  # fmt: skip
        self._mark("disarmed")
        self._set_phase("done")

    async def _safe_end(self) -> None:
        """After a stop or an error: land if flying, disarm if armed on the ground; never raises."""
        self._stop_streaming()
        ap = self.link.autopilot
        if not ap.known or self.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s or not ap.armed:
            return
        try:
            if self.telemetry.landed_state == LANDED_ON_GROUND and ap.mode != "AUTO.TAKEOFF":
                await self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0])
                self._mark("disarmed")
            elif ap.mode not in ("AUTO.LAND",):
                await self._land()
            else:
                await self._wait_for(lambda: not self.link.autopilot.armed, self.mission.land_timeout_s,
                                     "touchdown", stoppable=False)  # fmt: skip
                self._mark("landed")
        except (LinkError, DaemonError) as exc:
            self._mark("safe_end_failed", message=str(exc))
            log.error("could not land / disarm: %s", exc)


def takeoff_altitude_amsl_m(home_amsl_m: float | None, altitude_m: float) -> float:
    """MAV_CMD_NAV_TAKEOFF param 7: ``altitude_m`` above home (m AMSL); NaN (the autopilot's default) if home
    is unknown. A home at 0 m AMSL is a known home."""
    return math.nan if home_amsl_m is None else home_amsl_m + altitude_m


def _summary(inputs: CycleInputs, t0: float) -> dict:
    """A compact, JSON-able summary of one cycle's inputs (times relative to the daemon's start)."""
    v = inputs.vehicle
    out: dict = {"frame_t_s": None if inputs.frame is None else inputs.frame.t_s - t0}
    if v is not None:
        out["state"] = {"t_s": v.t_s - t0, "pos_w_m": v.pos_w_m, "vel_w_m_s": v.vel_w_m_s, "q_wb": v.q_wb,
                        "gimbal_rad": v.gimbal_angles_rad}  # fmt: skip
        out["state_age_s"] = inputs.t_s - v.t_s
    return jsonable(out)


# ------------------------------------------------------------------------------------------ the service
def frame_clock_for(camera_url: str) -> str:
    """SITL camera frames carry the simulator's (= the autopilot's) clock; other sources use ours."""
    return "autopilot" if camera_url.startswith("sitl") else "local"


async def serve(
    config,
    *,
    url: str | None = None,
    camera_url: str | None = None,
    mission: Mission | None = None,
    log_dir: str | None = None,
    seed: int = 0,
    install_signal_handlers: bool = True,
    pipeline=None,
) -> tuple[MissionResult, str | None]:
    """Connect (``mavlink.url`` unless ``url``), open the camera (``None`` / ``"none"`` = no camera), fly
    ``mission`` with the real pipeline (or ``pipeline``). Returns (result, flight-log path). Raises
    ``LinkError`` / ``ValueError`` for bad URLs before anything flies."""
    import signal
    import sys

    from ..perception.frames import Intrinsics
    from ..perception.sources import open_frame_source

    link = MavlinkLink.from_config(config.mavlink, url)  # bad URLs and keys fail here, before any work
    source = None
    if camera_url and camera_url != "none":
        source = open_frame_source(camera_url, Intrinsics.from_config(config.camera),
                                   timeout_s=config.perception.frame_timeout_s)  # fmt: skip
    if pipeline is None:
        from .pipeline import Pipeline

        pipeline = Pipeline(config, np.random.default_rng(seed))
    flight_log = FlightLog(log_dir or config.runtime.log_dir, config,
                           {"mavlink_url": link.url, "camera_url": camera_url, "mission": dataclasses.asdict(
                               mission or Mission())})  # fmt: skip
    notifier = SystemdNotifier()
    loop = asyncio.get_running_loop()
    switch_s = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)  # the event loop gets the GIL back from the solver thread sooner
    daemon = None
    try:
        await link.start()
        daemon = CompanionDaemon(
            config, pipeline, link, frame_source=source, frame_clock=frame_clock_for(camera_url or ""),
            flight_log=flight_log, mission=mission, notifier=notifier,
        )  # fmt: skip
        if install_signal_handlers:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, daemon.request_stop, f"signal {signal.Signals(sig).name}")
        result = await daemon.run()
    finally:
        if install_signal_handlers:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        sys.setswitchinterval(switch_s)
        notifier.notify("STOPPING=1")
        notifier.close()
        await link.close()
        if source is not None:
            source.close()
        flight_log.close()
    return result, str(flight_log.path)


def run_command(config, args) -> int:
    """``slot-companion run``: exit 0 completed or stopped, 1 failsafe / error, 2 bad input."""
    import sys

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not args.duration >= 0:
        print("error: --duration must be >= 0", file=sys.stderr)
        return 2
    mission = Mission(duration_s=args.duration or None)
    try:
        result, log_path = asyncio.run(serve(config, url=args.url, camera_url=args.camera, mission=mission,
                                             log_dir=args.log_dir, seed=args.seed))  # fmt: skip
    except (LinkError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"mission {result.status}{': ' + result.reason if result.reason else ''} (flight log {log_path})")
    return 0 if result.status in ("completed", "stopped") else 1
