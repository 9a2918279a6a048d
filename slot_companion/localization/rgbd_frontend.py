"""The RGB-D front end of :class:`VisualOdometry` and :class:`VisualInertialOdometry`: one implementation.

Each keyframe stores Shi-Tomasi corners with valid depth outside the object's boxes as 3D
landmarks. Every new frame tracks them from the previous frame with pyramidal Lucas-Kanade
(9x9, 3 levels, forward-backward check), solves the camera pose against the keyframe's
landmarks with ``cv2.solvePnPRansac`` (SQPnP) and refines it by LM on the inliers; the pose
covariance is that of the PnP least-squares problem (pixel noise from the inlier residuals,
landmarks held fixed). A new keyframe is due below ``keyframe_min_tracked`` inliers, when
tracking failed, or (optionally) after ``keyframe_max_travel_m`` of travel.

Two steps per frame, so that a consumer can update its state between them:
:meth:`RgbdFrontEnd.measure` (track + PnP), then :meth:`RgbdFrontEnd.update_keyframe` (a new
keyframe if due, *anchored* at the pose the consumer gives). The anchor is the frame the
keyframe's landmarks and the measured poses are expressed in: the world for the VO, which chains
keyframes, or the keyframe's own camera frame (the default) for the VIO, which clones the
keyframe pose into its filter. :meth:`RgbdFrontEnd.step` does both for the VIO and returns the
pose in the keyframe's paper camera frame.

Frames: OpenCV camera frame ``cv`` (z forward) inside; the paper camera frame (optical axis +x,
y left, z up) at :meth:`step`'s output. Covariance order: [position (m), rotation (rad, left
perturbation R = exp(dtheta) R_hat, dtheta in the output frame's axes)].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import R_CV_C
from ..perception.features import Box, exclusion_mask, extract_features
from ..perception.frames import Frame

_LK_WIN = (9, 9)
_LK_LEVELS = 3
_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
_FB_MAX_PX = 1.0  # forward-backward tracking error above which a track is dropped
_RANSAC_ITERS = 100
_MIN_PIXEL_STD = 0.2  # px, floor of the pixel noise used for the pose covariance


@dataclass(frozen=True)
class VoParams:
    """Parameters of the front end and of :class:`VisualOdometry` (``perception`` in default.yaml).

    ``attitude_prior_std_rad`` and ``lost_pos_psd_m2_s`` are the VO's own (its attitude fusion and
    dead reckoning); the rest is the front end's.
    """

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
class PnpMeasurement:
    """One frame tracked against keyframe ``keyframe_id`` (:meth:`RgbdFrontEnd.measure`).

    ``tracked``: a pose was measured; then ``R_a_cv`` (current OpenCV camera to the anchor frame),
    ``p_a_m`` (current camera position in the anchor frame, m), ``cov_6`` (6x6, [position (m),
    rotation (rad, anchor axes)], keyframe landmarks held fixed) and the raw PnP ``R_ck``, ``t_ck_m``
    (x_cur_cv = R_ck x_kf_cv + t_ck) are set, else None. ``n_tracked`` KLT tracks before RANSAC,
    ``n_inliers`` PnP inliers (0 when not tracked), ``travel_m`` distance from the keyframe (m).
    """

    t_s: float
    tracked: bool
    keyframe_id: int
    n_tracked: int
    n_inliers: int
    R_a_cv: np.ndarray | None = None
    p_a_m: np.ndarray | None = None
    cov_6: np.ndarray | None = None
    R_ck: np.ndarray | None = None
    t_ck_m: np.ndarray | None = None
    travel_m: float = 0.0


@dataclass(frozen=True)
class FrontEndResult:
    """One frame through :meth:`RgbdFrontEnd.step` (keyframe-camera anchor).

    ``tracked``: a relative pose to keyframe ``keyframe_id`` was measured (``R_k_c``, ``p_k_c_m``,
    ``cov_6``; None otherwise). ``new_keyframe``: this frame became keyframe ``new_keyframe_id``
    *after* the measurement (the filter must apply the measurement first, then clone).
    ``n_inliers`` PnP inliers, ``n_tracked`` KLT tracks before RANSAC, ``landmarks_c_m`` inlier
    landmarks in the current paper camera frame (m) (for the feature map).
    """

    t_s: float
    tracked: bool
    keyframe_id: int
    R_k_c: np.ndarray | None
    p_k_c_m: np.ndarray | None
    cov_6: np.ndarray | None
    n_inliers: int
    n_tracked: int
    new_keyframe: bool
    new_keyframe_id: int
    landmarks_c_m: np.ndarray


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) skew matrices of the rows of v (N, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


class RgbdFrontEnd:
    """KLT + depth + PnP against the current keyframe. Pure: time comes with the frame."""

    def __init__(self, params: VoParams, keyframe_max_travel_m: float = math.inf) -> None:
        """``keyframe_max_travel_m``: also take a new keyframe once the camera is this far (m) from the
        keyframe (the relative pose's error grows faster than linearly with the travel: KLT drift)."""
        self.params = params
        self.keyframe_max_travel_m = float(keyframe_max_travel_m)
        self.reset()

    def reset(self) -> None:
        """Drop the keyframe, the tracks and the previous image; keyframe ids restart at 1."""
        self._kf_X_cv: np.ndarray | None = None  # (N, 3) keyframe landmarks, keyframe OpenCV frame (m)
        self._kf_X_a = np.zeros((0, 3))  # the same in the anchor frame (m)
        self._kf_R_a = np.eye(3)  # keyframe OpenCV camera to the anchor frame
        self._kf_p_a = np.zeros(3)  # keyframe camera position in the anchor frame (m)
        self._kf_id = 0
        self._track_uv = np.zeros((0, 2), np.float32)
        self._track_idx = np.zeros(0, np.int64)
        self._prev_gray: np.ndarray | None = None
        self._rvec = np.zeros((3, 1))
        self._tvec = np.zeros((3, 1))

    @property
    def keyframe_id(self) -> int:
        """Id of the current keyframe (0 = none yet); increments with every keyframe."""
        return self._kf_id

    @property
    def has_keyframe(self) -> bool:
        return self._kf_X_cv is not None

    @property
    def landmarks_a_m(self) -> np.ndarray:
        """(N, 3) landmarks of the current tracks (the last inliers) in the anchor frame (m)."""
        return self._kf_X_a[self._track_idx]

    # ------------------------------------------------------------------------------ the two steps
    def measure(self, frame: Frame, exclude_boxes: Sequence[Box] = ()) -> PnpMeasurement:
        """Track ``frame`` from the previous one and solve its pose against the keyframe.

        On success the tracks shrink to the PnP inliers. ``exclude_boxes``: image regions of moving
        objects, whose pixels neither make nor keep landmarks. Raises ValueError without depth.
        """
        if frame.depth_mm is None:
            raise ValueError("the RGB-D front end needs depth (an RGB-D frame)")
        prm = self.params
        gray = frame.gray
        kf_id, n_tracked, res = self._kf_id, 0, None
        if self._kf_X_cv is not None and len(self._track_idx) and self._prev_gray is not None:
            uv, idx = self._track(gray, frame, exclude_boxes)
            n_tracked = len(idx)
            if n_tracked >= max(prm.min_inliers, 6):
                res = self._solve(idx, uv, frame.intrinsics.K)
            if res is not None:
                inl = res[3]
                self._track_uv, self._track_idx = uv[inl], idx[inl]
        self._prev_gray = gray
        if res is None:
            return PnpMeasurement(frame.t_s, False, kf_id, n_tracked, 0)
        R_ck, t_ck, cov, inl, R_a_cv, p_a = res
        return PnpMeasurement(frame.t_s, True, kf_id, n_tracked, int(inl.sum()), R_a_cv, p_a, cov, R_ck, t_ck,
                              float(np.linalg.norm(t_ck)))  # fmt: skip

    def keyframe_due(self, m: PnpMeasurement) -> bool:
        """A new keyframe is due: tracking failed, too few inliers, or too far from the keyframe."""
        too_few = m.n_inliers < self.params.keyframe_min_tracked
        return not m.tracked or too_few or m.travel_m > self.keyframe_max_travel_m

    def update_keyframe(
        self, frame: Frame, m: PnpMeasurement, exclude_boxes: Sequence[Box] = (),
        R_a_cv: np.ndarray | None = None, p_a_m: np.ndarray | None = None,
    ) -> bool:  # fmt: skip
        """After :meth:`measure` of the same frame: make it the keyframe if one is due and it has
        enough corners with depth; True if it did. The new keyframe is anchored at ``R_a_cv``
        (its OpenCV camera to the anchor frame) and ``p_a_m`` (m); default: its own camera frame.
        Without a new keyframe after a failed measurement, the old keyframe is dropped."""
        if not self.keyframe_due(m):
            return False
        made = self._new_keyframe(frame, frame.gray, exclude_boxes, R_a_cv, p_a_m)
        if not made and not m.tracked:
            self._kf_X_cv = None  # nothing to track against until a frame with corners comes
        return made

    def step(self, frame: Frame, exclude_boxes: Sequence[Box] = ()) -> FrontEndResult:
        """:meth:`measure` + :meth:`update_keyframe` (keyframe-camera anchor), in the paper camera frame."""
        m = self.measure(frame, exclude_boxes)
        landmarks = np.zeros((0, 3))
        if m.tracked:
            X_cur_cv = self._kf_X_cv[self._track_idx] @ m.R_ck.T + m.t_ck_m
            landmarks = X_cur_cv @ R_CV_C  # rows: R_CV_C^T x_cv = paper camera frame
        kf_id = self._kf_id
        new = self.update_keyframe(frame, m, exclude_boxes)
        if not m.tracked:
            return FrontEndResult(frame.t_s, False, kf_id, None, None, None, 0, m.n_tracked, new, self._kf_id,
                                  landmarks)  # fmt: skip
        # current camera in the keyframe camera: OpenCV R_kc = R_ck^T, p = -R_ck^T t; to the paper frame
        R_k_c = R_CV_C.T @ m.R_ck.T @ R_CV_C
        p_k_c = R_CV_C.T @ (-m.R_ck.T @ m.t_ck_m)
        B = np.zeros((6, 6))
        B[:3, :3] = B[3:, 3:] = R_CV_C.T
        cov_cv = 0.5 * (m.cov_6 + m.cov_6.T)
        return FrontEndResult(frame.t_s, True, kf_id, R_k_c, p_k_c, B @ cov_cv @ B.T, m.n_inliers, m.n_tracked, new,
                              self._kf_id, landmarks)  # fmt: skip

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

        (R_ck, t_ck, 6x6 covariance in the anchor frame, inlier mask, R_a_cv, p_a) or None.
        """
        prm = self.params
        X = self._kf_X_cv[idx]
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                X, uv, K, None, self._rvec.copy(), self._tvec.copy(), useExtrinsicGuess=True,
                iterationsCount=_RANSAC_ITERS, reprojectionError=prm.ransac_reproj_px, confidence=0.999,
                flags=cv2.SOLVEPNP_SQPNP,
            )  # fmt: skip
        except cv2.error:
            return None
        if not ok or inl is None or len(inl) < max(prm.min_inliers, 6):
            return None
        mask = np.zeros(len(X), bool)
        mask[inl.reshape(-1)] = True
        rvec, tvec = cv2.solvePnPRefineLM(X[mask], uv[mask], K, None, rvec, tvec)
        R_ck = cv2.Rodrigues(rvec)[0]
        t = tvec.reshape(3)
        p = X @ R_ck.T + t
        if not np.all(np.isfinite(p)):
            return None
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
        r = proj - uv
        mask = (z > 0) & (np.linalg.norm(r, axis=1) < prm.ransac_reproj_px)
        n = int(mask.sum())
        if n < max(prm.min_inliers, 6):
            return None
        self._rvec, self._tvec = rvec, tvec
        sigma2 = max(float(np.sum(r[mask] ** 2)) / max(2 * n - 6, 1), _MIN_PIXEL_STD**2)
        pc, zc = p[mask], z[mask]
        fx, fy = K[0, 0], K[1, 1]
        Jpi = np.zeros((n, 2, 3))
        Jpi[:, 0, 0] = fx / zc
        Jpi[:, 0, 2] = -fx * pc[:, 0] / zc**2
        Jpi[:, 1, 1] = fy / zc
        Jpi[:, 1, 2] = -fy * pc[:, 1] / zc**2
        # camera pose in the anchor frame: R_a_cv = R_a_k R_ck^T, p_a = p_a_k - R_a_cv t; a landmark in
        # the camera: x = R_a_cv^T (X_a - p_a); d/dp = -R_a_cv^T, d/dtheta (exp(th) R_a_cv) = R_a_cv^T [X_a - p_a]x
        R_a_cv = self._kf_R_a @ R_ck.T
        p_a = self._kf_p_a - R_a_cv @ t
        Rt = R_a_cv.T
        J = np.empty((n, 2, 6))
        J[:, :, :3] = Jpi @ (-Rt)
        J[:, :, 3:] = Jpi @ (Rt @ _skew_rows(self._kf_X_a[idx[mask]] - p_a))
        J = J.reshape(-1, 6)
        try:
            cov = np.linalg.inv(J.T @ J / sigma2 + 1e-12 * np.eye(6))
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(cov)):
            return None
        return R_ck, t, cov, mask, R_a_cv, p_a

    def _new_keyframe(self, frame: Frame, gray: np.ndarray, exclude_boxes: Sequence[Box],
                      R_a_cv: np.ndarray | None, p_a_m: np.ndarray | None) -> bool:  # fmt: skip
        """Make this frame the keyframe if it has enough corners with depth; keeps current tracks otherwise."""
        prm = self.params
        f = extract_features(
            gray, frame.depth_mm, frame.intrinsics, prm.max_corners, prm.corner_quality, prm.corner_min_distance_px,
            prm.corner_min_eigenvalue, (prm.depth_min_m, prm.depth_max_m), exclude_boxes,
        )  # fmt: skip
        if len(f) < prm.min_inliers:
            return False
        self._kf_id += 1
        X_cv = f.p_cv_m
        self._kf_X_cv = X_cv
        if R_a_cv is None:  # anchored in its own camera frame
            self._kf_R_a, self._kf_p_a, self._kf_X_a = np.eye(3), np.zeros(3), X_cv
        else:
            self._kf_R_a = np.asarray(R_a_cv, float).copy()
            self._kf_p_a = np.zeros(3) if p_a_m is None else np.asarray(p_a_m, float).reshape(3).copy()
            self._kf_X_a = X_cv @ self._kf_R_a.T + self._kf_p_a
        self._track_uv = f.uv_px.astype(np.float32)
        self._track_idx = np.arange(len(f.uv_px))
        self._rvec = np.zeros((3, 1))
        self._tvec = np.zeros((3, 1))
        return True
