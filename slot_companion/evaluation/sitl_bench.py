"""Benchmarks of the bundled SITL (``bench --only sitl_camera`` / ``sitl_camera_lab`` / ``sitl_physics``).

``physics``: real-time factor of the in-process vehicle (physics + autopilot + gimbal), no camera.

``camera``: render rate of ``sitl.camera.Camera.render`` (noisy RGB8 + uint16 depth, ground + the
moving object) at the configured intrinsics, on the ``ellipse`` scenario's world, from a camera
circling the object at 1.6 m and 1.5 m altitude and looking at it (so the object is always drawn).
``camera_lab``: the same in ``lab_ellipse`` (walls, boxes, the L515-like errors with motion blur).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..config import Config


def _render_rate(config: Config, rng: np.random.Generator, scenario: str, turn_rad_s: float,
                 with_errors: bool) -> dict:  # fmt: skip
    from sitl.camera import Camera, CameraSpec
    from sitl.rotations import euler_zyx
    from sitl.scenario import load_scenario

    from ..timing import timing_summary

    keys = ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "depth_min_m", "depth_max_m", "rate_hz")
    spec = CameraSpec(**{k: getattr(config.camera, k) for k in keys})
    sc = load_scenario(scenario)
    t0 = time.perf_counter()
    world = sc.world()
    build_s = time.perf_counter() - t0
    cam = sc.make_camera(rng) if with_errors else Camera(spec, world, [sc.robot], rng)
    samples = []
    n_warm, n = 20, 400
    for k in range(n_warm + n):
        t_s = 10.0 + k / spec.rate_hz
        o = sc.robot.position_w_m(t_s)
        a = turn_rad_s * t_s
        p = o + np.array([1.6 * math.cos(a), 1.6 * math.sin(a), 0.0])
        p[2] = 1.5
        d = o - p
        R = euler_zyx(0.0, math.atan2(-d[2], math.hypot(d[0], d[1])), math.atan2(d[1], d[0]))
        t1 = time.perf_counter()
        cam.render(p, R, t_s)  # the turn rate (motion blur) is estimated from the previous frame
        if k >= n_warm:
            samples.append(time.perf_counter() - t1)
    out = timing_summary(samples)
    out["frames_per_s"] = round(1e3 / out["median_ms"], 1)
    out["resolution"] = f"{spec.width_px}x{spec.height_px}"
    out["world_build_s"] = round(build_s, 3)
    return out


def camera(config: Config, rng: np.random.Generator) -> dict:
    """Median / p99 time per rendered frame and the frame rate it gives (target >= 200 frames/s)."""
    return _render_rate(config, rng, "ellipse", 1.5, with_errors=False)


def camera_lab(config: Config, rng: np.random.Generator) -> dict:
    """The same in the lab world (walls, boxes) with its L515-like errors, blur included, the camera
    turning at 0.5 rad/s around the object (target >= 200 frames/s)."""
    return _render_rate(config, rng, "lab_ellipse", 0.5, with_errors=True)


def physics(config: Config, rng: np.random.Generator) -> dict:
    """Real-time factor of the SITL vehicle in-process without camera (target >= 50x): physics (RK4 at the
    airframe's rate, 500 Hz) + autopilot + mixer + gimbal at 250 Hz, flying offboard attitude setpoints
    that change every 10 ms. Timing samples are per 10 ms of simulated time."""
    from sitl.dynamics import RigidBodyParams, rigid_body_step
    from sitl.rotations import euler_zyx, matrix_to_quat
    from sitl.vehicle import SimVehicle

    from ..timing import timing_summary

    v = SimVehicle(rng=rng, start_pos_w_m=(0.0, 0.0, 2.0), in_air=True)
    hover = v.af.hover_thrust
    chunk_s, n_warm, n = 0.01, 50, 1000
    v.set_attitude_target(np.array([1.0, 0.0, 0.0, 0.0]), hover)
    v.set_mode("OFFBOARD")
    samples = []
    for k in range(n_warm + n):
        a = 0.1 * math.sin(0.5 * k * chunk_s)
        v.set_attitude_target(matrix_to_quat(euler_zyx(a, -a, 0.2 * a)), hover)
        v.set_gimbal_angles([0.3 + a] * v.gimbal.spec.n_g)
        t1 = time.perf_counter()
        v.step(chunk_s)
        if k >= n_warm:
            samples.append(time.perf_counter() - t1)
    out = timing_summary(samples)
    out["rtf"] = round(n * chunk_s / sum(samples), 1)
    out["rtf_median"] = round(chunk_s * 1e3 / out["median_ms"], 1)
    out["physics_rate_hz"] = v.af.controller.physics_rate_hz
    params = RigidBodyParams.from_airframe(v.af)
    x = v.rigid_body_state
    t1 = time.perf_counter()
    for _ in range(2000):
        x = rigid_body_step(x, v.af.weight_n, np.zeros(3), 0.002, params)
    out["rigid_body_step_us"] = round((time.perf_counter() - t1) / 2000 * 1e6, 2)
    return out
