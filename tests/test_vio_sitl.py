"""Visual-inertial odometry on SITL frames and IMU (issue 12, the estimator's Show).

Every flight is :func:`slot_companion.evaluation.vio_bench.fly_orbit` (the ``vio`` bench entry's):
``sitl.vehicle.SimVehicle`` (physics at 500 Hz, PX4-like autopilot, gimbal) hovering still for
1.5 s (the VIO initializes from the first still second), then flown on the perception bench's
orbit (~1.6 m around the object at ~1.5 m altitude, ~0.3 m/s, yawing to face it, gimbal tilted
at it) as OFFBOARD trajectory setpoints. IMU: the vehicle's own (``sitl/imu.py``, 250 Hz, white
noise and bias random walks of the SITL airframe) with turn-on biases drawn per seed (``BIAS_STD``;
the SITL's own start at zero). Frames: 640x480 RGB-D at 30 Hz rendered by ``sitl.camera`` from the
true camera pose over the ``textured`` scenario (seeded noise); frames inside a blank window are
white (2 DN noise, flat depth), as over a white floor: no corner. Ground truth only scores.

Runs are on the simulated clock and seeded: the figures do not depend on the machine or its load.
Each bound is written with the value measured for it and the margin; docs/results/vio.md has the
spread over seeds and the break each test was checked against.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.evaluation.metrics import ate_rmse
from slot_companion.evaluation.vio_bench import VioRun, fly_orbit
from slot_companion.localization.vio import VioParams

CFG = load_config([])
HOVER_S = 1.5  # fly_orbit's still hover before the orbit (s)
# Turn-on biases of the simulated IMU, drawn per seed: gyro 3e-3 rad/s per axis (a MEMS gyro's
# turn-on bias; the still start measures it), accel = the filter's own prior std (0.02 m/s^2), so
# that the Monte Carlo draws the truth from the distribution the filter assumes (NEES test).
BIAS_STD = (3e-3, CFG.vio.init_accel_bias_std_m_s2)
BLANK_S = (10.0, 13.0)  # s after the hover: 3 s without a single corner
# 95 % two-sided band of the average of 5 independent chi2_3 NEES values: chi2_15(0.025) / 5,
# chi2_15(0.975) / 5 (Bar-Shalom, Li, Kirubarajan 2001, sec. 5.4.2).
NEES_BAND_3DOF_5RUNS = (6.262 / 5, 27.488 / 5)  # (1.25, 5.50)


def fly(seed: int, duration_s: float, **kw) -> VioRun:
    return fly_orbit(CFG, seed=seed, duration_s=duration_s, turn_on_bias_std=BIAS_STD, **kw)


def rot_err(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """(N, 3) world-frame attitude errors log(R_true R_est^T) (rad), the filter's error convention."""
    return np.array([cv2.Rodrigues(a @ b.T)[0].reshape(3) for a, b in zip(R_true, R_est)])


def nees(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N,) e_i^T P_i^-1 e_i."""
    return np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])


def pos_std(run: VioRun) -> np.ndarray:
    """(N,) largest position std (m) per frame."""
    return np.sqrt(np.linalg.eigvalsh(run.cov_15[:, 0:3, 0:3])[:, -1])


def blank_indices(run: VioRun) -> tuple[int, int]:
    """(i0, i1): the last frame before the blank window and the first frame after it."""
    t = run.t_s - HOVER_S
    return int(np.searchsorted(t, BLANK_S[0]) - 1), int(np.searchsorted(t, BLANK_S[1]))


@pytest.fixture(scope="module")
def orbit30() -> VioRun:
    return fly(seed=0, duration_s=30.0)


@pytest.fixture(scope="module")
def blank_run() -> VioRun:
    return fly(seed=0, duration_s=14.0, blank_s=(BLANK_S,))


def test_textured_orbit_30s_ate_within_1cm(orbit30):
    """30 s textured orbit: ATE (SE(3)-aligned) <= 1 cm, tracked on every frame after the first."""
    run = orbit30
    assert run.t_s[0] < HOVER_S and run.t_s[-1] - HOVER_S > 29.9  # from the hover (init at 1 s) to the orbit's end
    ate = ate_rmse(run.p_est, run.p_true)
    assert ate <= 0.010, ate  # the bound; measured 4.15 mm (seeds 0-4: 3.4-4.7 mm)
    unaligned = ate_rmse(run.p_est, run.p_true, align=False)
    assert unaligned <= 0.020, unaligned  # yaw / position drift included; measured 12.7 mm (0-4: 10.5-13.5)
    assert not run.lost[1:].any()  # the first frame only makes the first keyframe
    assert run.reset_counter[-1] == 0 and run.vio.n_gated == 0
    v_rms = np.sqrt(np.mean(np.sum((run.v_true - run.v_est) ** 2, axis=1)))
    assert v_rms <= 0.01, v_rms  # m/s; measured 3.7 mm/s (seeds 0-4: 3.1-3.7; 2.7 x margin)
    att = np.linalg.norm(rot_err(run.R_true, run.R_est), axis=1).max()
    assert att <= 0.006, att  # rad, mostly yaw drift; measured 3.5 mrad (seeds 0-4: 3.5-3.9; 1.5 x margin)


def test_3s_without_features_bridged_on_the_imu_within_5cm(blank_run):
    """3 s of frames without a corner mid-orbit: lost on each of them, bridged on the IMU alone with the
    covariance growing, drift <= 5 cm and within the reported covariance."""
    run = blank_run
    i0, i1 = blank_indices(run)
    assert not run.lost[1 : i0 + 1].any() and run.lost[i0 + 1 : i1].all()
    assert i1 - i0 - 1 == 90  # 3 s of 30 Hz frames
    # the time it has coasted since its last fix (what bounds flying on it: state_source.COAST_MAX_S)
    # (frame i1 re-anchors, IMU only: the fix is the next frame's)
    assert (run.coast_s[1 : i0 + 1] == 0.0).all() and (run.coast_s[i1 + 1 :] == 0.0).all()
    np.testing.assert_allclose(run.coast_s[i0 + 1 : i1 + 1], run.t_s[i0 + 1 : i1 + 1] - run.t_s[i0], atol=1e-9)
    e = run.p_true - run.p_est
    drift = np.linalg.norm(e[i0 : i1 + 1] - e[i0], axis=1).max()
    assert drift <= 0.05, drift  # the bound; measured 23.2 mm (seeds 0-4: 20-49 mm, see vio.md)
    sd = pos_std(run)
    assert sd[i1 - 1] >= 2.5 * sd[i0], (sd[i0], sd[i1 - 1])  # measured 6.5 -> 23.9 mm (x 3.66, all seeds)
    m2 = nees(e[i1 - 1 : i1], run.cov_15[i1 - 1 : i1, 0:3, 0:3])[0]
    assert m2 <= 16.27, m2  # the covariance covers the error: chi2_3(0.999); measured 2.2 (seeds 0-4: 1.8-5.8)


def test_lost_then_reanchored_without_a_jump_beyond_3_sigma(blank_run):
    """After the blank window the next textured frame re-anchors (reset counter + 1, tracked again), and
    no frame from there on moves the estimate by more than 3 sigma of its reported position std."""
    run = blank_run
    i0, i1 = blank_indices(run)
    assert run.reset_counter[i0] == 0 and (run.reset_counter[i1:] == 1).all()
    assert not run.lost[i1 + 1 :].any()  # i1 makes the new keyframe; tracked from the next frame on
    # the jump: per-frame change of the estimate minus the true motion, from the re-anchoring frame on
    jump = np.linalg.norm(np.diff(run.p_est, axis=0) - np.diff(run.p_true, axis=0), axis=1)[i1 - 1 :]
    sd = pos_std(run)[i1 - 1 : -1]
    assert (jump <= 3.0 * sd).all(), (jump / sd).max()  # measured max 0.39 sigma (seeds 0-4: 0.23-0.72)
    assert jump[0] <= 0.002, jump[0]  # the re-anchoring frame itself (IMU only); measured 0.51 mm (0.34-0.96)


def test_pose_nees_within_the_chi2_band_over_5_seeds(orbit30):
    """Position and attitude NEES (3 dof each), the first 10 s of the orbit, seeds 0-4: the mean over
    frames of the average over seeds lies in the 95 % band of chi2_15 / 5, [1.25, 5.50] (E = 3)."""
    runs = [orbit30] + [fly(seed=s, duration_s=10.0) for s in range(1, 5)]
    n = min(len(r.t_s) for r in runs if r is not orbit30)
    # seed 0: the first 10 s of the 30 s orbit (a flight does not depend on its duration: same frames, same estimates)
    assert orbit30.t_s[n - 1] == runs[1].t_s[n - 1]
    pos = np.mean([nees(r.p_true[:n] - r.p_est[:n], r.cov_15[:n, 0:3, 0:3]) for r in runs], axis=0)
    att = np.mean([nees(rot_err(r.R_true[:n], r.R_est[:n]), r.cov_15[:n, 6:9, 6:9]) for r in runs], axis=0)
    lo, hi = NEES_BAND_3DOF_5RUNS
    assert lo <= pos.mean() <= hi, pos.mean()  # measured 1.94 (conservative: the vision noise is inflated)
    assert lo <= att.mean() <= hi, att.mean()  # measured 3.09
    # no stretch of overconfidence: 99 % of the frames below chi2_15(0.99) / 5 = 6.12; measured 2.79, 4.44
    q99 = np.quantile(pos, 0.99), np.quantile(att, 0.99)
    assert max(q99) <= 6.12, q99


IMU_GAP_S = (6.0, 7.5)  # s after the hover: no IMU sample reaches the VIO (a dropout), frames go on


def test_an_imu_dropout_is_ridden_out_on_vision():
    """1.5 s without IMU samples mid-orbit: the last sample is held across the gap with the error of a held
    sample in the covariance (vio.gap_*_std 2.0 m/s^2, 0.5 rad/s; off by default, see default.yaml), so vision
    keeps the state. Measured (seeds 0, 1): no frame lost,
    no reset, error <= 10.3 / 8.3 mm, NEES <= 3.1 / 2.4. Without the gap's covariance (gap stds 0): 10 / 13 of
    the 75 frames lost and re-anchored, error 38 / 44 mm, NEES up to 38 / 45."""
    prm = dataclasses.replace(VioParams.from_config(CFG), gap_accel_std_m_s2=2.0, gap_gyro_std_rad_s=0.5)
    run = fly(seed=0, duration_s=10.0, imu_gap_s=(IMU_GAP_S,), params=prm)
    t = run.t_s - HOVER_S
    gap = (t >= IMU_GAP_S[0]) & (t < IMU_GAP_S[1] + 1.0)  # the gap and the second after it
    assert gap.sum() >= 70
    e = run.p_true - run.p_est
    m2 = nees(e[gap], run.cov_15[gap, 0:3, 0:3])
    assert run.lost[gap].sum() <= 2 and run.reset_counter[-1] == 0, (run.lost[gap].sum(), run.reset_counter[-1])
    assert np.linalg.norm(e[gap], axis=1).max() <= 0.02  # 2x the measured
    assert m2.max() <= 16.27, m2.max()  # chi2_3(0.999)


def test_measurements_refused_by_the_gate_grow_the_covariance_to_cover_the_error():
    """The same IMU gap with the gap's covariance off (gap stds 0, as by default): the held sample leaves the
    estimate off, and the gate refuses the frames that say so (measured 10 of them, seed 0). Each refusal adds its
    position residual to the covariance, so the reported error covers the true one: NEES max 7.4 over the gap and
    after it, against 37.8 without that growth (seed 1: 8.0 against 45.4); bounded at chi2_3(0.999)."""
    run = fly(seed=0, duration_s=10.0, imu_gap_s=(IMU_GAP_S,))
    t = run.t_s - HOVER_S
    after = t >= IMU_GAP_S[0]
    assert run.vio.n_gated >= 5, run.vio.n_gated  # the premise: the gate refused frames (measured 10)
    m2 = nees((run.p_true - run.p_est)[after], run.cov_15[after, 0:3, 0:3])
    assert m2.max() <= 16.27, m2.max()
