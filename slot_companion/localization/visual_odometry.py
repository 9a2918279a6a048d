"""RGB-D visual odometry: frame-to-keyframe KLT tracks + depth, PnP with RANSAC, attitude prior.

The front end is :class:`~slot_companion.localization.rgbd_frontend.RgbdFrontEnd` (shared with
the visual-inertial estimator): each keyframe stores Shi-Tomasi corners with depth as 3D
landmarks, anchored in the world at the keyframe's estimated pose; every new frame tracks them
with pyramidal Lucas-Kanade (forward-backward check) and solves its pose against them with
``cv2.solvePnPRansac`` + LM. When fewer than ``vo_keyframe_min_tracked`` inliers remain, the
frame becomes the next keyframe (after the attitude fusion below, at the fused pose).

Uncertainty: the pose relative to the keyframe gets the covariance of the PnP least-squares
problem (pixel noise from the inlier residuals); it adds to the keyframe's own covariance,
carried over from the frame it was taken at, so the error budget grows with every keyframe, as
the real error does. The autopilot's attitude (IMU/AHRS; camera attitude = body attitude times
the gimbal rotation) enters as a Kalman measurement of the rotation with std
``vo_attitude_prior_std_rad`` (tilt, yaw); the position moves with it through the pose
correlation. This keeps tilt from drifting without pretending the autopilot knows the position.

Lost: fewer than ``vo_min_inliers`` PnP inliers (e.g. over featureless ground). Then the
position is held at its last estimate with a covariance that grows by ``vo_lost_pos_psd_m2_s``
per second, the attitude follows the prior, and every frame tries to start a new keyframe from
the held pose. The estimate carries ``lost = True`` while this lasts; its error is real. A new
keyframe after a loss bumps ``reset_counter`` (the VO frame has moved against the world, which
the autopilot's EKF must be told through ODOMETRY.reset_counter).

Frames: world ENU; the pose is the camera's (p_C = p_b, eq. (2)); q_wc maps paper camera-frame
vectors (optical axis +x) into the world. Covariance order: [position (m), rotation (rad, small
angles about the world axes, R = exp(dtheta) R_hat)]. The core is pure: time comes with the
frame, nothing sleeps or reads a clock.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..geometry import R_CV_C, gimbal_rotation, is_rotation, rot_to_quat, skew
from ..perception.features import Box
from ..perception.frames import Frame
from .rgbd_frontend import RgbdFrontEnd, VoParams

__all__ = ["VisualOdometry", "VoEstimate", "VoParams"]

_VEL_WINDOW_S = 0.2


@dataclass(frozen=True)
class VoEstimate:
    """One VO output.

    ``p_w_m`` camera position (m, world); ``R_w_c`` camera-to-world (paper camera frame);
    ``v_w_m_s`` world velocity over the last ~0.2 s (None when lost or just started); ``cov_6``
    6x6 covariance of [position (m), world rotation (rad)]; ``cov_v`` 3x3 velocity covariance;
    ``n_inliers`` PnP inliers (the tracking-quality figure), ``n_tracked`` tracks before RANSAC;
    ``quality_pct`` 0..100 (0 when lost, 100 at 2 x ``keyframe_min_tracked`` inliers);
    ``lost`` no pose from vision this frame; ``points_w_m`` inlier landmarks in the world (m);
    ``inertial`` the pose is carried by the IMU through frames without vision (the VIO's): while lost it
    is still an estimate, with the covariance of its coasting, ``coast_s`` s after its last vision fix.
    """

    t_s: float
    p_w_m: np.ndarray
    R_w_c: np.ndarray
    v_w_m_s: np.ndarray | None
    cov_6: np.ndarray
    cov_v: np.ndarray | None
    n_inliers: int
    n_tracked: int
    lost: bool
    reset_counter: int
    keyframe_id: int
    quality_pct: int
    points_w_m: np.ndarray = field(repr=False)
    inertial: bool = False
    coast_s: float = 0.0

    @property
    def q_wc(self) -> np.ndarray:
        """Camera attitude quaternion (w, x, y, z), paper camera frame to world."""
        return rot_to_quat(self.R_w_c)

    def R_w_b(self, gimbal_theta_rad: Sequence[float], axes: Sequence[str]) -> np.ndarray:
        """Body attitude R_W^b = R_W^C (R_C^b)^T for the gimbal angles the frame was taken at."""
        return self.R_w_c @ gimbal_rotation(gimbal_theta_rad, axes).T


def _exp(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def _log(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, float))[0].reshape(3)


class VisualOdometry:
    """Frame-to-keyframe RGB-D odometry. Call :meth:`reset` to set the start pose, then :meth:`step`."""

    def __init__(self, params: VoParams) -> None:
        self.params = params
        self.front = RgbdFrontEnd(params)
        self.reset_counter = -1
        self.reset(0.0, np.zeros(3), np.eye(3))

    @classmethod
    def from_config(cls, cfg) -> VisualOdometry:
        return cls(VoParams.from_config(cfg))

    # ------------------------------------------------------------------------------ state
    def reset(self, t_s: float, p_w_m: np.ndarray, R_w_c: np.ndarray, cov_6: np.ndarray | None = None) -> None:
        """Start over at pose (p_w_m, R_w_c) at time t_s; drops the keyframe, bumps ``reset_counter``."""
        self.reset_counter += 1
        self._t_s = float(t_s)
        self._p_w = np.asarray(p_w_m, float).reshape(3).copy()
        self._R_w_cv = np.asarray(R_w_c, float) @ R_CV_C.T  # OpenCV camera frame -> world
        self._cov = np.zeros((6, 6)) if cov_6 is None else np.asarray(cov_6, float).copy()
        self.front.reset()  # keyframes are anchored in the world at (p_w, R_w_cv) when taken
        self._kf_p_w = self._p_w.copy()  # the keyframe's world position (m) and 6x6 covariance
        self._kf_cov = self._cov.copy()
        self._lost = False
        self._initialized = False
        self._cov_rel_p: np.ndarray | None = None
        self._hist: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    # ------------------------------------------------------------------------------ step
    def step(
        self, frame: Frame, R_w_c_prior: np.ndarray | None = None, exclude_boxes: Sequence[Box] = ()
    ) -> VoEstimate:
        """Process one RGB-D frame taken at ``frame.t_s``.

        ``R_w_c_prior``: the autopilot's camera attitude at the frame time (body attitude times
        gimbal rotation, paper camera frame to world), or None. ``exclude_boxes``: image regions
        of moving objects, whose pixels neither make nor keep landmarks.
        """
        if frame.depth_mm is None:
            raise ValueError("visual odometry needs depth (an RGB-D frame)")
        prm = self.params
        first, self._initialized = not self._initialized, True
        dt = max(frame.t_s - self._t_s, 0.0)
        self._t_s = frame.t_s
        prior = None  # a malformed prior (NaN, not a rotation) is ignored
        if R_w_c_prior is not None:
            Rp = np.asarray(R_w_c_prior, float)
            if Rp.shape == (3, 3) and np.all(np.isfinite(Rp)) and is_rotation(Rp, 1e-3):
                U, _, Vt = np.linalg.svd(Rp)  # re-orthonormalize (float32 / rounded inputs)
                prior = (U @ Vt) @ R_CV_C.T
        m = self.front.measure(frame, exclude_boxes)  # the pose against the world-anchored keyframe
        tracked = m.tracked
        n_inl, inlier_w = m.n_inliers, np.zeros((0, 3))
        if tracked:
            self._apply(m.R_a_cv, m.p_a_m, m.cov_6)
            inlier_w = self.front.landmarks_a_m
        else:  # dead reckoning: hold the position, grow its uncertainty
            self._cov[:3, :3] += np.eye(3) * prm.lost_pos_psd_m2_s * dt
            self._cov_rel_p = None
        if prior is not None:
            self._fuse_attitude(prior, full=not tracked)
        if self.front.update_keyframe(frame, m, exclude_boxes, self._R_w_cv, self._p_w):
            self._kf_p_w, self._kf_cov = self._p_w.copy(), self._cov.copy()
            if first:  # the first frame after a reset defines the start pose
                inlier_w = self.front.landmarks_a_m
                n_inl, tracked = len(inlier_w), True
            elif not tracked:  # re-anchored at a dead-reckoned pose: a jump for the EKF
                self.reset_counter += 1
        self._lost = not tracked
        v, cov_v = self._velocity(frame.t_s)
        q = 0 if self._lost else int(100.0 * min(1.0, n_inl / (2.0 * prm.keyframe_min_tracked)))
        return VoEstimate(
            t_s=frame.t_s, p_w_m=self._p_w.copy(), R_w_c=self._R_w_cv @ R_CV_C, v_w_m_s=v,
            cov_6=0.5 * (self._cov + self._cov.T), cov_v=cov_v, n_inliers=n_inl, n_tracked=m.n_tracked,
            lost=self._lost, reset_counter=self.reset_counter, keyframe_id=self.front.keyframe_id,
            quality_pct=q, points_w_m=inlier_w,
        )  # fmt: skip

    # ------------------------------------------------------------------------------ internals
    def _apply(self, R_w_cv: np.ndarray, p_w: np.ndarray, cov_rel: np.ndarray) -> None:
        """The measured world pose; covariance = the keyframe's, moved along the lever arm, + the PnP's."""
        self._R_w_cv, self._p_w = R_w_cv, p_w
        A = np.eye(6)
        A[:3, 3:] = -skew(self._p_w - self._kf_p_w)
        self._cov = A @ self._kf_cov @ A.T + cov_rel
        self._cov_rel_p = cov_rel[:3, :3]

    def _fuse_attitude(self, R_w_cv_prior: np.ndarray, full: bool) -> None:
        """Kalman update of the pose with the prior's rotation (world small angles)."""
        sx, sz = self.params.attitude_prior_std_rad
        Rp = np.diag([sx**2, sx**2, sz**2])
        if full:  # lost: the attitude is the prior's; the position keeps its own uncertainty
            self._R_w_cv = R_w_cv_prior.copy()
            self._cov[3:, :] = 0.0
            self._cov[:, 3:] = 0.0
            self._cov[3:, 3:] = Rp
            return
        innov = _log(R_w_cv_prior @ self._R_w_cv.T)
        P = self._cov
        S = P[3:, 3:] + Rp
        Kg = P[:, 3:] @ np.linalg.inv(S)
        dx = Kg @ innov
        self._p_w = self._p_w + dx[:3]
        self._R_w_cv = _exp(dx[3:]) @ self._R_w_cv
        self._cov = P - Kg @ P[3:, :]

    def _velocity(self, t_s: float) -> tuple[np.ndarray | None, np.ndarray | None]:
        """World velocity (m/s) from the pose over the last ~0.2 s and its covariance; None when lost."""
        if self._lost or self._cov_rel_p is None:
            self._hist.clear()
            return None, None
        self._hist.append((t_s, self._p_w.copy(), self._cov_rel_p))
        while len(self._hist) > 2 and t_s - self._hist[1][0] >= _VEL_WINDOW_S:
            self._hist.popleft()
        t0, p0, c0 = self._hist[0]
        if t_s - t0 <= 1e-6:
            return None, None
        dt = t_s - t0
        return (self._p_w - p0) / dt, (self._cov_rel_p + c0) / dt**2
