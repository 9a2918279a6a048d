"""Object perception: detect the tracked object and measure z, V of (5a), (6) from pixels + depth.

Two detectors implement :class:`ObjectDetector` (chosen by ``perception.detector``):

- ``aruco``: the object's ArUco tag (``aruco_dictionary``, ``aruco_id``) on its top face. The
  reference pixel is the intersection of the tag's diagonals (the exact image of the tag centre
  under perspective); depth is the median of the valid depth inside the tag.
- ``colour``: the largest blob inside the HSV box [``colour_hsv_low``, ``colour_hsv_high``]. A
  blob has no reference pixel: the blob's highest points (along the world up direction) give
  the height of the object's top, and the area-weighted centroid of the points at that height
  around the blob (its top face) is the top's centre.

Both give the centre of the object's top face; the object's reference point p_T lies
``object_centre_below_top_m`` below it along world -z (the camera's up vector comes from the
autopilot attitude and gimbal, ``R_w_c``). The measurement is that point in the paper camera
frame C (optical axis +x): z = R_W^C (p_T - p_C) + v, with V = V(z; e_rho, e_beta) of (6). The
region that the object covers in the image (the projection of its bounding sphere of
``object_radius_m``, joined with the detected region) is returned so that localization features
are not taken from it. A real frame carries no ground truth; nothing here reads any.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import cv2
import numpy as np

from ..estimation.measurement import covariance_from_relative
from ..geometry import R_CV_C, cv_to_cam
from .features import Box
from .frames import Frame, Intrinsics

_MIN_DEPTH_PX = 8  # valid depth pixels needed in the region
_MIN_BLOB_PX = 30  # colour blob area, px
_TOP_BAND_M = 0.03  # points within this of the top count as the top face
_ROI_GROW = 2.0  # an ArUco search window is the last box grown by this factor
_MIN_TAG_SIDE_PX = 8.0  # a tag seen smaller (far, grazing) gives unreliable corners: not used


@dataclass(frozen=True)
class Detection:
    """The object in the image: region ``mask`` (bool, shape of ``bbox_px``'s crop) and reference pixel."""

    bbox_px: Box
    mask: np.ndarray
    centre_uv_px: np.ndarray
    corners_uv_px: np.ndarray | None = None


@dataclass(frozen=True)
class ObjectMeasurement:
    """z (m) and V (m^2) in the paper camera frame, eq. (5a), (6), plus its image region."""

    t_s: float
    z_c_m: np.ndarray
    V_c_m2: np.ndarray
    bbox_px: Box
    centre_uv_px: np.ndarray
    n_depth_px: int

    @property
    def range_m(self) -> float:
        return float(np.linalg.norm(self.z_c_m))


class ObjectDetector(ABC):
    """Finds the object in an RGB image and locates its top-face centre in 3D."""

    @abstractmethod
    def detect(self, frame: Frame) -> Detection | None:
        """The object's region in the frame's image, or None."""

    def top_centre_cv(
        self, det: Detection, depth_mm: np.ndarray, intrinsics: Intrinsics, up_cv: np.ndarray,
        depth_range_m: tuple[float, float],
    ) -> tuple[np.ndarray, int] | None:
        """Top-face centre (m, OpenCV camera frame) and the valid depth pixels used, or None.

        Default, for a planar region (a tag): the valid depths within 5 MAD of their median are
        kept, the plane through them is fitted (1/z is affine in (u, v) on a plane, so the fit is
        linear), and the reference pixel is back-projected at the plane's depth there. A plain
        median would be biased toward the near side on an oblique view (it covers more pixels).
        """
        us, vs, d = _region_depth(det, depth_mm, depth_range_m)
        if len(d) < _MIN_DEPTH_PX:
            return None
        med = np.median(d)
        ok = np.abs(d - med) <= 5.0 * np.median(np.abs(d - med)) + 0.01 * med
        n = int(ok.sum())
        if n < _MIN_DEPTH_PX:
            return None
        A = np.stack([us[ok], vs[ok], np.ones(n)], axis=1).astype(float)
        uc, vc = det.centre_uv_px
        A[:, 0] -= uc  # centre the fit at the reference pixel: the intercept is 1/z there
        A[:, 1] -= vc
        coef, *_ = np.linalg.lstsq(A, 1.0 / d[ok], rcond=None)
        z = 1.0 / coef[2] if coef[2] > 0 else med
        if not (depth_range_m[0] <= z <= depth_range_m[1]):
            return None
        return intrinsics.back_project_cv(det.centre_uv_px, z)[0], n

    def reset(self) -> None:  # noqa: B027 - optional hook, most detectors keep no state
        """Forget any state carried between frames (search windows)."""


class ArucoObjectDetector(ObjectDetector):
    """The tag ``marker_id`` of an OpenCV predefined dictionary (e.g. ``DICT_4X4_50``)."""

    def __init__(self, dictionary: str, marker_id: int) -> None:
        if not (dictionary.startswith("DICT_") and hasattr(cv2.aruco, dictionary)):
            raise ValueError(f"unknown ArUco dictionary {dictionary!r} (e.g. DICT_4X4_50)")
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR  # fewer gross corner errors than SUBPIX
        self._det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)
        self.marker_id = int(marker_id)
        self._last_box: Box | None = None

    def reset(self) -> None:
        self._last_box = None

    def detect(self, frame: Frame) -> Detection | None:
        gray = frame.gray
        h, w = gray.shape
        corners = None
        if self._last_box is not None:  # search the last window first: a fraction of the cost
            u0, v0, u1, v1 = _grow(self._last_box, _ROI_GROW, w, h)
            corners = self._find(gray[v0:v1, u0:u1])
            if corners is not None:
                corners = corners + np.array([u0, v0], np.float32)
        if corners is None:
            corners = self._find(gray)
        if corners is None:
            self._last_box = None
            return None
        box = _bbox(corners, w, h)
        u0, v0, u1, v1 = box
        mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
        cv2.fillConvexPoly(mask, np.round((corners - [u0, v0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        self._last_box = box
        return Detection(box, mask.astype(bool), _diagonal_intersection(corners), corners)

    def _find(self, gray: np.ndarray) -> np.ndarray | None:
        if min(gray.shape) < 16:
            return None
        corners, ids, _ = self._det.detectMarkers(gray)
        if ids is None:
            return None
        for c, i in zip(corners, ids.reshape(-1)):
            c = c.reshape(4, 2).astype(np.float32)
            min_side_px = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).min()
            if int(i) == self.marker_id and min_side_px >= _MIN_TAG_SIDE_PX:
                return c
        return None


class ColourObjectDetector(ObjectDetector):
    """The largest blob in an OpenCV HSV range (H 0..179; a range with low H > high H wraps red)."""

    def __init__(self, hsv_low: tuple[int, int, int], hsv_high: tuple[int, int, int], radius_m: float) -> None:
        self.radius_m = float(radius_m)
        self.low = np.array(hsv_low, np.uint8)
        self.high = np.array(hsv_high, np.uint8)

    def detect(self, frame: Frame) -> Detection | None:
        hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
        if self.low[0] <= self.high[0]:
            m = cv2.inRange(hsv, self.low, self.high)
        else:  # hue wraps around 0
            m = cv2.inRange(hsv, self.low, np.array([179, *self.high[1:]], np.uint8))
            m |= cv2.inRange(hsv, np.array([0, *self.low[1:]], np.uint8), self.high)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            return None
        c = max(contours, key=cv2.contourArea)
        if cv2.contourArea(c) < _MIN_BLOB_PX:
            return None
        h, w = m.shape
        u0, v0, bw, bh = cv2.boundingRect(c)
        box = (u0, v0, min(u0 + bw, w), min(v0 + bh, h))
        mask = np.zeros((box[3] - v0, box[2] - u0), np.uint8)
        cv2.drawContours(mask, [c - np.array([u0, v0])], -1, 1, thickness=-1)  # filled: includes the tag
        mom = cv2.moments(c)
        centre = np.array([mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]]) if mom["m00"] > 0 else np.array(
            [u0 + bw / 2, v0 + bh / 2])  # fmt: skip
        return Detection(box, mask.astype(bool), centre)

    def top_centre_cv(self, det, depth_mm, intrinsics, up_cv, depth_range_m):
        """Centre of the top face, found in depth from the coloured sides.

        The blob's highest points (along ``up_cv``) give the height of the top. The top face is
        what lies within ``_TOP_BAND_M`` of that height around the blob, outside the blob (on the
        SITL robot: the tag and its white quiet zone; a face of the colour itself would be
        counted only when nothing else is there) and within ``radius_m`` of the estimate; its
        area-weighted centroid is iterated from the points' median.
        """
        k = intrinsics
        bu0, bv0, bu1, bv1 = det.bbox_px
        ub, vb, db = _region_depth(det, depth_mm, depth_range_m)
        if len(db) < _MIN_DEPTH_PX:
            return None
        Pb = k.back_project_cv(np.stack([ub, vb], 1), db)
        seed = np.median(Pb, axis=0)
        hb = Pb @ up_cv
        near = np.linalg.norm(Pb - seed, axis=1) < 2.0 * self.radius_m
        if not near.any():  # the blob's depths lie in far-apart clusters: no single object
            return None
        top_h = np.percentile(hb[near], 98)
        # search the bounding sphere's image around the blob (every 2nd pixel when it is large)
        u0, v0, u1, v1 = _union(det.bbox_px, _sphere_box(seed, 2.0 * self.radius_m, k))
        step = 1 if (u1 - u0) * (v1 - v0) < 20000 else 2
        us = np.arange(u0, u1, step)
        vs = np.arange(v0, v1, step)
        d = depth_mm[v0:v1:step, u0:u1:step].astype(np.float32) * np.float32(1e-3)
        ray_up = (up_cv[0] * (us - k.cx_px) / k.fx_px)[None, :] + (
            up_cv[1] * (vs - k.cy_px) / k.fy_px + up_cv[2]
        )[:, None]  # up-component of each pixel's ray (x/z, y/z, 1)
        band = (d >= depth_range_m[0]) & (d <= depth_range_m[1]) & (np.abs(d * ray_up - top_h) < _TOP_BAND_M)
        blob = np.zeros_like(band)
        iu = (us >= bu0) & (us < bu1)
        iv = (vs >= bv0) & (vs < bv1)
        blob[np.ix_(iv, iu)] = det.mask[np.ix_(vs[iv] - bv0, us[iu] - bu0)]
        cand = band & ~blob
        if cand.sum() < _MIN_DEPTH_PX:
            cand = band
        if cand.sum() < _MIN_DEPTH_PX:
            return None
        rv, cu = np.nonzero(cand)
        P = k.back_project_cv(np.stack([us[cu], vs[rv]], 1), d[rv, cu])
        centre = np.median(P, axis=0)
        for _ in range(3):
            rel = P - centre
            top = np.linalg.norm(rel - np.outer(rel @ up_cv, up_cv), axis=1) < self.radius_m
            if top.sum() < _MIN_DEPTH_PX:
                return None
            wgt = P[top, 2] ** 2  # a pixel covers ~z^2 of surface
            centre = (P[top] * wgt[:, None]).sum(axis=0) / wgt.sum()
        return centre, int(top.sum())


class ObjectPerception:
    """Detector + measurement model: a :class:`Frame` and the camera attitude -> :class:`ObjectMeasurement`."""

    def __init__(
        self,
        detector: ObjectDetector,
        e_rho: float,
        e_beta: float,
        centre_below_top_m: float,
        radius_m: float,
        depth_range_m: tuple[float, float],
    ) -> None:
        self.detector = detector
        self.e_rho, self.e_beta = float(e_rho), float(e_beta)
        self.centre_below_top_m = float(centre_below_top_m)
        self.radius_m = float(radius_m)
        self.depth_range_m = (float(depth_range_m[0]), float(depth_range_m[1]))

    @classmethod
    def from_config(cls, cfg) -> ObjectPerception:
        p = cfg.perception
        det: ObjectDetector
        if p.detector == "aruco":
            det = ArucoObjectDetector(p.aruco_dictionary, p.aruco_id)
        else:
            det = ColourObjectDetector(p.colour_hsv_low, p.colour_hsv_high, p.object_radius_m)
        return cls(det, cfg.sensor_model.e_rho, cfg.sensor_model.e_beta, p.object_centre_below_top_m,
                   p.object_radius_m, (cfg.camera.depth_min_m, cfg.camera.depth_max_m))  # fmt: skip

    def measure(self, frame: Frame, R_w_c: np.ndarray) -> ObjectMeasurement | None:
        """Measure the object in ``frame``; ``R_w_c`` = camera attitude (paper camera frame to world).

        None when the object is not detected or its region has too little valid depth.
        """
        if frame.depth_mm is None:
            return None
        det = self.detector.detect(frame)
        if det is None:
            return None
        R_w_c = np.asarray(R_w_c, float)
        up_cv = R_CV_C @ (R_w_c.T @ np.array([0.0, 0.0, 1.0]))
        res = self.detector.top_centre_cv(det, frame.depth_mm, frame.intrinsics, up_cv, self.depth_range_m)
        if res is None:
            return None
        top_cv, n = res
        p_cv = top_cv - self.centre_below_top_m * up_cv
        if not np.all(np.isfinite(p_cv)) or p_cv[2] <= 0:
            return None
        z_c = cv_to_cam(p_cv)
        k = frame.intrinsics
        box = _union(det.bbox_px, _sphere_box(p_cv, self.radius_m, k))
        return ObjectMeasurement(frame.t_s, z_c, covariance_from_relative(z_c, self.e_rho, self.e_beta), box,
                                 det.centre_uv_px, n)  # fmt: skip


# --------------------------------------------------------------------------- helpers
def _region_depth(det: Detection, depth_mm: np.ndarray, depth_range_m: tuple[float, float]):
    """(u, v, depth_m) of the region's pixels with valid depth in range (image pixel coordinates)."""
    u0, v0, _, _ = det.bbox_px
    vs, us = np.nonzero(det.mask)
    d = depth_mm[v0 + vs, u0 + us].astype(float) * 1e-3
    ok = (d >= depth_range_m[0]) & (d <= depth_range_m[1])
    return us[ok] + u0, vs[ok] + v0, d[ok]


def _diagonal_intersection(c: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals c0-c2 and c1-c3 of a quadrilateral (4, 2)."""
    p, r = c[0].astype(float), (c[2] - c[0]).astype(float)
    q, s = c[1].astype(float), (c[3] - c[1]).astype(float)
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        return c.mean(axis=0).astype(float)
    t = ((q - p)[0] * s[1] - (q - p)[1] * s[0]) / den
    return p + t * r


def _bbox(pts: np.ndarray, w: int, h: int) -> Box:
    u0, v0 = np.floor(pts.min(axis=0)).astype(int)
    u1, v1 = np.ceil(pts.max(axis=0)).astype(int) + 1
    return max(int(u0), 0), max(int(v0), 0), min(int(u1), w), min(int(v1), h)


def _grow(box: Box, factor: float, w: int, h: int) -> Box:
    u0, v0, u1, v1 = box
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    hw, hh = (u1 - u0) * factor / 2 + 8, (v1 - v0) * factor / 2 + 8
    return max(int(cu - hw), 0), max(int(cv - hh), 0), min(int(cu + hw) + 1, w), min(int(cv + hh) + 1, h)


def _union(a: Box, b: Box) -> Box:
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def _sphere_box(p_cv: np.ndarray, radius_m: float, k: Intrinsics) -> Box:
    """Image box of the cube of half-side ``radius_m`` around ``p_cv`` (contains the sphere's image)."""
    offs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * radius_m
    P = p_cv + offs
    P[:, 2] = np.maximum(P[:, 2], 0.05)
    uv = np.stack([k.fx_px * P[:, 0] / P[:, 2] + k.cx_px, k.fy_px * P[:, 1] / P[:, 2] + k.cy_px], 1)
    return _bbox(np.clip(uv, -1e5, 1e5), k.width_px, k.height_px)
