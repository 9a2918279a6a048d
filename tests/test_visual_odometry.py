"""Visual odometry: unit behaviour, and the issue's Show on rendered SITL flights (textured vs featureless)."""

from __future__ import annotations

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.evaluation.metrics import ate_rmse
from slot_companion.evaluation.perception_bench import orbit_pose, run_perception
from slot_companion.geometry import R_CV_C, euler_to_rot, gimbal_rotation, rotation_angle
from slot_companion.localization.rgbd_frontend import RgbdFrontEnd
from slot_companion.localization.visual_odometry import VisualOdometry, VoParams
from slot_companion.perception.frames import Frame, Intrinsics

CFG = load_config([])


def _frames(scenario: str, times, seed: int = 0):
    from sitl.scenario import load_scenario

    cam = load_scenario(scenario).make_camera(np.random.default_rng(seed))
    intr = Intrinsics.from_config(CFG.camera)
    for t in times:
        p, R_w_b, tilt = orbit_pose(t)
        R = R_w_b @ gimbal_rotation([tilt], ["tilt"])
        rgb, depth = cam.render(p, R, t)
        yield Frame(t, intr, rgb, depth), p, R


def test_first_frame_defines_the_pose_and_tracking_follows_the_camera():
    vo = VisualOdometry.from_config(CFG)
    errs = []
    for k, (frame, p, R) in enumerate(_frames("textured", np.arange(0, 2.0, 1 / 15))):
        if k == 0:
            vo.reset(frame.t_s, p, R)
        est = vo.step(frame, R)
        assert not est.lost
        assert est.n_inliers >= CFG.perception.vo_min_inliers
        errs.append(np.linalg.norm(est.p_w_m - p))
        assert rotation_angle(est.R_w_c.T @ R) < 0.01
        assert np.all(np.isfinite(est.cov_6)) and np.all(np.linalg.eigvalsh(est.cov_6) >= -1e-12)
    assert max(errs) < 0.02  # 2 s of flight, ~0.6 m travelled
    assert est.v_w_m_s is not None and np.all(np.isfinite(est.v_w_m_s))
    assert 0 < est.quality_pct <= 100 and est.reset_counter == 1


def test_lost_on_blank_frames_then_recovers_with_grown_covariance():
    vo = VisualOdometry.from_config(CFG)
    frames = list(_frames("textured", np.arange(0, 1.4, 1 / 15)))
    intr = frames[0][0].intrinsics
    vo.reset(0.0, frames[0][1], frames[0][2])
    for frame, _, R in frames[:5]:
        est = vo.step(frame, R)
    std_tracking = np.sqrt(np.diag(est.cov_6)[:3]).max()
    rng = np.random.default_rng(0)
    for k in range(6):  # white wall with sensor noise: no corners, no pose
        t = frames[4][0].t_s + (k + 1) / 15
        rgb = np.clip(250 + rng.normal(0, 2, (480, 640, 3)), 0, 255).astype(np.uint8)
        est = vo.step(Frame(t, intr, rgb, np.full((480, 640), 1500, np.uint16)), frames[4][2])
        assert est.lost and est.quality_pct == 0 and est.v_w_m_s is None
    assert np.sqrt(np.diag(est.cov_6)[:3]).max() > 5 * std_tracking
    # texture again: a new keyframe at the held pose, then tracking resumes
    results = [vo.step(f, R) for f, _, R in frames[12:]]
    assert results[0].lost and results[0].reset_counter == est.reset_counter + 1  # re-anchored: a reset
    assert not results[-1].lost and results[-1].n_inliers >= CFG.perception.vo_min_inliers


def test_front_end_anchor_moves_the_pose_and_its_covariance_rigidly():
    """The one front end (VO: world anchor, VIO: keyframe-camera anchor): the same tracks, and the
    anchored pose / covariance is the keyframe-relative one moved by the anchor (rotation A, offset a)."""
    prm = VoParams.from_config(CFG)
    own, world = RgbdFrontEnd(prm), RgbdFrontEnd(prm)
    A, a = euler_to_rot(0.3, -0.2, 1.1) @ R_CV_C.T, np.array([1.0, -2.0, 0.5])
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = A
    n_meas = 0
    for frame, _, _ in _frames("textured", np.arange(0, 1.0, 1 / 15)):
        m0, m1 = own.measure(frame), world.measure(frame)
        assert (m0.tracked, m0.n_tracked, m0.n_inliers) == (m1.tracked, m1.n_tracked, m1.n_inliers)
        if m0.tracked:
            n_meas += 1
            np.testing.assert_allclose(m1.R_a_cv, A @ m0.R_a_cv, atol=1e-9)
            np.testing.assert_allclose(m1.p_a_m, A @ m0.p_a_m + a, atol=1e-9)
            np.testing.assert_allclose(m1.cov_6, B @ m0.cov_6 @ B.T, rtol=1e-6, atol=1e-15)
            np.testing.assert_allclose(world.landmarks_a_m, own.landmarks_a_m @ A.T + a, atol=1e-9)
        assert own.update_keyframe(frame, m0) == world.update_keyframe(frame, m1, (), A, a)
    assert n_meas >= 10 and own.keyframe_id == world.keyframe_id >= 1


def test_bad_inputs():
    vo = VisualOdometry.from_config(CFG)
    frame, p, R = next(_frames("textured", [0.0]))
    with pytest.raises(ValueError, match="depth"):
        vo.step(Frame(0.0, frame.intrinsics, frame.rgb, None))
    # a NaN / non-rotation attitude prior is ignored, not propagated
    est = vo.step(frame, np.full((3, 3), np.nan))
    assert np.all(np.isfinite(est.p_w_m)) and np.all(np.isfinite(est.R_w_c))


@pytest.mark.slow
def test_show_textured_flight_ate_within_3cm_and_featureless_fails_honestly():
    """Issue 6 Show: 30 s seeded SITL flight (15 Hz render) - textured ATE <= 3 cm; 90 % white: lost / 3x worse."""
    good = run_perception(CFG, "textured", 15.0, 30.0, seed=0)
    ate_good = ate_rmse(good.p_vo_w_m, good.p_true_w_m)
    assert good.lost.mean() == 0.0
    assert ate_good <= 0.03, ate_good
    assert good.n_objects > 0.9 * len(good.t_s)  # the object was in view and excluded from the features
    assert good.n_map > 100

    bad = run_perception(CFG, "featureless", 15.0, 30.0, seed=0)
    ate_bad = ate_rmse(bad.p_vo_w_m, bad.p_true_w_m)
    assert bad.lost.mean() > 0.5  # tracking declared lost ...
    assert ate_bad >= 3.0 * ate_good  # ... and the error is really larger
    assert bad.pos_std_m[-1] > 10 * good.pos_std_m[-1]  # the covariance says so too
