"""Image features for localization: Shi-Tomasi corners with valid depth, back-projected to 3D.

Corners inside the object's region (and a margin around it) are excluded: in the paper's
Dynamic-VINS setup only features outside the object's bounding box localize the camera. A
corner keeps its depth only when its 3x3 neighbourhood has valid depth that does not jump (an
edge between surfaces gives no reliable depth). Points are returned in the paper camera frame
C (optical axis +x) and in OpenCV's frame (for PnP).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import cv_to_cam
from .frames import Intrinsics

#: a corner's 3x3 depth neighbourhood may spread by at most this fraction of its depth.
MAX_DEPTH_SPREAD = 0.03
#: pixels kept free around an excluded region (the object's box).
EXCLUDE_MARGIN_PX = 6
_BLOCK = 5  # Shi-Tomasi block size, px

Box = tuple[int, int, int, int]  # (u0, v0, u1, v1), pixel columns u0..u1-1, rows v0..v1-1


@dataclass(frozen=True)
class Features:
    """Corners with depth: pixels (N, 2) and 3D points (N, 3) in the OpenCV and paper camera frames."""

    uv_px: np.ndarray
    p_cv_m: np.ndarray

    @property
    def p_c_m(self) -> np.ndarray:
        """Points in the paper camera frame C (optical axis +x, y left, z up), m."""
        return cv_to_cam(self.p_cv_m)

    def __len__(self) -> int:
        return len(self.uv_px)

    def to_world(self, R_w_c: np.ndarray, p_w_c_m: np.ndarray) -> np.ndarray:
        """Points in the world (m) for the camera pose (R_w_c camera-to-world, paper camera frame)."""
        return self.p_c_m @ np.asarray(R_w_c, float).T + np.asarray(p_w_c_m, float)


def exclusion_mask(shape_hw: tuple[int, int], boxes: Iterable[Box], margin_px: int = EXCLUDE_MARGIN_PX) -> np.ndarray:
    """uint8 mask, 255 where features are allowed, 0 inside the boxes grown by ``margin_px``."""
    h, w = shape_hw
    mask = np.full((h, w), 255, np.uint8)
    for u0, v0, u1, v1 in boxes:
        ra, rb = max(v0 - margin_px, 0), max(min(v1 + margin_px, h), 0)
        ca, cb = max(u0 - margin_px, 0), max(min(u1 + margin_px, w), 0)
        mask[ra:rb, ca:cb] = 0
    return mask


def depth_at(
    uv_px: np.ndarray, depth_mm: np.ndarray, depth_min_m: float, depth_max_m: float
) -> np.ndarray:
    """Depth (m) at pixels (N, 2) from the 3x3 neighbourhood median; NaN where invalid or at a depth edge."""
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    h, w = depth_mm.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), 1, w - 2)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 1, h - 2)
    du, dv = np.meshgrid([-1, 0, 1], [-1, 0, 1])
    patch = depth_mm[v[:, None] + dv.ravel()[None], u[:, None] + du.ravel()[None]].astype(float) * 1e-3
    ok = np.all(patch > 0, axis=1)
    med = np.median(patch, axis=1)
    spread = patch.max(axis=1) - patch.min(axis=1)
    ok &= (spread <= MAX_DEPTH_SPREAD * med) & (med >= depth_min_m) & (med <= depth_max_m)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    return np.where(ok & inside, med, np.nan)


def detect_corners(
    gray: np.ndarray,
    max_corners: int,
    quality: float,
    min_distance_px: float,
    min_eigenvalue: float = 0.0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Shi-Tomasi corners (N, 2) float32 in pixels (u, v); (0, 2) when there are none.

    ``quality`` is relative to the strongest corner of the image, as in OpenCV; corners whose
    minimum eigenvalue (``cv2.cornerMinEigenVal``, block 5, Sobel 3) is below the absolute
    ``min_eigenvalue`` are dropped too, so that on a blank surface sensor noise makes no corners.
    """
    pts = cv2.goodFeaturesToTrack(
        gray, maxCorners=int(max_corners), qualityLevel=float(quality), minDistance=float(min_distance_px),
        mask=mask, blockSize=_BLOCK, useHarrisDetector=False,
    )  # fmt: skip
    if pts is None:
        return np.zeros((0, 2), np.float32)
    pts = pts.reshape(-1, 2)
    if min_eigenvalue > 0 and len(pts):
        ui = np.rint(pts[:, 0]).astype(int)
        vi = np.rint(pts[:, 1]).astype(int)
        pts = pts[_min_eigenvalue_at(gray, ui, vi) >= min_eigenvalue]
    return pts


def _min_eigenvalue_at(gray: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """cv2.cornerMinEigenVal(gray, 5, 3) at integer pixels, computed once on the corners' bounding box
    (padded by r >= the 3 px the block and the Sobel kernel reach, so the values are the whole image's; one
    call: a call per corner took 7.0 ms for 300 corners here, against 3.6 ms for the whole image)."""
    r = _BLOCK // 2 + 2
    padded = cv2.copyMakeBorder(gray, r, r, r, r, cv2.BORDER_REFLECT_101)
    u0, v0 = int(u.min()), int(v.min())
    box = padded[v0 : int(v.max()) + 2 * r + 1, u0 : int(u.max()) + 2 * r + 1]
    return cv2.cornerMinEigenVal(box, _BLOCK, 3)[v - v0 + r, u - u0 + r]


def extract_features(
    gray: np.ndarray,
    depth_mm: np.ndarray,
    intrinsics: Intrinsics,
    max_corners: int,
    quality: float,
    min_distance_px: float,
    min_eigenvalue: float,
    depth_range_m: tuple[float, float],
    exclude_boxes: Sequence[Box] = (),
) -> Features:
    """Corners outside ``exclude_boxes`` whose depth is valid, with their 3D points."""
    mask = exclusion_mask(gray.shape, exclude_boxes)
    mask[depth_mm == 0] = 0
    uv = detect_corners(gray, max_corners, quality, min_distance_px, min_eigenvalue, mask)
    d = depth_at(uv, depth_mm, *depth_range_m)
    keep = np.isfinite(d)
    uv = uv[keep]
    return Features(uv_px=uv, p_cv_m=intrinsics.back_project_cv(uv, d[keep]))


def extract_features_cfg(frame, perception_cfg, camera_cfg, exclude_boxes: Sequence[Box] = ()) -> Features:
    """:func:`extract_features` on a :class:`Frame` with the ``perception`` / ``camera`` config groups."""
    if frame.depth_mm is None:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 3)))
    p = perception_cfg
    return extract_features(
        frame.gray, frame.depth_mm, frame.intrinsics, p.max_corners, p.corner_quality, p.corner_min_distance_px,
        p.corner_min_eigenvalue, (camera_cfg.depth_min_m, camera_cfg.depth_max_m), exclude_boxes,
    )  # fmt: skip
