"""Visual-inertial odometry on a seeded SITL flight: :func:`fly_orbit`, and the ``vio`` bench entry.

The flight drives ``sitl.vehicle.SimVehicle`` directly (physics, PX4-like autopilot, gimbal):
still hover for ``hover_s`` (the VIO initializes from it), then the perception bench's orbit
(:func:`~slot_companion.evaluation.perception_bench.orbit_pose`: ~1.6 m around the object at
~1.5 m altitude, ~0.3 m/s) as OFFBOARD trajectory setpoints, the gimbal tilted toward the object.
IMU = the vehicle's own (``sitl/imu.py``, 250 Hz, seeded; optionally with turn-on biases drawn per
seed); frames rendered from the true camera pose by ``sitl.camera`` (seeded) at ``rate_hz`` on
average, each at an IMU sample time (at 30 Hz and 250 Hz: 32 / 36 ms apart). Frames inside
``blank_s`` windows are replaced by a white image (2 DN noise, flat depth): no corners, as over a
white floor. Truth only scores.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..geometry import gimbal_rotation
from ..localization.vio import VioParams, VisualInertialOdometry
from ..perception.frames import Frame, Intrinsics
from ..timing import timing_summary
from .metrics import ate_rmse
from .perception_bench import orbit_pose


@dataclass(frozen=True)
class VioRun:
    """Per-frame results of :func:`fly_orbit` (N frames after the VIO initialized); world ENU, body FLU."""

    t_s: np.ndarray  # (N,) frame times (s, from the start of the hover)
    p_true: np.ndarray  # (N, 3) body position (m)
    R_true: np.ndarray  # (N, 3, 3) body to world
    v_true: np.ndarray  # (N, 3) m/s
    p_est: np.ndarray
    R_est: np.ndarray
    v_est: np.ndarray
    cov_15: np.ndarray  # (N, 15, 15) [p, v, theta, b_g, b_a]
    bg_true: np.ndarray  # (N, 3) the IMU's gyro bias (rad/s)
    ba_true: np.ndarray  # (N, 3) the IMU's accel bias (m/s^2)
    bg_est: np.ndarray
    ba_est: np.ndarray
    lost: np.ndarray  # (N,) bool
    reset_counter: np.ndarray  # (N,)
    frame_s: np.ndarray  # (N,) VIO time per frame: front end + update (s)
    frame_imu_s: np.ndarray  # (N,) VIO time of the IMU samples since the previous frame (s)
    imu_s: np.ndarray  # (M,) VIO time per IMU sample (s)
    vio: VisualInertialOdometry
    coast_s: np.ndarray  # (N,) s carried by the IMU alone since the last vision fix


def fly_orbit(
    config: Config, seed: int = 0, duration_s: float = 30.0, rate_hz: float = 30.0, hover_s: float = 1.5,
    blank_s: tuple[tuple[float, float], ...] = (), params: VioParams | None = None, scenario: str = "textured",
    turn_on_bias_std: tuple[float, float] | None = None, imu_gap_s: tuple[tuple[float, float], ...] = (),
) -> VioRun:  # fmt: skip
    """Fly the orbit for ``duration_s`` (s) after ``hover_s`` (s) of still hover, feeding the VIO
    (``params``, default from ``config``) the vehicle's IMU and frames at ``rate_hz`` (Hz).
    ``blank_s``: (start, end) windows (s after the hover) of featureless frames. ``turn_on_bias_std``:
    (gyro rad/s, accel m/s^2) stds of the IMU's turn-on biases, drawn per seed (None: the SITL's, zero).
    ``imu_gap_s``: (start, end) windows (s after the hover) whose IMU samples never reach the VIO (a dropout)."""
    from sitl.scenario import load_scenario  # evaluation only: the companion core never imports sitl
    from sitl.vehicle import SimVehicle

    sc = load_scenario(scenario)
    cam = sc.make_camera(np.random.default_rng(seed + 1))
    intr = Intrinsics.from_config(config.camera)
    axes = config.gimbal.axes
    p0, R0, tilt0 = orbit_pose(0.0)
    yaw0 = float(np.arctan2(R0[1, 0], R0[0, 0]))
    veh = SimVehicle(rng=np.random.default_rng(seed), start_pos_w_m=tuple(p0), start_yaw_rad=yaw0, in_air=True,
                     gimbal_angles_rad=[tilt0])  # fmt: skip
    if turn_on_bias_std is not None:  # the IMU's turn-on biases, drawn per seed (the SITL's start at zero)
        rng_bias = np.random.default_rng(seed + 3)
        veh.imu.gyro_bias_rad_s = rng_bias.normal(0.0, turn_on_bias_std[0], 3)
        veh.imu.accel_bias_m_s2 = rng_bias.normal(0.0, turn_on_bias_std[1], 3)
    vio = VisualInertialOdometry(params or VioParams.from_config(config), p0_w_m=p0, yaw0_rad=yaw0)
    dt_imu = veh.imu.period_s
    n_imu = int(round((hover_s + duration_s) / dt_imu))
    n_frames = 0  # frame j is taken at the first IMU sample at or after j / rate_hz (mean rate = rate_hz)
    rng_blank = np.random.default_rng(seed + 2)
    keys = ("t", "p", "R", "v", "pe", "Re", "ve", "P", "bg", "ba", "bge", "bae", "lost", "rc", "fs", "fis", "cs")
    out = {k: [] for k in keys}
    imu_s = []
    imu_since_frame = 0.0
    offboard = False
    for k in range(1, n_imu + 1):
        t_fly = k * dt_imu - hover_s
        if t_fly >= 0.0:
            h = 0.02
            pa, Ra, tilt = orbit_pose(t_fly)
            pb, Rb, _ = orbit_pose(t_fly + h)
            pm, _, _ = orbit_pose(max(t_fly - h, 0.0))
            yaw_a, yaw_b = np.arctan2(Ra[1, 0], Ra[0, 0]), np.arctan2(Rb[1, 0], Rb[0, 0])
            dyaw = (yaw_b - yaw_a + np.pi) % (2 * np.pi) - np.pi
            acc = (pb - 2 * pa + pm) / h**2 if t_fly >= h else np.zeros(3)
            veh.set_trajectory_target(pa, (pb - pa) / h, acc, float(yaw_a), float(dyaw / h))
            veh.set_gimbal_angles([tilt])
            if not offboard:
                veh.set_mode("OFFBOARD")
                offboard = True
        veh.step(dt_imu)
        s = veh.read_imu()
        if not any(a <= s.t_s - hover_s < b for a, b in imu_gap_s):
            c0 = time.perf_counter()
            vio.imu(s.t_s, s.gyro_rad_s, s.accel_m_s2)
            imu_s.append(time.perf_counter() - c0)
            imu_since_frame += imu_s[-1]
        if veh.t_s < (n_frames + 1) / rate_hz - 1e-9:
            continue
        n_frames += 1
        t = veh.t_s
        R_b_c = gimbal_rotation(veh.gimbal_angles_rad, axes)
        R_w_c = veh.R_wb @ R_b_c
        if any(a <= t - hover_s < b for a, b in blank_s):
            rgb = np.clip(250 + rng_blank.normal(0, 2, (intr.height_px, intr.width_px, 3)), 0, 255).astype(np.uint8)
            depth = np.full((intr.height_px, intr.width_px), 1500, np.uint16)
        else:
            rgb, depth = cam.render(veh.cam_pos_w_m, R_w_c, t)
        c0 = time.perf_counter()
        est = vio.frame(Frame(t, intr, rgb, depth), R_b_c)
        dt = time.perf_counter() - c0
        fis, imu_since_frame = imu_since_frame, 0.0
        if est is None:
            continue
        for key, val in (("t", t), ("p", veh.pos_w_m), ("R", veh.R_wb), ("v", veh.vel_w_m_s), ("pe", est.p_w_m),
                         ("Re", est.R_w_b), ("ve", est.v_w_m_s), ("P", est.cov_15),
                         ("bg", veh.imu.gyro_bias_rad_s), ("ba", veh.imu.accel_bias_m_s2), ("bge", est.gyro_bias_rad_s),
                         ("bae", est.accel_bias_m_s2), ("lost", est.lost),
                         ("rc", est.reset_counter), ("fs", dt), ("fis", fis), ("cs", est.coast_s)):  # fmt: skip
            out[key].append(val)
    a = {k: np.asarray(v) for k, v in out.items()}
    return VioRun(a["t"], a["p"], a["R"], a["v"], a["pe"], a["Re"], a["ve"], a["P"], a["bg"], a["ba"], a["bge"],
                  a["bae"], a["lost"], a["rc"], a["fs"], a["fis"], np.asarray(imu_s), vio, a["cs"])  # fmt: skip


def vio(config: Config, rng: np.random.Generator) -> dict:
    """Bench entry: VIO time per 640x480 frame (front end + update) on a 30 s textured orbit at the
    camera rate, the IMU time per sample and per frame period, and the ATE (m) of the same flight."""
    seed = int(rng.integers(1 << 16))
    run = fly_orbit(config, seed=seed, duration_s=30.0, rate_hz=config.camera.rate_hz)
    out = timing_summary(run.frame_s)
    out.update({
        "imu": timing_summary(run.imu_s),
        "frame_plus_imu": timing_summary(run.frame_s + run.frame_imu_s),
        "frames": len(run.t_s), "lost_frames": int(run.lost.sum()), "gated": run.vio.n_gated,
        "ate_m": round(ate_rmse(run.p_est, run.p_true), 5),
        "ate_unaligned_m": round(ate_rmse(run.p_est, run.p_true, align=False), 5),
        "seed": seed, "load_avg_1min": round(os.getloadavg()[0], 2),
    })  # fmt: skip
    return out
