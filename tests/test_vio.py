"""Visual-inertial odometry (issue 12): unit behaviour of :class:`VisualInertialOdometry`.

Initialization on a still IMU, bad inputs, parameters from the config. The Show on seeded SITL
flights (30 s textured orbit ATE, 3 s without features, re-anchoring, NEES over seeds) is in
tests/test_vio_sitl.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.config.schema import VioConfig
from slot_companion.geometry import rotation_angle
from slot_companion.localization.vio import VioParams, VisualInertialOdometry
from slot_companion.perception.frames import Frame, Intrinsics

CFG = load_config([])
PARAMS = VioParams.from_config(CFG)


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
