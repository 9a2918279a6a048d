"""Control scheduling: the camera intake and the control loop that runs ``Pipeline.step`` in one worker thread.

- Perception at the camera rate, in its own process, off the control path (:mod:`.perception_worker`):
  the camera -> detector, VO, feature map with the newest vehicle state -> an immutable
  :class:`~.perception_stage.PerceptionSnapshot` stamped with the frame time (SITL frames carry the
  simulator's clock and are mapped through TIMESYNC like telemetry; other sources use our clock). The
  control cycle takes the snapshots that arrived since the last cycle; it never waits for a frame.
- Control at ``runtime.control_rate_hz``: each tick plans for ``t_plan`` = now + ``runtime.solve_time_s``
  (when its output reaches the wire): it hands the newest vehicle state, predicted forward by its age plus
  the solve time (:func:`~.telemetry.predict_state`), and the frame that arrived since the last cycle to
  ``pipeline.step`` in the worker (``loop.run_in_executor``; never two solves at
  once). A tick that finds the worker busy waits for it up to the next tick's time: the next cycle starts the
  moment a late one ends and the ticks are re-phased to that instant (``rephased_cycles``), so a late cycle
  costs its lateness, not the rest of a period; a cycle still running at the next tick's time skips the tick
  (``skipped_cycles``). A cycle longer than its period is a missed deadline (``missed_deadlines``). Each cycle's
  record (inputs, state age and prediction, setpoint, status, time) goes to the flight log from the worker.
  The output is offered to the streamer; with ``runtime.state_source: vision`` each new VO estimate goes to
  the autopilot as ODOMETRY + VISION_POSITION_ESTIMATE.
- The view planner in its own slot: after a control cycle, in the same worker, when the time left before
  the next tick exceeds ``view_planner.time_budget_s`` (:meth:`ControlLoop._schedule_view_slot`).
- With ``runtime.vision_estimator: vio``: each HIGHRES_IMU (at ``mavlink.imu_rate_hz``) on the frames' clock into the
  perception process's IMU ring (:meth:`ControlLoop.imu`); the shared vehicle state carries its own time on
  that clock, so that a perception process behind its camera starts the VO / VIO from the state at its time.
- Priority and cores (:mod:`.cpu_scheduling`): with ``runtime.control_cpus``, the event loop's thread and the
  control worker run on those CPUs and the perception process on the others (a refusal is logged,
  ``control_cpus_refused``). Pinned, with ``runtime.control_priority`` > 0, the event loop's thread (telemetry,
  the control ticks, the setpoint stream) runs under SCHED_FIFO where the OS permits it (a refusal is logged,
  ``control_priority_refused``); the control worker keeps normal scheduling.
- Overload (:mod:`.overload`): each tick that finds the worker busy or wakes more than half a period late
  is late; too many late ticks in a window and the loop sheds work in a defined way (the view planner at
  1 / ``runtime.overload.view_rate_divisor`` of its rate, OT-MPC on every ``ot_mpc_divisor``-th cycle,
  perception on every ``frame_stride``-th frame unless the vehicle flies on vision)
  until the window is quiet again. Both transitions are flight-log events (``overload``,
  ``overload_cleared``) and counted; the control cycle and the setpoint stream keep their rate.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
import traceback
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from ..mavlink import convert
from ..mavlink.vision_messages import vo_messages
from .cpu_scheduling import control_thread_init, pin, raise_to_realtime, restore, split_cpus, unpin
from .flight_log import jsonable
from .overload import OverloadChange, OverloadMonitor
from .perception_worker import PerceptionProcess
from .pipeline import CycleInputs, CycleOutputs
from .telemetry import autopilot_time_to_local, predict_state
from .wake import WakeTimer

log = logging.getLogger(__name__)

PERCEPTION_RESTART_S = 1.0  # s before a perception process that died is started again
VIEW_SLOT_MARGIN_S = 0.001  # s of slack kept beyond the view planner's budget before the next control tick


class ControlLoop:
    def __init__(self, cfg, pipeline, link, telemetry, streamer, counters, clock: Callable[[], float], t0: float,
                 flight_log=None, camera_url: str | None = None, frame_clock: str = "local",
                 mark: Callable[..., None] | None = None) -> None:  # fmt: skip
        if frame_clock not in ("local", "autopilot"):
            raise ValueError(f"frame_clock must be 'local' or 'autopilot', got {frame_clock!r}")
        self.cfg, self.pipeline, self.link, self.telemetry = cfg, pipeline, link, telemetry
        self.streamer, self.counters, self.clock, self.t0 = streamer, counters, clock, t0
        self.flight_log, self.camera_url, self.frame_clock = flight_log, camera_url, frame_clock
        split = split_cpus(cfg.runtime.control_cpus)  # (control CPUs, the others), None, or a refusal's text
        self.cpu_refusal = split if isinstance(split, str) else None
        self.control_cpus, self.other_cpus = split if isinstance(split, tuple) else (None, None)
        # real-time priority only on cores of their own (cpu_scheduling): unpinned, it starved perception
        self.priority = cfg.runtime.control_priority if self.control_cpus else 0
        self.priority_refusal = None
        if cfg.runtime.control_priority and not self.control_cpus:
            self.priority_refusal = ("not pinned (runtime.control_cpus): on perception's cores a FIFO event loop "
                                     "would starve it")
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pipeline", initializer=control_thread_init,
                                         initargs=(self.control_cpus,))  # fmt: skip
        self.solve: asyncio.Future | None = None
        self.solve_started_t = -math.inf  # when the running (or last) cycle was handed to the worker
        self.snapshots: deque = deque(maxlen=8)  # perception snapshots not yet taken by a cycle
        self.perception_worker: PerceptionProcess | None = None
        self.last_tick = -math.inf
        self.next_tick_t = math.inf  # when the control loop wakes next
        self.last_output_t = -math.inf  # when the last cycle without a pipeline error ended
        self.last_status: dict = {}
        self.consecutive_errors = 0
        self.cycle_index = 0
        self.generation = 0  # bumped by reset(): older cycles' outputs are stale
        self.vo_sent_t: float | None = None  # t_s of the last VO estimate sent to the autopilot
        self.vision_fix_t = -math.inf  # t_s (our clock) of the newest visual estimate tracked by vision (not lost)
        self.overload = OverloadMonitor.from_config(cfg)
        self.mark = mark or (lambda name, **fields: None)

    # ------------------------------------------------------------------ camera
    async def camera(self) -> None:
        """Run the perception process on ``camera_url`` and take its snapshots as they come (never blocking);
        a perception process that dies is started again after ``PERCEPTION_RESTART_S`` (counted)."""
        loop = asyncio.get_running_loop()
        while True:
            worker = PerceptionProcess(self.cfg, self.camera_url, cpus=self.other_cpus)
            worker.start()
            if self.overload.overloaded:
                worker.set_frame_stride(self._overload_frame_stride())
            gone = asyncio.Event()

            def readable(worker=worker, gone=gone) -> None:
                try:
                    while worker.poll():
                        self._on_perception(*worker.recv())
                except (EOFError, OSError):
                    loop.remove_reader(worker.fileno())
                    gone.set()

            self.perception_worker = worker
            loop.add_reader(worker.fileno(), readable)
            try:
                await gone.wait()
                log.error("the perception process ended (exit code %s); starting it again", worker.proc.exitcode)
                self.counters.perception_restarts += 1
            finally:
                with contextlib.suppress(ValueError, OSError):
                    loop.remove_reader(worker.fileno())
                self.perception_worker = None
                await loop.run_in_executor(None, worker.close)
            await asyncio.sleep(PERCEPTION_RESTART_S)

    def _on_frame_clock(self, t_local_s: float) -> float:
        """A time of ours on the frames' clock (the autopilot's for SITL frames, through TIMESYNC); NaN before
        TIMESYNC has answered."""
        if self.frame_clock == "local":
            return t_local_s
        off = self.link.clock_offset_s
        return math.nan if off is None else t_local_s + off

    async def imu(self) -> None:
        """``runtime.vision_estimator: vio``: each HIGHRES_IMU of the autopilot, on the frames' clock (the autopilot's
        own for SITL frames, ours through TIMESYNC for the others), into the perception process's IMU ring
        (never blocking); refused readings are counted (``imu_rejected``)."""
        sub = self.link.subscribe(("HIGHRES_IMU",), maxsize=1024)
        c = self.counters
        try:
            while True:
                msg = await sub.queue.get()
                try:
                    r = convert.highres_imu(msg)
                except convert.TelemetryRejected as exc:
                    c.imu_rejected += 1
                    if c.imu_rejected <= 3:
                        log.warning("IMU reading refused: %s", exc)
                    continue
                if self.frame_clock == "local":
                    r = r._replace(t_s=autopilot_time_to_local(self.link, r.t_s, self.clock(), max_early_s=1.0))
                if self.perception_worker is not None:
                    self.perception_worker.imu.push(r)
                    c.imu_forwarded += 1
        finally:
            sub.close()

    def _on_perception(self, kind: str, payload) -> None:
        """A message of the perception process, in the event loop: a snapshot (frame clock -> ours; the frame's
        own stamp stays in its info as ``t_camera_s``) or a camera problem (counted)."""
        c = self.counters
        if kind == "stalled":
            c.frame_stalls += 1
            return
        if kind == "shed":
            c.frames_shed += 1
            return
        if kind == "stale":  # not perceived: too far from the vehicle state (payload: frame - state time, signed)
            c.frames_stale += 1
            c.frames_state_old += str(payload).startswith("+")
            return
        if kind in ("corrupt", "closed"):
            c.frame_errors += 1
            if kind == "closed":
                (log.warning if self.link.autopilot.known else log.debug)("camera: %s", payload)
            return
        c.frames += 1
        if kind != "snapshot":
            return
        snap = payload
        if snap.info.get("stale_pose"):
            c.frames_stale += 1
        if self.frame_clock == "autopilot":
            now = self.clock()
            t = autopilot_time_to_local(self.link, snap.t_s, now, max_early_s=1.0)
            # the estimate keeps its own offset from the frame: a VIO started from a state newer than its first
            # frame is at the state's time (labelled with the frame's, it was predicted 0.3-0.5 s too far: up to
            # 0.46 m off in a take-off climb, flown on had it started in flight)
            vo = None if snap.vo is None else dataclasses.replace(snap.vo, t_s=min(now, t + snap.vo.t_s - snap.t_s))
            snap = dataclasses.replace(snap, t_s=t, vo=vo, info={**snap.info, "t_s": t, "t_camera_s": snap.t_s})
        c.perceive_ms.append(snap.process_s * 1e3)
        if snap.vo is not None and not snap.vo.lost and math.isfinite(snap.vo.t_s):
            self.vision_fix_t = max(self.vision_fix_t, snap.vo.t_s)
        if len(self.snapshots) == self.snapshots.maxlen:
            c.frames_skipped += 1
        self.snapshots.append(snap)

    def vision_ready(self, max_age_s: float) -> bool:
        """A visual estimate tracked by vision (not lost: neither coasting on the IMU nor reset) at most
        ``max_age_s`` old: what ``runtime.state_source: vision`` flies on exists."""
        return 0.0 <= self.clock() - self.vision_fix_t <= max_age_s

    # ------------------------------------------------------------------ control
    async def run(self) -> None:
        """The control ticks, on the event loop's thread, which runs at ``runtime.control_priority`` while this
        runs when the threads are pinned (:mod:`.cpu_scheduling`; the worker thread at normal scheduling)."""
        previous = raise_to_realtime(self.priority) if self.priority_refusal is None else self.priority_refusal
        if isinstance(previous, str):
            log.warning("control threads at normal priority: %s", previous)
            self.mark("control_priority_refused", message=previous)
        if self.cpu_refusal is not None:
            log.warning("control threads not pinned: %s", self.cpu_refusal)
            self.mark("control_cpus_refused", message=self.cpu_refusal)
        cpus_before = pin(self.control_cpus)
        try:
            await self._ticks()
        finally:
            unpin(cpus_before)
            restore(previous)

    def share_state(self):
        """The newest vehicle state (None before one is known) into the perception process's state ring, from which
        it perceives each frame with the state at the frame's time (``StateRing.at``): on every control tick and,
        while no control loop runs (before OFFBOARD, landing, the pilot flying), on each telemetry update."""
        state = self.telemetry.vehicle_state()
        if state is not None and self.perception_worker is not None:
            self.perception_worker.set_state(state.pos_w_m, state.q_wb, state.gimbal_angles_rad,
                                             state.vel_w_m_s, self._on_frame_clock(state.t_s),
                                             state.omega_b_rad_s, state.gimbal_rates_rad_s)  # fmt: skip
        return state

    async def _ticks(self) -> None:
        period = 1.0 / self.cfg.runtime.control_rate_hz
        loop = asyncio.get_running_loop()
        wake = WakeTimer(self.clock)  # woken at each tick's time by a timerfd (:mod:`.wake`)
        try:
            await self._tick_loop(period, loop, wake)
        finally:
            wake.close()

    async def _tick_loop(self, period: float, loop, wake: WakeTimer) -> None:
        next_t = self.clock()
        while True:
            now = self.clock()
            if len(self.counters.loop_lag_ms) < 500_000:
                self.counters.loop_lag_ms.append((now - next_t) * 1e3)  # scheduled vs actual wake-up
            self.last_tick = now
            busy = self.solve is not None and not self.solve.done()
            change = self.overload.tick(busy or now - next_t > 0.5 * period)
            if change is not None:
                self._on_overload(change)
            if self.overload.overloaded:
                self.counters.overloaded_ticks += 1
            state = self.share_state()  # every tick, also a busy one
            if busy:  # a late cycle: its successor starts the moment it ends, the ticks re-phased to that instant
                done, _ = await asyncio.wait({self.solve}, timeout=max(0.0, next_t + period - self.clock()))
                if done:
                    self.counters.rephased_cycles += 1
                    now = next_t = self.clock()
                    self.last_tick = now
                    busy = False
                    state = self.share_state()
                else:  # still running a period on: this tick is skipped
                    self.counters.skipped_cycles += 1
            if not busy:
                snaps = tuple(self.snapshots)
                self.snapshots.clear()
                t_plan = now + self.cfg.runtime.solve_time_s  # the instant this cycle's output reaches the wire
                ages = None
                if state is not None:
                    stamp = state.t_s
                    state = predict_state(state, t_plan - stamp)
                    ages = (now - stamp, state.t_s - stamp)  # measured age, prediction (s)
                inputs = CycleInputs(t_plan, state, perception=snaps)
                self.cycle_index += 1
                self.solve_started_t = now
                self.solve = loop.run_in_executor(self.worker, self._cycle, self.cycle_index, inputs, ages,
                                                  self.generation)  # fmt: skip
                self.solve.add_done_callback(self._on_cycle_done)
            next_t += period
            if next_t - self.clock() < -period:
                self.counters.control_slips += 1
                next_t = self.clock()
            self.next_tick_t = next_t
            await wake.until(next_t)

    def _on_overload(self, change: OverloadChange) -> None:
        """Shed (or restore) the work :mod:`.overload` names, and say so."""
        o, c = self.cfg.runtime.overload, self.counters
        c.overload_transitions += 1
        divisor, ot_div, stride = (o.view_rate_divisor, o.ot_mpc_divisor, self._overload_frame_stride()) \
            if change.overloaded else (1, 1, 1)  # fmt: skip
        if hasattr(self.pipeline, "set_view_rate_hz"):
            self.pipeline.set_view_rate_hz(self.cfg.runtime.view_planner_rate_hz / divisor)
        if hasattr(self.pipeline, "set_ot_mpc_every"):
            self.pipeline.set_ot_mpc_every(ot_div)
        if self.perception_worker is not None:
            self.perception_worker.set_frame_stride(stride)
        name = "overload" if change.overloaded else "overload_cleared"
        self.mark(name, late_fraction=round(change.late_fraction, 3), view_planner_rate_hz=round(
            self.cfg.runtime.view_planner_rate_hz / divisor, 3), ot_mpc_every=ot_div, frame_stride=stride)  # fmt: skip
        if change.overloaded:
            log.warning("overloaded: %.0f %% of the control ticks late in %.1f s; view planner and perception slowed",
                        100.0 * change.late_fraction, o.window_s)  # fmt: skip

    def _overload_frame_stride(self) -> int:
        """Frames perceived under overload: every ``frame_stride``-th, unless the vehicle flies on vision
        (``runtime.state_source: vision``): then perception is its navigation and keeps every frame (a 10 s
        VIO flight on a 2-3x slower machine, perceiving every 2nd frame, ended in the failsafe, nav invalid)."""
        return 1 if self.cfg.runtime.state_source == "vision" else self.cfg.runtime.overload.frame_stride

    def hung_s(self) -> float:
        """s the cycle in the worker has been running (0 when none runs)."""
        if self.solve is None or self.solve.done():
            return 0.0
        return self.clock() - self.solve_started_t

    async def reset(self) -> None:
        """Forget the planners' warm starts and the last output: a new handover starts from scratch. Runs
        in the worker after any solve in progress; outputs of cycles started before it are dropped."""
        self.generation += 1
        self.last_status = {}
        self.consecutive_errors = 0
        if hasattr(self.pipeline, "reset"):
            await asyncio.wrap_future(self.worker.submit(self.pipeline.reset))

    def _cycle(self, index: int, inputs: CycleInputs, ages: tuple[float, float] | None, generation: int = 0):
        """In the worker thread: one pipeline step, then its flight-log record."""
        t0 = time.perf_counter()
        out: CycleOutputs | None = None
        error = tb = None
        try:
            out = self.pipeline.step(inputs)
        except Exception as exc:  # a pipeline bug must not take the service down
            error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            tb = traceback.format_exc()
        vision = self._vision_messages(inputs) if out is not None else ()
        cycle_s = time.perf_counter() - t0
        if self.flight_log is not None:
            rec = {"i": index, "t_s": inputs.t_s - self.t0, "cycle_ms": cycle_s * 1e3,
                   "inputs": _summary(inputs, self.t0, ages)}  # fmt: skip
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
        return index, out, error, cycle_s, vision, generation

    def _vision_messages(self, inputs: CycleInputs) -> tuple:
        """With ``runtime.state_source: vision``: ODOMETRY + VISION_POSITION_ESTIMATE of a VO estimate
        not forwarded before, as PX4's external-vision input expects (nothing while VO is lost).
        Stamped with our clock in us; PX4 maps it to its own through TIMESYNC."""
        if self.cfg.runtime.state_source != "vision" or inputs.vehicle is None:
            return ()
        vo = getattr(self.pipeline, "vo_estimate", None)
        if vo is None or vo.t_s == self.vo_sent_t:
            return ()
        self.vo_sent_t = vo.t_s
        try:
            return vo_messages(vo, int(vo.t_s * 1e6), inputs.vehicle.gimbal_angles_rad, self.cfg.gimbal.axes)
        except ValueError:  # a non-finite estimate is never fed to the EKF
            self.counters.vision_rejected += 1
            return ()

    def _on_cycle_done(self, fut: asyncio.Future) -> None:
        if fut.cancelled():
            return
        c = self.counters
        try:
            index, out, error, cycle_s, vision, generation = fut.result()
        except Exception as exc:  # e.g. the log's disk is full
            c.pipeline_errors += 1
            self.consecutive_errors += 1
            log.error("control cycle failed: %s", exc)
            return
        c.cycles += 1
        c.solve_ms.append(cycle_s * 1e3)
        if len(c.solve_ms) > 200_000:
            del c.solve_ms[:100_000]
        if cycle_s > 1.0 / self.cfg.runtime.control_rate_hz:
            c.missed_deadlines += 1
        if error is not None:
            c.pipeline_errors += 1
            self.consecutive_errors += 1
            if c.pipeline_errors <= 3:
                log.error("pipeline step failed: %s", error)
            return
        if generation != self.generation:
            return  # planned before a reset: never on the wire
        self.consecutive_errors = 0
        self.last_output_t = self.clock()
        self.last_status = out.status or {}
        for msg in vision:  # sent from the event loop's thread, like every other message
            self.link.send(msg)
            c.vision_sent += 1
        if out.setpoint is None:
            return
        why = self.streamer.offer(index, out.setpoint, out.ahead)
        if why is not None and c.rejected_setpoints <= 3:
            log.warning("setpoint refused: %s", why)
        self._schedule_view_slot()

    def _schedule_view_slot(self) -> None:
        """The view planner's own slot: right after a control cycle, in the same worker, when the time left
        before the next tick exceeds its budget (else at a later cycle), so that it never delays a cycle."""
        if not getattr(self.pipeline, "view_request_pending", False):
            return
        if self.next_tick_t - self.clock() < self.cfg.view_planner.time_budget_s + VIEW_SLOT_MARGIN_S:
            self.counters.view_slots_deferred += 1
            return
        self.worker.submit(self._plan_views)

    def _plan_views(self) -> None:
        t0 = time.perf_counter()
        try:
            if self.pipeline.plan_views():
                self.counters.view_ms.append((time.perf_counter() - t0) * 1e3)
        except Exception as exc:  # a planner bug must not take the service down: the views stay shifted
            self.counters.pipeline_errors += 1
            log.error("view planner failed: %s", exc)

    def close(self) -> None:
        self.worker.shutdown(wait=False, cancel_futures=True)


def _summary(inputs: CycleInputs, t0: float, ages: tuple[float, float] | None) -> dict:
    """A compact, JSON-able summary of one cycle's inputs (times relative to the daemon's start): the state
    as predicted, its measured age at the cycle (s) and how far it was predicted (s)."""
    v = inputs.vehicle
    newest = inputs.perception[-1] if inputs.perception else None
    out: dict = {"frame_t_s": None if newest is None else newest.t_s - t0,
                 "frame_age_s": None if newest is None else inputs.t_s - newest.t_s}  # fmt: skip
    if v is not None:
        out["state"] = {"t_s": v.t_s - t0, "pos_w_m": v.pos_w_m, "vel_w_m_s": v.vel_w_m_s, "q_wb": v.q_wb,
                        "gimbal_rad": v.gimbal_angles_rad}  # fmt: skip
        if ages is not None:
            out["state_age_s"], out["state_predicted_s"] = ages
    return jsonable(out)
