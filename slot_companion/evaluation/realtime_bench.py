"""``slot-companion bench`` entry ``perception_split``: control-cycle times with perception beside it.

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
