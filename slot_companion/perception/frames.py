"""Camera frames and the interface every frame source implements.

A :class:`Frame` is one RGB(-D) image with its capture time and pinhole intrinsics. Pixel
coordinates are OpenCV's (u right, v down, origin at the centre of the top-left pixel); the
paper camera frame (optical axis +x) is reached with ``slot_companion.geometry.cv_to_cam``.

A :class:`FrameSource` hands out frames one at a time with :meth:`FrameSource.read` and reports
its failures as typed errors: :class:`FrameStalled` (nothing arrived within the timeout; the
source may recover), :class:`FrameSourceClosed` (the source ended or its peer went away) and
:class:`FrameCorrupt` (bytes arrived but do not form a valid frame; the next read may succeed).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np


class FrameSourceError(RuntimeError):
    """Base class of frame-source failures; ``str(err)`` is a one-line operator message."""


class FrameStalled(FrameSourceError):
    """No frame arrived within the read timeout."""


class FrameSourceClosed(FrameSourceError):
    """The source has ended (end of recording, peer closed, device gone) or was closed."""


class FrameCorrupt(FrameSourceError):
    """Data arrived but is not a valid frame (bad checksum, size, encoding or values)."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; the image is ``width_px`` x ``height_px``."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        vals = (self.fx_px, self.fy_px, self.cx_px, self.cy_px)
        if not all(math.isfinite(v) for v in vals) or self.fx_px <= 0 or self.fy_px <= 0:
            raise ValueError(f"invalid intrinsics fx={self.fx_px} fy={self.fy_px} cx={self.cx_px} cy={self.cy_px}")
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise ValueError(f"invalid image size {self.width_px}x{self.height_px}")

    @classmethod
    def from_config(cls, camera) -> Intrinsics:
        """From a :class:`slot_companion.config.schema.CameraConfig`."""
        return cls(camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.width_px, camera.height_px)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix (OpenCV convention)."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def back_project_cv(self, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) at optical-axis depths (N,) in m -> points (N, 3) in the OpenCV camera frame."""
        uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
        d = np.asarray(depth_m, dtype=float).reshape(-1)
        x = (uv[:, 0] - self.cx_px) / self.fx_px * d
        y = (uv[:, 1] - self.cy_px) / self.fy_px * d
        return np.stack([x, y, d], axis=1)

    def as_dict(self) -> dict:
        return {
            "fx_px": self.fx_px, "fy_px": self.fy_px, "cx_px": self.cx_px, "cy_px": self.cy_px,
            "width_px": int(self.width_px), "height_px": int(self.height_px),
        }


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    ``t_s``: capture time (s) on the clock of whoever drives the pipeline.
    ``rgb``: uint8 (H, W, 3) in RGB channel order (not OpenCV's BGR).
    ``depth_mm``: uint16 (H, W) depth along the optical axis in mm, 0 = no return; None for an
    RGB-only camera.
    """

    t_s: float
    intrinsics: Intrinsics
    rgb: np.ndarray
    depth_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = int(self.intrinsics.height_px), int(self.intrinsics.width_px)
        if not math.isfinite(self.t_s):
            raise ValueError(f"frame time {self.t_s} is not finite")
        if not isinstance(self.rgb, np.ndarray) or self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            got = getattr(self.rgb, "dtype", type(self.rgb).__name__), getattr(self.rgb, "shape", None)
            raise ValueError(f"rgb must be uint8 ({h}, {w}, 3); got {got[0]} {got[1]}")
        if self.depth_mm is not None:
            d = self.depth_mm
            if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.shape != (h, w):
                got = getattr(d, "dtype", type(d).__name__), getattr(d, "shape", None)
                raise ValueError(f"depth_mm must be uint16 ({h}, {w}) or None; got {got[0]} {got[1]}")

    @cached_property
    def gray(self) -> np.ndarray:
        """uint8 (H, W) luminance (ITU-R 601 weights, as cv2.COLOR_RGB2GRAY); computed once per frame."""
        return cv2.cvtColor(self.rgb, cv2.COLOR_RGB2GRAY)

    def depth_m(self) -> np.ndarray | None:
        """Depth in m as float32 (H, W) with NaN where there is no return; None without depth."""
        if self.depth_mm is None:
            return None
        d = self.depth_mm.astype(np.float32) * 1e-3
        d[self.depth_mm == 0] = np.nan
        return d


class FrameSource(ABC):
    """Something that yields :class:`Frame` objects; a context manager and an iterator.

    Iteration ends at :class:`FrameSourceClosed`; stalls and corrupt frames propagate, so a
    caller that wants to ride them out calls :meth:`read` in its own loop.
    """

    @abstractmethod
    def read(self, timeout_s: float | None = None) -> Frame:
        """Next frame. Raises FrameStalled, FrameSourceClosed or FrameCorrupt."""

    @abstractmethod
    def close(self) -> None:
        """Release the source; later reads raise FrameSourceClosed. Idempotent."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        while True:
            try:
                yield self.read()
            except FrameSourceClosed:
                return
