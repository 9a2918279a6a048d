"""Ground of the simulated world: the plane z = 0 with white (featureless) and textured areas.

Entry points::

    layout = WorldLayout(extent_m=(-12, 12, -12, 12), m_per_px=0.01, base="white",
                         areas=(Area("textured", (3.0, 8.0, -8.0, 8.0)),), seed=7)
    world = build_world(layout)        # cached per layout; the texture is read-only
    world.texture                      # (H, W) uint8 grey texture, row 0 = north edge (y_max)
    world.texture_to_world             # 3x3: texture pixel (u, v, 1) -> world (x_m, y_m, 1)
    world.pyramid                      # (texture, texture / 2, ...) cv2.pyrDown levels for the renderer
    world.is_textured(x_m, y_m)        # bool array: is the ground there feature-rich?
    world.textured_fraction()          # share of the extent that is textured

Layout: the ``base`` kind covers the whole extent, then each :class:`Area` (an axis-aligned
rectangle ``(x_min, x_max, y_min, y_max)`` in world metres) is painted over it in order, so a white
world with textured patches and a textured world with white holes are both expressible. Beyond the
extent the ground is white.

The texture is procedural and seeded: rotated random-valued cell lattices at several scales
(0.35 m, 0.12 m, 0.05 m), rotated rectangles and discs of 0.03-0.5 m, quantized to a high-contrast
grey palette. That gives dense, well-separated corners at every viewing distance from ~0.5 m to
~8 m without a periodic pattern (cell values are random), so KLT / descriptor matching does not
alias. The texture is grey only, so a saturated object colour (the ground robot) is unique in the
image. White is grey level ``WHITE`` (235); the textured areas never contain it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

#: grey level of the white (featureless) ground: a well exposed white floor, below saturation so the
#: camera's noise is not clipped away
WHITE = 235
KINDS = ("white", "textured")
PYRAMID_LEVELS = 4  # texture mip levels (1, 1/2, 1/4, 1/8 resolution) against aliasing far away
#: grey levels of the texture palette (high contrast, all below WHITE so white areas stay unique)
_PALETTE = np.array([10, 40, 75, 110, 145, 180, 210], dtype=np.uint8)


@dataclass(frozen=True)
class Area:
    """A rectangle of the ground of one kind: ``rect_m = (x_min, x_max, y_min, y_max)`` in world metres."""

    kind: str
    rect_m: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        x0, x1, y0, y1 = self.rect_m
        if not all(math.isfinite(v) for v in self.rect_m) or x0 >= x1 or y0 >= y1:
            raise ValueError(f"rect_m must be finite [x_min, x_max, y_min, y_max], min < max, got {self.rect_m}")

    def contains(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        x0, x1, y0, y1 = self.rect_m
        return (x_m >= x0) & (x_m < x1) & (y_m >= y0) & (y_m < y1)


@dataclass(frozen=True)
class WorldLayout:
    """Ground extent, texture resolution, base kind, the areas painted over it, texture seed."""

    extent_m: tuple[float, float, float, float] = (-12.0, 12.0, -12.0, 12.0)
    m_per_px: float = 0.01
    base: str = "white"
    areas: tuple[Area, ...] = field(default_factory=tuple)
    seed: int = 0

    def __post_init__(self) -> None:
        x0, x1, y0, y1 = self.extent_m
        if not all(math.isfinite(v) for v in self.extent_m) or x0 >= x1 or y0 >= y1:
            raise ValueError(f"extent_m must be finite [x_min, x_max, y_min, y_max], min < max, got {self.extent_m}")
        if not (math.isfinite(self.m_per_px) and 0.001 <= self.m_per_px <= 0.1):
            raise ValueError(f"m_per_px must be in [0.001, 0.1] m, got {self.m_per_px}")
        w, h = (x1 - x0) / self.m_per_px, (y1 - y0) / self.m_per_px
        if w * h > 64e6:
            raise ValueError(f"m_per_px: texture of {w:.0f} x {h:.0f} px is over 64 Mpx (grow m_per_px)")
        if self.base not in KINDS:
            raise ValueError(f"base must be one of {KINDS}, got {self.base!r}")

    def is_textured(self, x_m, y_m) -> np.ndarray:
        """True where the ground at (x_m, y_m) is textured (broadcasts)."""
        x_m, y_m = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        x0, x1, y0, y1 = self.extent_m
        out = np.full(x_m.shape, self.base == "textured")
        for a in self.areas:
            out = np.where(a.contains(x_m, y_m), a.kind == "textured", out)
        inside = (x_m >= x0) & (x_m < x1) & (y_m >= y0) & (y_m < y1)
        return out & inside


@dataclass(frozen=True, eq=False)
class World:
    """The built ground: texture image and the layout it came from."""

    layout: WorldLayout
    texture: np.ndarray  # (H, W) uint8, read-only
    texture_to_world: np.ndarray  # 3x3, texture px (u, v, 1) -> world (x_m, y_m, 1)
    pyramid: tuple[np.ndarray, ...] = ()  # texture, then halved (cv2.pyrDown) levels, read-only

    def is_textured(self, x_m, y_m) -> np.ndarray:
        return self.layout.is_textured(x_m, y_m)

    def textured_fraction(self) -> float:
        """Share of the extent that is textured (0..1), from the layout on a 5 cm grid."""
        x0, x1, y0, y1 = self.layout.extent_m
        xs = np.arange(x0 + 0.025, x1, 0.05)
        ys = np.arange(y0 + 0.025, y1, 0.05)
        return float(self.layout.is_textured(xs[None, :], ys[:, None]).mean())


def texture_to_world_matrix(layout: WorldLayout) -> np.ndarray:
    """3x3 map of texture pixel (u right, v down; centres at integers) to world (x east, y north) metres."""
    x0, _, _, y1 = layout.extent_m
    s = layout.m_per_px
    return np.array([[s, 0.0, x0 + 0.5 * s], [0.0, -s, y1 - 0.5 * s], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=8)
def build_world(layout: WorldLayout) -> World:
    """Generate the texture of ``layout`` (deterministic in ``layout.seed``); cached per layout."""
    x0, x1, y0, y1 = layout.extent_m
    s = layout.m_per_px
    w_px, h_px = round((x1 - x0) / s), round((y1 - y0) / s)
    A = texture_to_world_matrix(layout)
    us = np.arange(w_px) * A[0, 0] + A[0, 2]
    vs = np.arange(h_px) * A[1, 1] + A[1, 2]
    mask = layout.is_textured(us[None, :], vs[:, None])
    if mask.any():
        tex = procedural_texture(h_px, w_px, s, np.random.default_rng(layout.seed))
        tex[~mask] = WHITE
    else:
        tex = np.full((h_px, w_px), WHITE, np.uint8)
    levels = [tex]
    while len(levels) < PYRAMID_LEVELS and min(levels[-1].shape) >= 64:
        levels.append(cv2.pyrDown(levels[-1]))
    for level in levels:
        level.flags.writeable = False
    return World(layout=layout, texture=tex, texture_to_world=A, pyramid=tuple(levels))


def procedural_texture(h_px: int, w_px: int, m_per_px: float, rng: np.random.Generator) -> np.ndarray:
    """A (h_px, w_px) uint8 high-contrast grey texture with corners at several scales (see module doc)."""
    levels = len(_PALETTE)
    idx = _cell_lattice(h_px, w_px, 0.35 / m_per_px, rng, levels)
    for cell_m, share in ((0.12, 0.55), (0.05, 0.4)):
        over = _cell_lattice(h_px, w_px, cell_m / m_per_px, rng, levels)
        keep = _cell_lattice(h_px, w_px, 2.5 * cell_m / m_per_px, rng, 1000) < share * 1000
        idx[keep] = over[keep]
    area_m2 = h_px * w_px * m_per_px**2
    for _ in range(int(1.5 * area_m2)):  # rotated rectangles, 0.03-0.5 m
        size_px = np.exp(rng.uniform(np.log(0.03), np.log(0.5), 2)) / m_per_px
        centre = (float(rng.uniform(0, w_px)), float(rng.uniform(0, h_px)))
        box = cv2.boxPoints((centre, (float(size_px[0]), float(size_px[1])), float(rng.uniform(0, 180))))
        cv2.fillConvexPoly(idx, np.round(box).astype(np.int32), int(rng.integers(levels)))
    for _ in range(int(1.0 * area_m2)):  # discs, radius 0.02-0.15 m
        r_px = int(round(np.exp(rng.uniform(np.log(0.02), np.log(0.15))) / m_per_px))
        centre = (int(rng.integers(w_px)), int(rng.integers(h_px)))
        cv2.circle(idx, centre, max(r_px, 1), int(rng.integers(levels)), thickness=-1)
    tex = _PALETTE[idx]
    return cv2.GaussianBlur(tex, (0, 0), 0.6)


def _cell_lattice(h_px: int, w_px: int, cell_px: float, rng: np.random.Generator, n_values: int) -> np.ndarray:
    """Random integer values in [0, n_values) on a square lattice of cell_px, rotated and shifted randomly."""
    diag = math.hypot(h_px, w_px)
    n = int(math.ceil(diag / cell_px)) + 2
    small = rng.integers(0, n_values, (n, n), dtype=np.int32).astype(np.uint16 if n_values > 255 else np.uint8)
    angle = rng.uniform(0.0, 2.0 * math.pi)
    c, s = math.cos(angle), math.sin(angle)
    off = rng.uniform(0.0, cell_px, 2)
    # output px -> lattice coordinates: rotate about the texture centre, scale by 1 / cell_px
    M = np.array([[c, s, 0.0], [-s, c, 0.0]]) / cell_px
    centre_out = np.array([w_px / 2.0, h_px / 2.0])
    M[:, 2] = n / 2.0 - M[:, :2] @ centre_out + off / cell_px
    return cv2.warpAffine(small, M, (w_px, h_px), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)  # fmt: skip
