"""The companion daemon: one flight session's parts wired together on one asyncio event loop.

Parts, each in its own module: :mod:`.telemetry` (vehicle state and time mapping), :mod:`.scheduler`
(camera intake and the control loop), :mod:`.streamer` (tracking or hold setpoints on the wire),
:mod:`.sequencer` (what happens when: the ``pilot`` and ``auto`` start modes), :mod:`.failsafe` (the
pure policy), :mod:`.hover_thrust` and :mod:`.autopilot_params` (the thrust map and the autopilot's
limits). :mod:`.service` wires a daemon to a link, a camera, a flight log and systemd.

Tasks: telemetry (the link's fan-out -> :class:`~.telemetry.Telemetry`, the hover-thrust estimator),
camera, control (while the vehicle is in the air), setpoints, the autopilot watch (re-reads the
parameters after a reboot) and the systemd watchdog. WATCHDOG=1 goes out only while the control loop
is not needed or has produced a fresh output within ``WATCHDOG_STALE_S``, and no cycle has been in the
worker for longer than that: a hung solver lets it fire, even after the failsafe stopped the loop.

Frames: world ENU / body FLU everywhere here; NED/FRD only inside ``mavlink``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..mavlink.link import LinkError
from ..timing import timing_summary
from .autopilot_params import AutopilotParams, hover_seed, read_params
from .flight_log import FlightLog
from .hover_thrust import HoverThrustEstimator
from .mission import MONITOR_HZ, WATCHDOG_STALE_S, DaemonError, Mission, MissionResult, Stopped
from .scheduler import ControlLoop
from .sequencer import sequencer_for
from .streamer import SetpointStreamer
from .telemetry import TELEMETRY, Telemetry

log = logging.getLogger(__name__)

#: s, period of the live status line (``on_status``)
STATUS_PERIOD_S = 0.5


@dataclass
class Counters:
    cycles: int = 0
    skipped_cycles: int = 0  # control ticks that found the previous solve still running
    rephased_cycles: int = 0  # cycles started the moment a late one ended (the control ticks re-phased to it)
    missed_deadlines: int = 0  # cycles that took longer than one control period
    pipeline_errors: int = 0
    rejected_setpoints: int = 0
    setpoints_sent: int = 0  # tracking and hold setpoints
    setpoints_resent: int = 0  # tracking sends of a setpoint already sent (its solve was late)
    hold_setpoints_sent: int = 0
    preemptions: int = 0  # tracking stopped by the streamer because the autopilot left OFFBOARD
    stale_holds: int = 0  # holds sent in track because the newest planner output was too old
    stale_state_holds: int = 0  # holds sent in track because the vehicle state was older than MAX_PREDICT_S
    frames: int = 0
    frames_skipped: int = 0  # frames replaced by a newer one before a cycle took them
    frames_shed: int = 0  # frames not perceived while overloaded (runtime.overload.frame_stride)
    frames_stale: int = 0  # frames too far from the vehicle state for the object (perception_worker.stale_frame)
    frames_state_old: int = 0  # of those, frames newer than the state (no fresh state shared), not the reverse
    imu_forwarded: int = 0  # HIGHRES_IMU readings given to the perception process (vision_estimator: vio)
    imu_rejected: int = 0  # HIGHRES_IMU readings refused (not finite, beyond a sensor's range)
    frame_stalls: int = 0
    frame_errors: int = 0
    perception_restarts: int = 0  # perception processes that died and were started again
    control_slips: int = 0  # control ticks more than a period late (loop starved)
    vision_sent: int = 0  # ODOMETRY / VISION_POSITION_ESTIMATE messages (state_source: vision)
    vision_rejected: int = 0  # VO estimates not forwarded because they were not finite
    gimbal_lost: int = 0  # another controller took the gimbal
    max_setpoint_gap_s: float = 0.0
    solve_ms: list = field(default_factory=list, repr=False)  # control cycle durations
    gap_ms: list = field(default_factory=list, repr=False)  # intervals between setpoint sends while streaming
    loop_lag_ms: list = field(default_factory=list, repr=False)  # control tick: actual - scheduled wake-up
    perceive_ms: list = field(default_factory=list, repr=False)  # perception work per frame
    view_ms: list = field(default_factory=list, repr=False)  # view-planner slots
    view_slots_deferred: int = 0  # view plans put off to a later cycle (not enough time before the next tick)
    overload_transitions: int = 0  # entries into and exits from overload (runtime.overload)
    overloaded_ticks: int = 0  # control ticks while overloaded

    _SERIES = {"solve_ms": "cycle_ms", "gap_ms": "setpoint_interval_ms", "loop_lag_ms": "loop_lag_ms",
               "perceive_ms": "perception_ms", "view_ms": "view_planner_ms"}  # fmt: skip

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in self._SERIES}
        for attr, name in self._SERIES.items():
            samples = getattr(self, attr)
            if samples:
                d[name] = timing_summary(np.asarray(samples) / 1e3)
        if self.solve_ms:
            d["on_time_share"] = round(1.0 - self.missed_deadlines / max(self.cycles, 1), 4)
        return d


class SystemdNotifier:
    """sd_notify(3) through the ``sdnotify`` library; a no-op outside systemd (no NOTIFY_SOCKET)."""

    def __init__(self, env: dict | None = None) -> None:
        import os

        import sdnotify

        env = os.environ if env is None else env
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        ok = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        self.watchdog_period_s = int(usec) * 1e-6 / 2.0 if ok else None
        self._sd = None
        if env.get("NOTIFY_SOCKET"):
            saved = os.environ.get("NOTIFY_SOCKET")
            os.environ["NOTIFY_SOCKET"] = env["NOTIFY_SOCKET"]  # sdnotify reads the address from os.environ
            try:
                self._sd = sdnotify.SystemdNotifier()
            finally:
                if saved is None:
                    os.environ.pop("NOTIFY_SOCKET", None)
                else:
                    os.environ["NOTIFY_SOCKET"] = saved
            if self._sd.socket is None:
                self._sd = None  # no such socket: behave as outside systemd
            else:
                self._sd.socket.setblocking(False)  # never stall the event loop; a full queue drops it

    @property
    def enabled(self) -> bool:
        return self._sd is not None

    def notify(self, text: str) -> bool:
        if self._sd is None:
            return False
        try:
            self._sd.socket.sendall(text.encode())  # (sdnotify's notify() would hide a failure)
            return True
        except (OSError, AttributeError):
            return False

    def close(self) -> None:
        if self._sd is not None and self._sd.socket is not None:
            self._sd.socket.close()
        self._sd = None


class CompanionDaemon:
    """One session of the companion. ``await run()`` -> :class:`MissionResult`."""

    def __init__(
        self,
        config,
        pipeline,
        link,
        *,
        camera_url: str | None = None,
        frame_clock: str = "local",
        flight_log: FlightLog | None = None,
        mission: Mission | None = None,
        notifier: SystemdNotifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        start_mode: str | None = None,
        on_status: Callable[[str], None] | None = None,
    ) -> None:
        """``on_status``: called with :meth:`status_line` every ``STATUS_PERIOD_S`` (a terminal's live line)."""
        self.cfg, self.pipeline, self.link = config, pipeline, link
        self.on_status = on_status
        self.start_mode = start_mode or config.runtime.start_mode
        if self.start_mode not in ("pilot", "auto"):
            raise ValueError(f"start_mode must be 'pilot' or 'auto', got {self.start_mode!r}")
        self.camera_url = camera_url
        self.flight_log, self.mission = flight_log, mission or Mission()
        self.notifier = notifier or SystemdNotifier({})
        self.clock = clock
        self.t0 = clock()
        self.telemetry = Telemetry(config.gimbal.axes, link, clock)
        self.counters = Counters()
        self.params = AutopilotParams()
        self.hover = HoverThrustEstimator(config.vehicle.hover_thrust, config.hover_thrust, config.vehicle.gravity_m_s2)
        self.streamer = SetpointStreamer(config, link, self.telemetry, self.counters, clock, self.t0, self.hover)
        self.control = ControlLoop(config, pipeline, link, self.telemetry, self.streamer, self.counters, clock,
                                   self.t0, flight_log, camera_url, frame_clock, mark=self.mark)  # fmt: skip
        self.timings: dict[str, float] = {}
        self.phase = "init"
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._control_task: asyncio.Task | None = None
        self._tasks: list[asyncio.Task] = []
        self._reboots_seen = 0

    # ------------------------------------------------------------------ helpers for the sequencer
    def now(self) -> float:
        return self.clock() - self.t0

    def mark(self, name: str, **fields) -> None:
        t = self.now()
        self.timings.setdefault(name, round(t, 3))
        log.info("%s %s", name, fields or "")
        if self.flight_log is not None:
            self.flight_log.event(t, name, **fields)

    def set_phase(self, phase: str) -> None:
        self.phase = phase
        self.mark(f"phase_{phase}")
        self.notifier.notify(f"STATUS={phase}")

    def request_stop(self, reason: str = "stop requested") -> None:
        """End the session (SIGINT, SIGTERM): see the sequencer for what each start mode does then."""
        self._stop_reason = reason
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def check_stop(self) -> None:
        if self._stop.is_set():
            raise Stopped(self._stop_reason)

    async def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str, stoppable: bool = True) -> None:
        deadline = self.clock() + timeout_s
        while not cond():
            if stoppable:
                self.check_stop()
            if self.clock() > deadline:
                raise DaemonError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(1.0 / MONITOR_HZ)

    async def sleep(self, s: float) -> None:
        """Sleep, but wake (and raise Stopped) on request_stop."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), s)
        self.check_stop()

    async def abortable(self, coro):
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
            raise Stopped(self._stop_reason)
        return task.result()

    def start_control(self) -> None:
        if self._control_task is None or self._control_task.done():
            self._control_task = asyncio.create_task(self.control.run(), name="control")

    def stop_control(self) -> None:
        if self._control_task is not None:
            self._control_task.cancel()
            self._control_task = None

    @property
    def control_running(self) -> bool:
        return self._control_task is not None and not self._control_task.done()

    def stop_streaming(self) -> None:
        """No more setpoints and no more cycles: the autopilot flies on its own now."""
        self.streamer.set_state("off")
        self.stop_control()

    async def read_params(self) -> None:
        """The autopilot's parameters -> the thrust-map seed and the offboard limits (logged)."""
        self.params = await read_params(self.link)
        seed = hover_seed(self.params, self.cfg.vehicle.hover_thrust)
        self.hover.reseed(seed)
        self.mark("autopilot_params", **self.params.as_dict(), hover_seed=seed)

    # ------------------------------------------------------------------ tasks
    async def _telemetry_task(self) -> None:
        sub = self.link.subscribe(TELEMETRY, maxsize=512)
        try:
            while True:
                msg = await sub.queue.get()
                self.telemetry.on_message(msg)
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED" and self.telemetry.pos is not None:
                    self._update_hover()
                    if not self.control_running:  # the control ticks share it while they run
                        self.control.share_state()
                elif kind == "HEARTBEAT" and self.streamer.state == "track" and self.link.autopilot.mode != "OFFBOARD":
                    self.streamer.send_once()  # the mode left OFFBOARD: a hold now, not at the next send
        finally:
            sub.close()

    def _update_hover(self) -> None:
        t = self.telemetry
        t_s, _, p, v = t.pos
        prev = self.hover.last_sample_t_s  # the thrust flown since the previous sample, not the last one sent
        flown = None if prev is None else self.streamer.flown_thrust.mean(prev, t_s)
        tz = None if flown is None else t.vertical_thrust(flown)
        height = None if t.home_w_m is None else float(p[2] - t.home_w_m[2])
        self.hover.update(t_s, float(v[2]), tz, height, t.in_air)

    async def _autopilot_watch_task(self) -> None:
        """Re-read the parameters after an autopilot reboot (time_boot_ms going back, or a heartbeat gap)."""
        gap = False
        while True:
            await asyncio.sleep(0.5)
            if not self.link.autopilot.known:
                continue
            lost = self.link.autopilot_age_s() > self.cfg.failsafe.heartbeat_timeout_s
            rebooted = self.telemetry.reboots != self._reboots_seen
            if lost:
                gap = True
                continue
            if rebooted or gap:
                self._reboots_seen, gap = self.telemetry.reboots, False
                self.mark("autopilot_reconnected", reboot=rebooted)
                with contextlib.suppress(LinkError):
                    await self.read_params()

    async def _watchdog_task(self) -> None:
        period = self.notifier.watchdog_period_s
        if period is None:
            return
        while True:
            fresh = not self.control_running or self.clock() - self.control.last_output_t < WATCHDOG_STALE_S
            if fresh and self.control.hung_s() < WATCHDOG_STALE_S:  # a solve that never returns starves it for good
                self.notifier.notify("WATCHDOG=1")
            await asyncio.sleep(period)

    def status_line(self) -> str:
        """One line: phase, time (s), distance to the object (m, the plan's), object in view, the last
        cycle time (ms), the share of cycles over the control period so far, and OVERLOADED while shedding."""
        st = self.control.last_status or {}
        ot = st.get("ot_mpc") or {}
        obj = st.get("object") or {}
        c = self.counters
        d = ot.get("distance_m")
        since = obj.get("time_since_update_s")
        seen = "-" if not obj.get("seen") else ("yes" if since is not None and since < 0.5 else "no")
        cyc = f"{c.solve_ms[-1]:4.1f}" if c.solve_ms else "  - "
        late = f"{100.0 * c.missed_deadlines / c.cycles:3.0f} %" if c.cycles else "  - "
        dist = f"{d:4.2f}" if d is not None else "  - "
        return (f"{self.phase:<14s} t {self.now():6.1f} s  distance {dist} m  object in view {seen:<3s}  "
                f"cycle {cyc} ms  late {late}" + ("  OVERLOADED" if self.control.overload.overloaded else ""))

    async def _status_task(self) -> None:
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            try:
                self.on_status(self.status_line())
            except (OSError, ValueError):  # a closed terminal must not end the session
                self.on_status = None
                return

    # ------------------------------------------------------------------ the session
    async def run(self) -> MissionResult:
        """Run the session; never raises for link, autopilot or pipeline trouble (see the result)."""
        self._tasks = [asyncio.create_task(self._telemetry_task(), name="telemetry"),
                       asyncio.create_task(self._watchdog_task(), name="watchdog"),
                       asyncio.create_task(self._autopilot_watch_task(), name="autopilot-watch"),
                       asyncio.create_task(self.streamer.run(), name="setpoints")]  # fmt: skip
        if self.camera_url:
            self._tasks.append(asyncio.create_task(self.control.camera(), name="camera"))
            if self.cfg.runtime.vision_estimator == "vio":
                self._tasks.append(asyncio.create_task(self.control.imu(), name="imu"))
        if self.on_status is not None:
            self._tasks.append(asyncio.create_task(self._status_task(), name="status"))
        seq = sequencer_for(self)
        result = MissionResult("error")
        try:
            result = await seq.run()
        except Stopped as exc:
            result = MissionResult("stopped", str(exc) or "stop requested")
            await seq.safe_end()
        except (DaemonError, LinkError) as exc:
            result = MissionResult("error", str(exc))
            log.error("session: %s", exc)
            await seq.safe_end()
        except Exception as exc:  # a bug: still leave the vehicle safe, and say what happened
            result = MissionResult("error", f"internal error: {type(exc).__name__}: {exc}")
            log.exception("session failed")
            await seq.safe_end()
        finally:
            self.stop_streaming()
            await seq.release_gimbal()
            for t in self._tasks:
                t.cancel()
            for t in self._tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            if self.control.solve is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(asyncio.shield(self.control.solve), 2.0)
            self.control.close()
            result.timings = dict(self.timings)
            result.counters = self.counters.as_dict()
            result.counters["setpoint_rate_hz"] = self.streamer.rate_hz
            result.counters["link"] = self.link.stats.as_dict()
            result.counters["telemetry_rejected"] = self.telemetry.rejected
            result.counters["hover_thrust"] = {"seed": self.hover.seed, "estimate": round(self.hover.h, 5),
                                               "std": round(self.hover.std, 5), "updates": self.hover.updates}
            if self.flight_log is not None:
                self.flight_log.summary({"t_s": self.now(), "status": result.status, "reason": result.reason,
                                         "start_mode": self.start_mode, "timings": result.timings,
                                         "counters": result.counters})  # fmt: skip
            self.notifier.notify(f"STATUS=session {result.status} {result.reason}".strip())
        return result
