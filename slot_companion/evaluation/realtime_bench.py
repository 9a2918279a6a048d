"""``slot-companion bench`` entries for real time: ``perception_split`` and ``daemon``.

``daemon``: the real daemon loop (telemetry, scheduler, the control worker, the perception process, the
setpoint streamer) flying the bundled SITL's ``ellipse`` for :data:`DAEMON_OFFBOARD_S` of OFFBOARD, exactly
as ``fly`` does. The SITL runs in its own process beside it (an in-process vehicle would share the
companion's interpreter lock and distort the timing measured; on a drone the autopilot has its own
computer). It reports issue 10's figures: the control cycle's distribution, the on-time share, the
control rate, re-sent setpoints, the setpoint interval and the event-loop lag.

``perception_split``: control-cycle times with perception beside it.

The question the daemon's design answers with it: run the perception stage (detector, VO, feature map) in a
thread of the control process, or in its own process? The control cycle (the real pipeline, 100 Hz, paced
like the daemon's) runs alone, then with perception at 30 Hz on rendered SITL frames in a thread, then in a
spawned process (the same frames). Reported per case: the control cycle's median / p99 / share over 10 ms,
and the perception time per frame.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time

import numpy as np

from ..config import Config
from ..geometry import gimbal_rotation, rot_to_quat
from ..perception.frames import Frame, Intrinsics
from ..runtime.perception_stage import PerceptionStage
from ..runtime.pipeline import CycleInputs, Pipeline, VehicleState
from ..timing import timing_summary
from .perception_bench import orbit_pose

FRAME_RATE_HZ = 30.0
CONTROL_CYCLES = 600
DAEMON_OFFBOARD_S = 15.0  # s of OFFBOARD the ``daemon`` entry flies (about 25 s of wall time)


def _frames(config: Config, n: int = 60) -> list:
    from sitl.scenario import load_scenario  # evaluation only

    sc = load_scenario("textured")
    cam = sc.make_camera(np.random.default_rng(0))
    cs = sc.camera
    intr = Intrinsics(cs.fx_px, cs.fy_px, cs.cx_px, cs.cy_px, cs.width_px, cs.height_px)
    out = []
    for k in range(n):
        t = k / FRAME_RATE_HZ
        p, R_w_b, tilt = orbit_pose(t)
        th = np.atleast_1d(tilt).astype(float)
        rgb, depth = cam.render(p, R_w_b @ gimbal_rotation(th, config.gimbal.axes), t)
        out.append((Frame(t, intr, rgb, depth), p, rot_to_quat(R_w_b), th))
    return out


def _perceive_loop(config: Config, frames: list, stop, times: list) -> None:
    stage = PerceptionStage(config)
    k, next_t = 0, time.perf_counter()
    while not stop.is_set():
        frame, p, q, th = frames[k % len(frames)]
        c0 = time.perf_counter()
        stage.process(frame, p, q, th)
        times.append(time.perf_counter() - c0)
        k += 1
        next_t += 1.0 / FRAME_RATE_HZ
        time.sleep(max(0.0, next_t - time.perf_counter()))


def _perception_process(config: Config, frames: list, stop, out) -> None:
    times: list = []
    _perceive_loop(config, frames, stop, times)
    out.put(times)


def _control(pipe: Pipeline, config: Config, n: int) -> list:
    dt = 1.0 / config.runtime.control_rate_hz
    n_g = config.gimbal.n_g
    times, next_t = [], time.perf_counter()
    for k in range(n):
        t = k * dt
        st = VehicleState(t, np.array([0.0, 0.0, 1.5]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                          np.full(n_g, 0.5), np.zeros(n_g))  # fmt: skip
        c0 = time.perf_counter()
        pipe.step(CycleInputs(t, st))
        pipe.plan_views()
        times.append(time.perf_counter() - c0)
        next_t += dt
        time.sleep(max(0.0, next_t - time.perf_counter()))
    return times


def _case(times: list, perception: list | None) -> dict:
    out = timing_summary(times)
    out["over_period_pct"] = round(100.0 * float(np.mean(np.asarray(times) > 0.01)), 2)
    if perception:
        out["perception"] = timing_summary(perception)
    return out


def perception_split(config: Config, rng: np.random.Generator) -> dict:
    """Control cycle alone, with perception in a thread, with perception in a process (see the module)."""
    frames = _frames(config)
    pipe = Pipeline(config, rng)
    out = {"alone": _case(_control(pipe, config, CONTROL_CYCLES // 2), None)}
    stop, p_times = threading.Event(), []
    th = threading.Thread(target=_perceive_loop, args=(config, frames, stop, p_times), daemon=True)
    th.start()
    c_times = _control(pipe, config, CONTROL_CYCLES)
    stop.set()
    th.join()
    out["thread"] = _case(c_times, p_times)
    ctx = mp.get_context("spawn")
    ev, q = ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_perception_process, args=(config, frames, ev, q), daemon=True)
    proc.start()
    time.sleep(3.0)  # the child's imports and first frames
    c_times = _control(pipe, config, CONTROL_CYCLES)
    ev.set()
    out["process"] = _case(c_times, q.get(timeout=30.0))
    proc.join(5.0)
    for key in ("median_ms", "p99_ms", "max_ms", "n"):  # the bench's keys: the control cycle in the daemon's design
        out[key] = out["process"][key]
    return out


def daemon(config: Config, rng: np.random.Generator) -> dict:
    """The real daemon loop against the SITL (see the module) on ``config``: ``bench`` gives it the SITL's
    configuration, as ``fly`` flies it (``config.sitl_config_files``); the flight log's path is reported."""
    from .sitl_mission import fly

    _, summary = fly(config, scenario="ellipse", duration_s=DAEMON_OFFBOARD_S, seed=int(rng.integers(0, 1000)))
    return daemon_figures(summary)


def daemon_figures(summary: dict) -> dict:
    """Issue 10's figures from a ``fly`` summary: the control cycle (median / p99 / max ms, n), ``on_time_share``,
    ``control_rate_hz`` (control cycles per second of setpoint streaming), ``resent_pct`` (setpoints re-sent),
    the setpoint interval and the event-loop lag (ms), the overloaded ticks, the mission's result, its log."""
    d = summary["daemon"]
    streamed_s = d["setpoints_sent"] / d["setpoint_rate_hz"] if d.get("setpoint_rate_hz") else float("nan")
    out = {key: d["cycle_ms"][key] for key in ("median_ms", "p99_ms", "max_ms", "n")}
    out.update(
        on_time_share=d["on_time_share"], control_rate_hz=round(d["cycles"] / streamed_s, 1),
        resent_pct=round(100.0 * d["setpoints_resent"] / max(1, d["setpoints_sent"]), 2),
        setpoint_interval_p99_ms=d["setpoint_interval_ms"]["p99_ms"],
        max_setpoint_gap_ms=round(1e3 * d["max_setpoint_gap_s"], 1), loop_lag_p99_ms=d["loop_lag_ms"]["p99_ms"],
        overloaded_ticks=d["overloaded_ticks"], mission=summary["result"], flight_log=summary["flight_log"],
    )  # fmt: skip
    return out
