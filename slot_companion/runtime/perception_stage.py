"""The perception stage: one camera frame -> an immutable :class:`PerceptionSnapshot`, off the control path.

For each frame (camera rate, its own worker in the daemon; at the frame instant in lockstep): the object
measurement z, V ((5a), (6)) with the camera attitude of the vehicle state at the frame; visual odometry
(the object's image region excluded; started at the first frame from that pose), or with
``runtime.vision_estimator: vio`` the visual-inertial estimator fed the IMU samples up to the frame
(started at the first frame from the vehicle state, then on its own); VO / VIO inlier landmarks ->
the feature map, in the frame the planners fly in (with ``state_source: autopilot`` each frame's
landmarks are placed relative to the autopilot's camera pose, so that VO drift does not move the map).

The snapshot carries everything the control cycle needs from the frame, stamped with the frame time:
the measurement with the camera pose it was taken from (the camera position of the selected state
source), the VO estimate and a copy of the feature map. The stage's own objects (detector, VO, map)
are touched only by :meth:`PerceptionStage.process`, so that it can run in another thread than the
control cycle. Frames: world ENU, body FLU, paper camera (optical axis +x).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import Config
from ..geometry import gimbal_rotation, quat_to_rot
from ..localization.vio import VioEstimate, VisualInertialOdometry
from ..localization.visual_odometry import VisualOdometry, VoEstimate
from ..perception.feature_map import FeatureMap
from ..perception.frames import Frame
from ..perception.object_detector import ObjectPerception

#: s, the VO starts only on a frame this close to the state it is given (the state carried back by its velocity:
#: ~2 mm at 2 m/s^2 over 0.05 s); a perception process behind its camera waits for a fresher frame
VO_START_MAX_GAP_S = 0.1


@dataclass(frozen=True)
class ObjectObservation:
    """One object measurement: z (m, camera frame), V (m^2), the camera rotation R_w_c and position (m, world).

    With the camera position from the visual estimate (``runtime.state_source: vision``), V also holds that
    position's covariance (rotated into the camera frame): p_C + R_w_c z is the measured object position."""

    z_c_m: np.ndarray
    V_c_m2: np.ndarray
    R_w_c: np.ndarray
    p_cam_w_m: np.ndarray
    range_m: float


@dataclass(frozen=True)
class PerceptionSnapshot:
    """What one frame gave, stamped with the frame time ``t_s`` (s, the caller's clock)."""

    t_s: float
    observation: ObjectObservation | None
    vo: VoEstimate | None
    features_w_m: np.ndarray  # (n, 3) the feature map after this frame (a copy)
    info: dict = field(default_factory=dict)  # t_s, detected, range_m, error (JSON-able)
    errors: int = 0  # perception errors in this frame
    process_s: float = 0.0  # wall time of the perception work (s)


def _position_at_frame(pos_w_m, vel_w_m_s, frame_t_s: float, state_t_s: float | None) -> np.ndarray:
    """The vehicle's position (m, world) at the frame: the state's, carried by its velocity over frame time -
    state time (clipped to +-VO_START_MAX_GAP_S; not carried without a state time or velocity). The state a
    frame is perceived with is the newest the control loop shared, stamped at another time than the frame (the
    camera's latency, a busy control worker): 50 ms at 2 m/s put the camera 10 cm off, 3.5 lateral standard
    deviations of the object measurement at 2 m (e_beta 4e-4), a bias that the filter's gate then rejects."""
    p = np.asarray(pos_w_m, float)
    if state_t_s is None or vel_w_m_s is None or not (math.isfinite(frame_t_s) and math.isfinite(state_t_s)):
        return p
    dt = float(np.clip(frame_t_s - state_t_s, -VO_START_MAX_GAP_S, VO_START_MAX_GAP_S))
    return p + np.asarray(vel_w_m_s, float) * dt


class PerceptionStage:
    def __init__(self, config: Config) -> None:
        self.cfg = config
        self.axes = config.gimbal.axes
        self.detector = ObjectPerception.from_config(config)
        self.feature_map = FeatureMap.from_config(config.perception)
        self.reset()

    def reset(self) -> None:
        """Forget the map, the VO and the detector's state (call from the thread that runs :meth:`process`)."""
        self.feature_map.clear()
        self.detector.detector.reset()
        self.vo = VisualOdometry.from_config(self.cfg)
        self.vio = VisualInertialOdometry.from_config(self.cfg) if self.cfg.runtime.vision_estimator == "vio" else None
        self._vo_started = False

    def process(self, frame: Frame, pos_w_m: np.ndarray, q_wb: np.ndarray, gimbal_rad: np.ndarray, imu=(),
                vel_w_m_s=None, state_t_s: float | None = None,
                pose_known: bool = True) -> PerceptionSnapshot:  # fmt: skip
        """Perceive ``frame`` taken with the vehicle at ``pos_w_m`` (m, world), attitude ``q_wb`` and gimbal
        joint angles ``gimbal_rad`` (the vehicle state at the frame; finite, checked by the caller).
        ``imu``: the IMU samples since the previous frame, up to this one (objects with ``t_s``,
        ``gyro_rad_s``, ``accel_m_s2``, body FLU), for ``vision_estimator: vio``; ``vel_w_m_s`` the
        vehicle's velocity (m/s, world), which starts the VIO at ``state_t_s``, the time of that state on the
        frame clock (None: the frame's own; a perception process behind its camera gets a newer state than
        the frame, and a VIO started at the frame's time with it started 1 m/s off through a takeoff).
        ``pose_known`` False (the state too far from the frame): no object measurement and no map insert from this
        frame, ``info["stale_pose"]`` set; the VO / VIO step as usual."""
        c0 = time.perf_counter()
        p_frame = _position_at_frame(pos_w_m, vel_w_m_s, frame.t_s, state_t_s)
        R_b_c = gimbal_rotation(gimbal_rad, self.axes)
        R_w_c = quat_to_rot(q_wb) @ R_b_c
        info: dict = {"t_s": _f(frame.t_s), "detected": False}
        errors = 0
        meas = None
        if not pose_known:
            info["stale_pose"] = True
        try:
            meas = self.detector.measure(frame, R_w_c) if pose_known else None
        except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
            errors += 1
            info["error"] = f"object perception: {exc}"
        vo_est = None
        if frame.depth_mm is not None and self.vio is not None:
            try:
                vo_est = self._vio_step(frame, pos_w_m, q_wb, R_b_c, imu, vel_w_m_s, state_t_s,
                                        () if meas is None else (meas.bbox_px,))  # fmt: skip
                if pose_known and vo_est is not None and not vo_est.lost and len(vo_est.points_w_m):
                    self.feature_map.insert(self._map_frame(vo_est, p_frame, R_w_c), frame.t_s)
            except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
                errors += 1
                info["error"] = f"visual-inertial odometry: {exc}"
        elif frame.depth_mm is not None:
            try:
                if not self._vo_started:
                    self._start_vo(frame, p_frame, R_w_c, state_t_s)
                if self._vo_started:
                    vo_est = self.vo.step(frame, R_w_c, exclude_boxes=() if meas is None else (meas.bbox_px,))
                if pose_known and vo_est is not None and not vo_est.lost and len(vo_est.points_w_m):
                    self.feature_map.insert(self._map_frame(vo_est, p_frame, R_w_c), frame.t_s)
            except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
                errors += 1
                info["error"] = f"visual odometry: {exc}"
        obs = None
        if meas is not None:
            info["detected"] = True
            info["range_m"] = _f(meas.range_m)
            info["bbox_px"] = [int(v) for v in meas.bbox_px]  # (u0, v0, u1, v1) of the detection, px
            use_vo = (self.cfg.runtime.state_source == "vision" and vo_est is not None and not vo_est.lost
                      and vo_est.t_s == frame.t_s)  # fmt: skip
            p_cam, V_c = p_frame, meas.V_c_m2
            if use_vo:  # measured from the visual estimate's camera position: its error is the measurement's too
                p_cam = vo_est.p_w_m
                cov_p = np.asarray(vo_est.cov_6, float)[:3, :3]
                if np.all(np.isfinite(cov_p)):
                    V_c = V_c + R_w_c.T @ (0.5 * (cov_p + cov_p.T)) @ R_w_c
            obs = ObjectObservation(meas.z_c_m, V_c, R_w_c, p_cam, float(meas.range_m))
        feats = self.feature_map.points_w_m()
        if self.vio is not None:
            info["vio_imu_rejected"], info["vio_imu_gaps"] = self.vio.n_rejected_imu, self.vio.n_imu_gaps
            info["vio_gated"] = self.vio.n_gated  # vision measurements the VIO's gate refused so far
        return PerceptionSnapshot(float(frame.t_s), obs, vo_est, np.array(feats, copy=True), info, errors,
                                  time.perf_counter() - c0)  # fmt: skip

    def _map_frame(self, est: VoEstimate, pos_w_m: np.ndarray, R_w_c: np.ndarray) -> np.ndarray:
        """The estimate's landmarks in the frame the planners fly in: as estimated with ``state_source:
        vision``; else placed relative to the autopilot's camera pose, so that drift does not move the map."""
        pts = est.points_w_m
        if self.cfg.runtime.state_source != "vision":
            pts = pos_w_m + ((pts - est.p_w_m) @ est.R_w_c) @ R_w_c.T
        return pts

    def _start_vo(self, frame, p_frame_w_m, R_w_c, state_t_s) -> None:
        """Start the VO at ``frame`` from the vehicle's position at it (``_position_at_frame``: the state's, carried
        by its velocity), when the state is at most ``VO_START_MAX_GAP_S`` from the frame; a frame further from
        the state waits for a fresher one."""
        if state_t_s is not None and abs(float(state_t_s) - float(frame.t_s)) > VO_START_MAX_GAP_S:
            return
        self.vo.reset(frame.t_s, p_frame_w_m, R_w_c)
        self._vo_started = True

    def _vio_step(self, frame, pos_w_m, q_wb, R_b_c, imu, vel_w_m_s, state_t_s, boxes) -> VoEstimate | None:
        """Feed the IMU samples then the frame to the VIO (started at the first frame from the given state, at
        the state's time); its estimate as a :class:`VoEstimate` of the camera (eq. (2): camera position = body
        position)."""
        vio = self.vio
        if not vio.initialized:
            v0 = np.zeros(3) if vel_w_m_s is None else np.asarray(vel_w_m_s, float)
            t0 = frame.t_s if state_t_s is None else max(float(frame.t_s), float(state_t_s))
            vio.initialize(t0, pos_w_m, q_wb, v0)
            imu = [s_ for s_ in imu if s_.t_s > t0]  # samples before the start are not the VIO's
        for s_ in imu:
            vio.imu(s_.t_s, s_.gyro_rad_s, s_.accel_m_s2)
        est = vio.frame(frame, R_b_c, exclude_boxes=boxes)
        return None if est is None else vio_as_vo(est, R_b_c)


def vio_as_vo(est: VioEstimate, R_b_c: np.ndarray) -> VoEstimate:
    """A VIO estimate in the VO's terms (camera pose, [p, theta] covariance), for the rest of the pipeline."""
    P = est.cov_15
    idx = np.r_[0:3, 6:9]
    return VoEstimate(
        t_s=float(est.t_s), p_w_m=np.asarray(est.p_w_m, float), R_w_c=quat_to_rot(est.q_wb) @ R_b_c,
        v_w_m_s=np.asarray(est.v_w_m_s, float), cov_6=P[np.ix_(idx, idx)], cov_v=P[3:6, 3:6],
        n_inliers=int(est.n_inliers), n_tracked=int(est.n_inliers), lost=bool(est.lost),
        reset_counter=int(est.reset_counter), keyframe_id=int(est.keyframe_id), quality_pct=int(est.quality_pct),
        points_w_m=np.asarray(est.landmarks_w_m, float).reshape(-1, 3), inertial=True, coast_s=float(est.coast_s),
    )  # fmt: skip


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None
