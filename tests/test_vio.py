"""Visual-inertial odometry (issue 12): unit behaviour, and the Show on seeded SITL flights.

The flights are :func:`slot_companion.evaluation.vio_bench.fly_orbit` (the ``vio`` bench entry's):
``SimVehicle`` physics + autopilot + gimbal hovering still for 1.5 s (the VIO initializes from
it), then the perception bench's orbit; IMU = the vehicle's (250 Hz, seeded), frames rendered by
``sitl.camera`` (seeded), blank windows = white frames without corners. Truth only scores.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.config.schema import VioConfig
from slot_companion.evaluation.metrics import ate_rmse
from slot_companion.evaluation.vio_bench import VioRun, fly_orbit
from slot_companion.geometry import rotation_angle
from slot_companion.localization.vio import VioParams, VisualInertialOdometry
from slot_companion.perception.frames import Frame, Intrinsics

CFG = load_config([])
PARAMS = VioParams.from_config(CFG)


def fly(**kw) -> VioRun:
    return fly_orbit(CFG, **kw)


def rot_err(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """(N, 3) world-frame rotation errors log(R_true R_est^T) (rad)."""
    import cv2

    return np.array([cv2.Rodrigues(a @ b.T)[0].reshape(3) for a, b in zip(R_true, R_est)])


def pose_nees(run: VioRun) -> np.ndarray:
    """(N,) 6-dof NEES of [position, world rotation] against the truth."""
    e = np.concatenate([run.p_true - run.p_est, rot_err(run.R_true, run.R_est)], axis=1)
    idx = np.r_[0:3, 6:9]
    return np.array([ei @ np.linalg.solve(P[np.ix_(idx, idx)], ei) for ei, P in zip(e, run.cov_15)])


def _pos_std(run: VioRun) -> np.ndarray:
    """(N,) largest position std (m) per frame."""
    return np.sqrt(np.linalg.eigvalsh(run.cov_15[:, 0:3, 0:3])[:, -1])


# ---------------------------------------------------------------------------------------- units
def test_initializes_on_the_ground_from_the_first_still_second():
    """Disarmed on the ground: gravity direction and gyro bias from 1 s of IMU; heading and position as given."""
    from sitl.vehicle import SimVehicle

    veh = SimVehicle(rng=np.random.default_rng(3), start_pos_w_m=(1.0, 2.0, 0.0), start_yaw_rad=0.7)
    veh.imu.gyro_bias_rad_s = np.array([2e-3, -1e-3, 3e-3])  # a real gyro's turn-on bias
    vio = VisualInertialOdometry(PARAMS, p0_w_m=veh.pos_w_m, yaw0_rad=0.7)
    while veh.t_s < 0.98:
        veh.step(veh.imu.period_s)
        s = veh.read_imu()
        vio.imu(s.t_s, s.gyro_rad_s, s.accel_m_s2)
        assert vio.estimate() is None  # not before a full still second
    for _ in range(10):
        veh.step(veh.imu.period_s)
        s = veh.read_imu()
        vio.imu(s.t_s, s.gyro_rad_s, s.accel_m_s2)
    est = vio.estimate()
    assert est is not None and est.lost  # no frame yet: lost (IMU only)
    assert rotation_angle(est.R_w_b.T @ veh.R_wb) < 1e-3  # tilt from gravity, yaw as given
    assert np.linalg.norm(est.gyro_bias_rad_s - veh.imu.gyro_bias_rad_s) < 1e-3  # of a 3.9e-3 rad/s bias
    sd_bg = np.sqrt(np.diag(est.cov_15)[9:12])
    assert np.all(np.abs(est.gyro_bias_rad_s - veh.imu.gyro_bias_rad_s) < 4 * sd_bg)
    np.testing.assert_allclose(est.p_w_m, veh.pos_w_m, atol=1e-3)
    assert np.linalg.norm(est.v_w_m_s) < 0.01


def test_does_not_initialize_while_moving():
    vio = VisualInertialOdometry(PARAMS)
    rng = np.random.default_rng(0)
    for k in range(500):  # 2 s of a vehicle being carried around: rates of 0.5 rad/s
        t = k / 250
        vio.imu(t, [0.5 * np.sin(3 * t), 0.3 * np.cos(2 * t), 0.0], [0.0, 0.0, 9.81] + rng.normal(0, 0.5, 3))
    assert not vio.initialized and vio.estimate() is None


def test_bad_inputs_are_rejected_never_a_nan_estimate():
    vio = VisualInertialOdometry(PARAMS)
    intr = Intrinsics.from_config(CFG.camera)
    blank = Frame(0.0, intr, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16))
    assert vio.frame(blank, np.eye(3)) is None  # before initialization
    for k in range(300):
        assert vio.imu(k / 250, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])
    assert vio.initialized
    assert not vio.imu(1.3, [np.nan, 0.0, 0.0], [0.0, 0.0, 9.81])
    assert not vio.imu(1.31, [0.0, 0.0, 0.0], [0.0, np.inf, 9.81])
    assert not vio.imu(0.5, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])  # out of order
    assert vio.n_rejected_imu == 3
    with pytest.raises(ValueError, match="3 components"):
        vio.imu(1.4, [0.0, 0.0], [0.0, 0.0, 9.81])
    with pytest.raises(ValueError, match="depth"):
        vio.frame(Frame(1.3, intr, blank.rgb, None), np.eye(3))
    with pytest.raises(ValueError, match="R_b_c"):
        vio.frame(Frame(1.3, intr, blank.rgb, blank.depth_mm), np.full((3, 3), np.nan))
    est = vio.frame(Frame(1.3, intr, blank.rgb, blank.depth_mm), np.eye(3))  # black, no depth: lost, finite
    assert est.lost and est.quality_pct == 0 and est.reset_counter == 0
    for x in (est.p_w_m, est.v_w_m_s, est.q_wb, est.cov_15):
        assert np.all(np.isfinite(x))
    assert est.t_s == pytest.approx(1.3)
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(PARAMS, vision_cov_scale=float("nan"))


def test_from_config_reads_the_vio_group_gravity_and_the_front_end():
    cfg = load_config([], ["vio.vision_cov_scale=9.0", "vio.keyframe_max_travel_m=0.4", "vehicle.gravity_m_s2=9.8"])
    vio = VisualInertialOdometry.from_config(cfg, p0_w_m=(1.0, 0.0, 0.0), yaw0_rad=0.2)
    assert vio.params.vision_cov_scale == 9.0 and vio.params.gravity_m_s2 == 9.8
    assert vio.front.keyframe_max_travel_m == 0.4
    assert vio.params.vo.keyframe_min_tracked == CFG.perception.vo_keyframe_min_tracked
    assert vio.params.vo.min_inliers == CFG.perception.vo_min_inliers
    # every vio key is read, and every parameter comes from the config (no defaults of its own)
    names = {f.name for f in dataclasses.fields(VioParams)}
    assert names - {"gravity_m_s2", "vo"} == set(VioConfig.model_fields)
    assert all(f.default is dataclasses.MISSING for f in dataclasses.fields(VioParams))
    for name in VioConfig.model_fields:
        assert getattr(PARAMS, name) == getattr(CFG.vio, name)


def test_imu_noise_defaults_are_the_sitl_airframes():
    from sitl.airframe import load_airframe

    imu = load_airframe().imu
    for name in ("gyro_noise_density_rad_s_rthz", "gyro_bias_walk_rad_s2_rthz", "accel_noise_density_m_s2_rthz",
                 "accel_bias_walk_m_s3_rthz"):  # fmt: skip
        assert getattr(CFG.vio, name) == getattr(imu, name), name


# ---------------------------------------------------------------------------------------- Show
@pytest.fixture(scope="module")
def orbit30():
    return fly(seed=0, duration_s=30.0)


@pytest.mark.slow
def test_show_textured_orbit_30s_ate_within_1cm(orbit30):
    """Issue 12 Show: 30 s textured orbit, ATE (SE(3)-aligned, as the VO's) <= 1 cm; never lost once tracking."""
    run = orbit30
    assert run.t_s[-1] - run.t_s[0] > 29.0
    ate = ate_rmse(run.p_est, run.p_true)
    assert ate <= 0.01, ate
    assert ate_rmse(run.p_est, run.p_true, align=False) <= 0.02  # unaligned: yaw / position drift included
    assert run.lost[5:].mean() == 0.0 and run.reset_counter[-1] == 0
    assert run.vio.n_gated == 0
    v_err = np.linalg.norm(run.v_true - run.v_est, axis=1)
    assert np.sqrt(np.mean(v_err**2)) < 0.02  # m/s
    R_err = [rotation_angle(a.T @ b) for a, b in zip(run.R_true, run.R_est)]
    assert max(R_err) < 0.01  # rad


def test_show_3s_without_features_bridged_and_reanchored_without_a_jump():
    """Issue 12 Show: 3 s of blank frames mid-orbit: lost, IMU-only with growing covariance, drift <= 5 cm;
    then re-anchored on features (reset counter + 1) without a step larger than the covariance allows."""
    run = fly(seed=0, duration_s=15.0, blank_s=((10.0, 13.0),))
    t = run.t_s - 1.5
    i0, i1 = np.searchsorted(t, 10.0) - 1, np.searchsorted(t, 13.0)  # last frame before, first after
    e = run.p_true - run.p_est
    sd = _pos_std(run)
    assert not run.lost[i0] and run.lost[i0 + 1 : i1].all()
    assert not run.lost[i1 + 1 :].any()
    drift = np.linalg.norm(e[i0 : i1 + 1] - e[i0], axis=1).max()
    assert drift <= 0.05, drift
    assert sd[i1 - 1] > 3 * sd[i0]  # the covariance grew on the IMU alone ...
    assert np.all(np.abs(e[i1 - 1]) <= 3 * np.sqrt(np.diag(run.cov_15[i1 - 1])[:3]))  # ... and covers the error
    assert run.reset_counter[i0] == 0 and run.reset_counter[i1] == 1 and run.reset_counter[-1] == 1
    # no jump in the controlled state: per-frame estimate change minus the true motion, within 3 sigma
    step = np.linalg.norm(np.diff(run.p_est, axis=0) - np.diff(run.p_true, axis=0), axis=1)
    for k in range(i1 - 1, len(step)):
        assert step[k] <= 3 * sd[k], (t[k + 1], step[k], sd[k])
    assert step[i1 - 1] < 0.005  # the re-anchoring frame itself moves nothing


@pytest.mark.slow
def test_show_pose_nees_in_band_over_seeds():
    """Issue 12 Show: 6-dof pose NEES (position, world rotation). Consistent: E = 6. Band: the mean over
    seeds 0-2 in [2, 12] and < 5 % of the frames of any run above chi2_6(0.99) = 16.8."""
    means = []
    for seed in range(3):
        run = fly(seed=seed, duration_s=12.0)
        nees = pose_nees(run)
        means.append(nees.mean())
        assert (nees > 16.81).mean() < 0.05, (seed, nees.mean())
    assert 2.0 <= np.mean(means) <= 12.0, means
