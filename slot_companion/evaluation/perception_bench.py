"""Perception on rendered SITL frames: a scripted camera flight, and the ``perception`` bench entry.

:func:`orbit_pose` is a smooth flight of a multirotor orbiting the object at ~1.6 m and 1.5 m
altitude, its gimbal camera kept on the object (roll / pitch sway as a multirotor's, yaw toward
the object). :func:`run_perception` renders a scenario along it with ``sitl.camera`` and runs the
companion's perception on every frame, as the pipeline does: object measurement (its region
excluded from localization), visual odometry with the autopilot's attitude as prior, feature map.
Ground truth is kept only to score. The attitude prior is the true camera attitude times a
slowly varying error of ``att_err_rad`` (tilt) and 3x that in yaw, as an AHRS has.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..geometry import euler_to_rot, gimbal_rotation, rot_x, rot_y, rot_z
from ..localization.visual_odometry import VisualOdometry
from ..perception.feature_map import FeatureMap
from ..perception.frames import Frame, Intrinsics
from ..perception.object_detector import ObjectPerception
from ..timing import timing_summary


def orbit_pose(t_s: float, centre_w_m=(0.0, 0.0, 0.1), radius_m: float = 1.6, altitude_m: float = 1.5):
    """(p_w_m, R_w_b, tilt_rad) of the scripted flight at time t_s (s): ~0.3 m/s around ``centre_w_m``."""
    c = np.asarray(centre_w_m, float)
    phi = math.pi + 0.2 * t_s + 0.4 * math.sin(0.15 * t_s)  # starts west of the object
    r = radius_m + 0.3 * math.sin(2 * math.pi * t_s / 15.0)
    p = np.array([c[0] + r * math.cos(phi), c[1] + r * math.sin(phi), altitude_m + 0.15 * math.sin(0.4 * t_s)])
    to_obj = c - p
    yaw = math.atan2(to_obj[1], to_obj[0]) + 0.25 * math.sin(0.3 * t_s)
    tilt = math.atan2(-to_obj[2], math.hypot(to_obj[0], to_obj[1])) + 0.1 * math.sin(0.5 * t_s)
    R_w_b = euler_to_rot(0.06 * math.sin(1.3 * t_s), 0.06 * math.cos(1.1 * t_s + 0.5), yaw)
    return p, R_w_b, tilt


@dataclass(frozen=True)
class PerceptionRun:
    """Per-frame results of :func:`run_perception` (N frames)."""

    t_s: np.ndarray
    p_true_w_m: np.ndarray
    p_vo_w_m: np.ndarray
    R_true_w_c: np.ndarray
    R_vo_w_c: np.ndarray
    pos_std_m: np.ndarray  # (N,) sqrt of the largest VO position variance
    lost: np.ndarray
    n_inliers: np.ndarray
    n_objects: int  # frames with an object measurement
    n_map: int  # feature-map size at the end
    step_s: np.ndarray  # (N,) perception time per frame: object + features + VO + map (s)


def run_perception(
    config: Config, scenario: str, rate_hz: float, duration_s: float, seed: int = 0, att_err_rad: float = 0.003,
    max_frames: int | None = None,
) -> PerceptionRun:
    """Render ``scenario`` along :func:`orbit_pose` and run object perception + VO + feature map."""
    from sitl.scenario import load_scenario  # evaluation only: the companion core never imports sitl

    sc = load_scenario(scenario)
    rng = np.random.default_rng(seed)
    cam = sc.make_camera(np.random.default_rng(seed + 1))
    intr = Intrinsics.from_config(config.camera)
    axes = config.gimbal.axes
    obj = ObjectPerception.from_config(config)
    vo = VisualOdometry.from_config(config)
    fmap = FeatureMap.from_config(config.perception)
    phase = rng.uniform(0, 2 * math.pi, 3)
    n = int(round(duration_s * rate_hz)) if max_frames is None else max_frames
    out = {k: [] for k in ("t", "p", "pv", "R", "Rv", "std", "lost", "inl", "dt")}
    n_obj = 0
    for k in range(n):
        t = k / rate_hz
        p, R_w_b, tilt = orbit_pose(t)
        R_w_c = R_w_b @ gimbal_rotation([tilt] + [0.0] * (len(axes) - 1), axes)
        rgb, depth = cam.render(p, R_w_c, t)
        frame = Frame(t, intr, rgb, depth)
        err = rot_x(att_err_rad * math.sin(0.21 * t + phase[0])) @ rot_y(att_err_rad * math.sin(0.17 * t + phase[1]))
        R_prior = rot_z(3 * att_err_rad * math.sin(0.05 * t + phase[2])) @ err @ R_w_c
        if k == 0:
            vo.reset(t, p, R_prior)  # the start pose defines the VO frame (as the takeoff point would)
        t0 = time.perf_counter()
        m = obj.measure(frame, R_prior)
        est = vo.step(frame, R_prior, exclude_boxes=() if m is None else (m.bbox_px,))
        if not est.lost:
            fmap.insert(est.points_w_m, t)
        dt = time.perf_counter() - t0
        n_obj += m is not None
        for key, val in (("t", t), ("p", p), ("pv", est.p_w_m), ("R", R_w_c), ("Rv", est.R_w_c),
                         ("std", math.sqrt(max(np.linalg.eigvalsh(est.cov_6[:3, :3])))), ("lost", est.lost),
                         ("inl", est.n_inliers), ("dt", dt)):  # fmt: skip
            out[key].append(val)
    a = {k: np.asarray(v) for k, v in out.items()}
    return PerceptionRun(a["t"], a["p"], a["pv"], a["R"], a["Rv"], a["std"], a["lost"], a["inl"], n_obj, len(fmap),
                         a["dt"])  # fmt: skip


def perception(config: Config, rng: np.random.Generator) -> dict:
    """Bench entry: perception time per 640x480 frame (object + features + VO + map), textured orbit at 30 Hz."""
    seed = int(rng.integers(1 << 16))
    run = run_perception(config, "textured", config.camera.rate_hz, 10.0, seed=seed)
    out = timing_summary(run.step_s)
    out.update({
        "frames": len(run.t_s), "object_frames": run.n_objects, "vo_lost_frames": int(run.lost.sum()),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    })  # fmt: skip
    return out
