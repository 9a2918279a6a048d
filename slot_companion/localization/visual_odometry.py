"""RGB-D visual odometry: frame-to-keyframe KLT tracks + depth, PnP with RANSAC, attitude prior.

Each keyframe stores Shi-Tomasi corners with depth as 3D landmarks in its own camera frame.
Every new frame tracks those corners from the previous frame with pyramidal Lucas-Kanade (with
a forward-backward check), solves the camera pose against the keyframe's landmarks with
``cv2.solvePnPRansac`` and refines it on the inliers. When fewer than
``vo_keyframe_min_tracked`` inliers remain, the frame becomes the next keyframe.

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
from ..perception.features import Box, exclusion_mask, extract_features
from ..perception.frames import Frame

_LK_WIN = (9, 9)
_LK_LEVELS = 3
_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
_FB_MAX_PX = 1.0  # forward-backward tracking error above which a track is dropped
_RANSAC_ITERS = 100
_MIN_PIXEL_STD = 0.2  # px, floor of the pixel noise used for the pose covariance
_VEL_WINDOW_S = 0.2


@dataclass(frozen=True)
class VoParams:
    """Parameters of :class:`VisualOdometry` (see ``perception`` in default.yaml)."""

    max_corners: int = 300
    corner_quality: float = 0.01
    corner_min_distance_px: float = 8.0
    corner_min_eigenvalue: float = 1e-3
    depth_min_m: float = 0.25
    depth_max_m: float = 9.0
    min_inliers: int = 15
    ransac_reproj_px: float = 2.0
    keyframe_min_tracked: int = 80
    attitude_prior_std_rad: tuple[float, float] = (0.01, 0.03)
    lost_pos_psd_m2_s: float = 0.25

    @classmethod
    def from_config(cls, cfg) -> VoParams:
        """From a full :class:`slot_companion.config.Config`."""
        p, c = cfg.perception, cfg.camera
        return cls(
            max_corners=p.max_corners, corner_quality=p.corner_quality,
            corner_min_distance_px=p.corner_min_distance_px, corner_min_eigenvalue=p.corner_min_eigenvalue,
            depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m,
            min_inliers=p.vo_min_inliers, ransac_reproj_px=p.vo_ransac_reproj_px,
            keyframe_min_tracked=p.vo_keyframe_min_tracked,
            attitude_prior_std_rad=tuple(p.vo_attitude_prior_std_rad), lost_pos_psd_m2_s=p.vo_lost_pos_psd_m2_s,
        )  # fmt: skip


@dataclass(frozen=True)
class VoEstimate:
    """One VO output.

    ``p_w_m`` camera position (m, world); ``R_w_c`` camera-to-world (paper camera frame);
    ``v_w_m_s`` world velocity over the last ~0.2 s (None when lost or just started); ``cov_6``
    6x6 covariance of [position (m), world rotation (rad)]; ``cov_v`` 3x3 velocity covariance;
    ``n_inliers`` PnP inliers (the tracking-quality figure), ``n_tracked`` tracks before RANSAC;
    ``quality_pct`` 0..100 (0 when lost, 100 at 2 x ``keyframe_min_tracked`` inliers);
    ``lost`` no pose from vision this frame; ``points_w_m`` inlier landmarks in the world (m).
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

    @property
    def q_wc(self) -> np.ndarray:
        """Camera attitude quaternion (w, x, y, z), paper camera frame to world."""
        return rot_to_quat(self.R_w_c)

    def R_w_b(self, gimbal_theta_rad: Sequence[float], axes: Sequence[str]) -> np.ndarray:
        """Body attitude R_W^b = R_W^C (R_C^b)^T for the gimbal angles the frame was taken at."""
        return self.R_w_c @ gimbal_rotation(gimbal_theta_rad, axes).T


def _exp(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) skew matrices of the rows of v (N, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _log(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, float))[0].reshape(3)


class VisualOdometry:
    """Frame-to-keyframe RGB-D odometry. Call :meth:`reset` to set the start pose, then :meth:`step`."""

    def __init__(self, params: VoParams) -> None:
        self.params = params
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
        self._kf = None  # keyframe: dict(p_w, R_w_cv, cov, X_cv (N,3), X_w (N,3) landmarks in the world, id)
        self._kf_count = 0
        self._track_uv = np.zeros((0, 2), np.float32)
        self._track_idx = np.zeros(0, np.int64)
        self._prev_gray: np.ndarray | None = None
        self._rvec = np.zeros((3, 1))
        self._tvec = np.zeros((3, 1))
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
        gray = frame.gray
        K = frame.intrinsics.K
        n_inl, n_tracked, inlier_w = 0, 0, np.zeros((0, 3))
        tracked = False
        if self._kf is not None and len(self._track_idx) and self._prev_gray is not None:
            uv, idx = self._track(gray, frame, exclude_boxes)
            n_tracked = len(idx)
            res = self._solve(idx, uv, K) if n_tracked >= max(prm.min_inliers, 6) else None
            if res is not None:
                R_w_cv, p_w, inl, cov_rel = res
                self._apply(R_w_cv, p_w, cov_rel)
                self._track_uv, self._track_idx = uv[inl], idx[inl]
                n_inl = int(inl.sum())
                inlier_w = self._kf["X_w"][self._track_idx]
                tracked = True
        if not tracked:  # dead reckoning: hold the position, grow its uncertainty
            self._cov[:3, :3] += np.eye(3) * prm.lost_pos_psd_m2_s * dt
            self._cov_rel_p = None
        if prior is not None:
            self._fuse_attitude(prior, full=not tracked)
        self._prev_gray = gray
        if not tracked or n_inl < prm.keyframe_min_tracked:
            made = self._new_keyframe(frame, gray, exclude_boxes)
            if not made and not tracked:
                self._kf = None
            if made and first:  # the first frame after a reset defines the start pose
                n_inl, inlier_w = len(self._track_idx), self._kf["X_w"]
                tracked = True
            elif made and not tracked:  # re-anchored at a dead-reckoned pose: a jump for the EKF
                self.reset_counter += 1
        self._lost = not tracked
        v, cov_v = self._velocity(frame.t_s)
        q = 0 if self._lost else int(100.0 * min(1.0, n_inl / (2.0 * prm.keyframe_min_tracked)))
        return VoEstimate(
            t_s=frame.t_s, p_w_m=self._p_w.copy(), R_w_c=self._R_w_cv @ R_CV_C, v_w_m_s=v,
            cov_6=0.5 * (self._cov + self._cov.T), cov_v=cov_v, n_inliers=n_inl, n_tracked=n_tracked,
            lost=self._lost, reset_counter=self.reset_counter, keyframe_id=self._kf_count,
            quality_pct=q, points_w_m=inlier_w,
        )  # fmt: skip

    # ------------------------------------------------------------------------------ internals
    def _track(self, gray, frame: Frame, exclude_boxes: Sequence[Box]) -> tuple[np.ndarray, np.ndarray]:
        p0 = self._track_uv.reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev_gray, gray, p0, None, winSize=_LK_WIN, maxLevel=_LK_LEVELS,
                                             criteria=_LK_CRITERIA)  # fmt: skip
        p0b, stb, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev_gray, p1, None, winSize=_LK_WIN, maxLevel=_LK_LEVELS,
                                               criteria=_LK_CRITERIA)  # fmt: skip
        p1 = p1.reshape(-1, 2)
        ok = (st.reshape(-1) == 1) & (stb.reshape(-1) == 1)
        ok &= np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) < _FB_MAX_PX
        w, h = frame.intrinsics.width_px, frame.intrinsics.height_px
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        if exclude_boxes:
            mask = exclusion_mask((h, w), exclude_boxes)
            ui = np.clip(np.rint(p1[:, 0]).astype(int), 0, w - 1)
            vi = np.clip(np.rint(p1[:, 1]).astype(int), 0, h - 1)
            ok &= mask[vi, ui] > 0
        return p1[ok].astype(np.float32), self._track_idx[ok]

    def _solve(self, idx: np.ndarray, uv: np.ndarray, K: np.ndarray):
        """PnP RANSAC + LM refinement of keyframe landmarks ``idx`` seen at ``uv``.

        (R_w_cv, p_w, inlier mask, 6x6 covariance in world) or None.
        """
        prm = self.params
        X_cv = self._kf["X_cv"][idx]
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                X_cv, uv, K, None, self._rvec.copy(), self._tvec.copy(), useExtrinsicGuess=True,
                iterationsCount=_RANSAC_ITERS, reprojectionError=prm.ransac_reproj_px, confidence=0.999,
                flags=cv2.SOLVEPNP_SQPNP,
            )  # fmt: skip
        except cv2.error:
            return None
        if not ok or inl is None or len(inl) < max(prm.min_inliers, 6):
            return None
        mask = np.zeros(len(X_cv), bool)
        mask[inl.reshape(-1)] = True
        rvec, tvec = cv2.solvePnPRefineLM(X_cv[mask], uv[mask], K, None, rvec, tvec)
        R_ck = cv2.Rodrigues(rvec)[0]
        p = X_cv @ R_ck.T + tvec.reshape(3)
        z = p[:, 2]
        if not np.all(np.isfinite(p)):
            return None
        proj = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
        r = proj - uv
        mask = (z > 0) & (np.linalg.norm(r, axis=1) < prm.ransac_reproj_px)
        n = int(mask.sum())
        if n < max(prm.min_inliers, 6):
            return None
        self._rvec, self._tvec = rvec, tvec
        # covariance of the current pose (world position, world rotation), keyframe landmarks fixed
        sigma2 = max(float(np.sum(r[mask] ** 2)) / max(2 * n - 6, 1), _MIN_PIXEL_STD**2)
        pc, zc = p[mask], z[mask]
        fx, fy = K[0, 0], K[1, 1]
        Jpi = np.zeros((n, 2, 3))
        Jpi[:, 0, 0] = fx / zc
        Jpi[:, 0, 2] = -fx * pc[:, 0] / zc**2
        Jpi[:, 1, 1] = fy / zc
        Jpi[:, 1, 2] = -fy * pc[:, 1] / zc**2
        R_w_cv = self._kf["R_w_cv"] @ R_ck.T
        p_w = self._kf["p_w"] - R_w_cv @ tvec.reshape(3)
        X_w = self._kf["X_w"][idx[mask]]
        Rt = R_w_cv.T
        J = np.empty((n, 2, 6))
        J[:, :, :3] = Jpi @ (-Rt)
        J[:, :, 3:] = Jpi @ (Rt @ _skew_rows(X_w - p_w))
        J = J.reshape(-1, 6)
        info = J.T @ J / sigma2
        try:
            cov_rel = np.linalg.inv(info + 1e-12 * np.eye(6))
        except np.linalg.LinAlgError:
            return None
        return R_w_cv, p_w, mask, cov_rel

    def _apply(self, R_w_cv: np.ndarray, p_w: np.ndarray, cov_rel: np.ndarray) -> None:
        kf = self._kf
        self._R_w_cv, self._p_w = R_w_cv, p_w
        A = np.eye(6)
        A[:3, 3:] = -skew(self._p_w - kf["p_w"])
        self._cov = A @ kf["cov"] @ A.T + cov_rel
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

    def _new_keyframe(self, frame: Frame, gray: np.ndarray, exclude_boxes: Sequence[Box]) -> bool:
        """Make this frame the keyframe if it has enough corners with depth; keeps current tracks otherwise."""
        prm = self.params
        f = extract_features(
            gray, frame.depth_mm, frame.intrinsics, prm.max_corners, prm.corner_quality, prm.corner_min_distance_px,
            prm.corner_min_eigenvalue, (prm.depth_min_m, prm.depth_max_m), exclude_boxes,
        )  # fmt: skip
        if len(f) < prm.min_inliers:
            return False
        uv, X_cv = f.uv_px.astype(np.float32), f.p_cv_m
        self._kf_count += 1
        self._kf = {
            "p_w": self._p_w.copy(), "R_w_cv": self._R_w_cv.copy(), "cov": self._cov.copy(), "X_cv": X_cv,
            "X_w": X_cv @ self._R_w_cv.T + self._p_w, "id": self._kf_count,
        }  # fmt: skip
        self._track_uv = uv
        self._track_idx = np.arange(len(uv))
        self._rvec = np.zeros((3, 1))
        self._tvec = np.zeros((3, 1))
        return True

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
