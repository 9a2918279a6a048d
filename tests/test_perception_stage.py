"""The perception stage (runtime.perception_stage.PerceptionStage): the camera pose a frame is measured from."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from slot_companion.config import load_config
from slot_companion.runtime.perception_stage import VO_START_MAX_GAP_S, PerceptionStage


def _stage_and_frame():
    stage = PerceptionStage(load_config([]))
    meas = SimpleNamespace(z_c_m=np.array([2.0, 0.0, 0.0]), V_c_m2=np.eye(3) * 1e-3, range_m=2.0,
                           bbox_px=(300, 220, 340, 260))  # fmt: skip
    stage.detector.measure = lambda frame, R_w_c: meas
    return stage, SimpleNamespace(t_s=10.0, depth_mm=None)


def test_the_object_is_measured_from_the_camera_at_the_frame_not_at_the_state():
    """A state stamped 40 ms after the frame, the vehicle at 2 m/s: the observation's camera position is the
    state's carried back 8 cm by the velocity (the filter sees the bias otherwise); without a state time (a
    synchronous caller: the state is the frame's) or beyond VO_START_MAX_GAP_S it is not carried further."""
    stage, frame = _stage_and_frame()
    pos, vel, q = np.array([1.0, 2.0, 1.5]), np.array([2.0, 0.0, -0.5]), np.array([1.0, 0.0, 0.0, 0.0])
    snap = stage.process(frame, pos, q, np.array([0.3]), vel_w_m_s=vel, state_t_s=10.04)
    np.testing.assert_allclose(snap.observation.p_cam_w_m, pos - 0.04 * vel, atol=1e-12)
    snap = stage.process(frame, pos, q, np.array([0.3]), vel_w_m_s=vel)
    np.testing.assert_allclose(snap.observation.p_cam_w_m, pos)
    snap = stage.process(frame, pos, q, np.array([0.3]), vel_w_m_s=vel, state_t_s=11.0)
    np.testing.assert_allclose(snap.observation.p_cam_w_m, pos - VO_START_MAX_GAP_S * vel, atol=1e-12)


def test_a_frame_too_far_from_the_vehicle_state_gives_no_object_measurement_and_is_counted():
    """The perception process marks a frame whose state is more than FRAME_STATE_MAX_DT_S away (its camera pose is
    not known), either way: no object measurement from it; the control loop counts it as ``frames_stale``."""
    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.perception_worker import FRAME_STATE_MAX_DT_S, stale_frame
    from slot_companion.runtime.scheduler import ControlLoop

    assert not stale_frame(10.0, 10.0 + 0.9 * FRAME_STATE_MAX_DT_S)
    assert stale_frame(10.0, 10.0 + 1.1 * FRAME_STATE_MAX_DT_S) and stale_frame(10.0, 10.0 - 1.1 * FRAME_STATE_MAX_DT_S)
    assert not stale_frame(10.0, None)  # the state's time unknown: perceived, as before
    stage, frame = _stage_and_frame()
    pos, q = np.array([1.0, 2.0, 1.5]), np.array([1.0, 0.0, 0.0, 0.0])
    snap = stage.process(frame, pos, q, np.array([0.3]), state_t_s=10.3, pose_known=False)
    assert snap.observation is None and snap.info["stale_pose"] and not snap.info["detected"]
    counters = Counters()
    loop = ControlLoop(load_config([]), None, SimpleNamespace(), None, None, counters, lambda: 0.0, 0.0)
    loop._on_perception("snapshot", snap)
    loop._on_perception("snapshot", stage.process(frame, pos, q, np.array([0.3]), state_t_s=10.0))
    assert counters.frames_stale == 1 and counters.frames == 2 and len(loop.snapshots) == 2
    assert loop.snapshots[1].observation is not None
    loop._on_perception("stale", "+0.300 s")  # without the VIO the process does not perceive it at all
    assert counters.frames_stale == 2 and counters.frames == 2
    loop.close()


def test_the_vo_starts_at_the_vehicle_position_at_its_frame_and_waits_for_a_state_near_it():
    """The VO's start: the state's position carried to the frame by the velocity; a state more than
    VO_START_MAX_GAP_S from the frame starts nothing (the next frame, with a fresher state, does)."""
    stage, _ = _stage_and_frame()
    starts = []
    stage.vo.reset = lambda t_s, p, R: starts.append((t_s, np.array(p)))
    stage.vo.step = lambda *a, **k: None
    frame = SimpleNamespace(t_s=10.0, depth_mm=np.zeros((2, 2), np.uint16))
    pos, vel, q = np.array([1.0, 2.0, 1.5]), np.array([2.0, 0.0, -0.5]), np.array([1.0, 0.0, 0.0, 0.0])
    stage.process(frame, pos, q, np.array([0.3]), vel_w_m_s=vel, state_t_s=10.0 + 1.5 * VO_START_MAX_GAP_S)
    assert not starts and not stage._vo_started
    stage.process(frame, pos, q, np.array([0.3]), vel_w_m_s=vel, state_t_s=10.05)
    assert len(starts) == 1 and starts[0][0] == 10.0
    np.testing.assert_allclose(starts[0][1], pos - 0.05 * vel, atol=1e-12)


def test_measured_from_the_visual_estimate_the_object_carries_its_position_covariance():
    """With ``state_source: vision`` the object is measured from the VO's camera position, and V adds that
    position's covariance (rotated into the camera frame); with the autopilot's state V is the detector's alone."""
    cov_p = np.diag([4e-4, 1e-4, 9e-4])
    est = SimpleNamespace(t_s=10.0, p_w_m=np.array([1.1, 2.0, 1.4]), cov_6=np.diag([*np.diag(cov_p), 1e-4, 1e-4, 1e-4]),
                          lost=False, points_w_m=np.zeros((0, 3)))  # fmt: skip
    pos, q, gimbal = np.array([1.0, 2.0, 1.5]), np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.3])
    frame = SimpleNamespace(t_s=10.0, depth_mm=np.zeros((2, 2), np.uint16))
    for source in ("vision", "autopilot"):
        cfg = load_config([], [f"runtime.state_source={source}", "runtime.vision_estimator=vo"])  # the VO path
        stage = PerceptionStage(cfg)
        meas = SimpleNamespace(z_c_m=np.array([2.0, 0.0, 0.0]), V_c_m2=np.eye(3) * 1e-3, range_m=2.0,
                               bbox_px=(300, 220, 340, 260))  # fmt: skip
        stage.detector.measure = lambda frame, R_w_c, meas=meas: meas
        stage.vo.reset = lambda *a: None
        stage.vo.step = lambda *a, **k: est
        obs = stage.process(frame, pos, q, gimbal, state_t_s=10.0).observation
        if source == "vision":
            np.testing.assert_allclose(obs.p_cam_w_m, est.p_w_m)
            np.testing.assert_allclose(obs.R_w_c @ (obs.V_c_m2 - meas.V_c_m2) @ obs.R_w_c.T, cov_p, atol=1e-15)
        else:
            np.testing.assert_allclose(obs.p_cam_w_m, pos)
            np.testing.assert_array_equal(obs.V_c_m2, meas.V_c_m2)
