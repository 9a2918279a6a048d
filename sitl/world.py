"""The simulated world: the ground plane z = 0 (white and textured areas) and boxes / walls standing on it.

Entry points::

    layout = WorldLayout(extent_m=(-12, 12, -12, 12), m_per_px=0.01, base="white",
                         areas=(Area("textured", (3.0, 8.0, -8.0, 8.0)),), seed=7)
    world = build_world(layout)        # cached per layout; the texture is read-only
    world.texture                      # (H, W) uint8 grey texture, row 0 = north edge (y_max)
    world.texture_to_world             # 3x3: texture pixel (u, v, 1) -> world (x_m, y_m, 1)
    world.pyramid                      # (texture, texture / 2, ...) cv2.pyrDown levels for the renderer
    world.is_textured(x_m, y_m)        # bool array: is the ground there feature-rich?
    world.textured_fraction()          # share of the extent that is textured
    world.faces                        # the boxes' visible-side quads (Face), each with its texture pyramid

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

Boxes and walls (``WorldLayout.boxes``, :class:`Box`): axis-aligned boxes standing on the ground
(``centre_m = (x, y)`` of the footprint, ``size_m = (sx, sy, sz)`` along x, y, z), a wall being a
thin, tall box. Each box contributes its four sides and its top as planar textured quads
(:class:`Face`; the bottom lies on the ground and is never seen). A face's texture is the same
procedural grey pattern as the ground (``texture: textured``, seeded by the box's ``seed`` and the
face index) or uniform white (``texture: white``), at ``BOX_M_PER_PX`` per texel, Lambert-shaded
once per face (a constant factor of its normal against the renderer's light), so a textured face
never reaches ``WHITE`` and white faces stay featureless.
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
BOX_M_PER_PX = 0.01  # m per texel of box / wall face textures
#: direction toward the light (world ENU), shared with the renderer's object shading
LIGHT_W = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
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
class Box:
    """An axis-aligned box standing on the ground: footprint centre ``centre_m = (x, y)`` (m, world ENU),
    ``size_m = (sx, sy, sz)`` (m, along x, y and up), face texture kind and seed. A wall is a thin box."""

    centre_m: tuple[float, float]
    size_m: tuple[float, float, float]
    texture: str = "textured"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.texture not in KINDS:
            raise ValueError(f"texture must be one of {KINDS}, got {self.texture!r}")
        if len(self.centre_m) != 2 or not all(math.isfinite(v) for v in self.centre_m):
            raise ValueError(f"centre_m must be 2 finite numbers [x, y], got {self.centre_m}")
        if len(self.size_m) != 3 or not all(math.isfinite(v) and 0.0 < v <= 100.0 for v in self.size_m):
            raise ValueError(f"size_m must be 3 numbers in (0, 100] m [sx, sy, sz], got {self.size_m}")

    def contains(self, points_w_m) -> np.ndarray:
        """True for world points (N, 3) inside the box (faces included)."""
        P = np.atleast_2d(np.asarray(points_w_m, dtype=float))
        (cx, cy), (sx, sy, sz) = self.centre_m, self.size_m
        return (np.abs(P[:, 0] - cx) <= sx / 2) & (np.abs(P[:, 1] - cy) <= sy / 2) & (P[:, 2] >= 0) & (P[:, 2] <= sz)


@dataclass(frozen=True)
class WorldLayout:
    """Ground extent, texture resolution, base kind, the areas painted over it, texture seed; boxes on it."""

    extent_m: tuple[float, float, float, float] = (-12.0, 12.0, -12.0, 12.0)
    m_per_px: float = 0.01
    base: str = "white"
    areas: tuple[Area, ...] = field(default_factory=tuple)
    seed: int = 0
    boxes: tuple[Box, ...] = field(default_factory=tuple)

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
class Face:
    """One planar textured quad of a box (world ENU, m).

    ``corners_w_m`` (4, 3): in order around the quad from the texture's origin corner, so that
    ``corners[1] - corners[0]`` is the texture's column direction (u) and ``corners[3] - corners[0]``
    its row direction (v); sides seen from outside have u to the right and v down. ``normal_w``
    points out.
    ``pyramid``: grey uint8 texture levels (halved per level, read-only); ``value`` is the constant
    grey of a uniform (white) face, else None.
    """

    corners_w_m: np.ndarray
    normal_w: np.ndarray
    pyramid: tuple[np.ndarray, ...]
    value: int | None
    m_per_px: float


@dataclass(frozen=True, eq=False)
class World:
    """The built world: ground texture image, the layout it came from, and the boxes' faces."""

    layout: WorldLayout
    texture: np.ndarray  # (H, W) uint8, read-only
    texture_to_world: np.ndarray  # 3x3, texture px (u, v, 1) -> world (x_m, y_m, 1)
    pyramid: tuple[np.ndarray, ...] = ()  # texture, then halved (cv2.pyrDown) levels, read-only
    faces: tuple[Face, ...] = ()
    ground_uniform: bool = False  # the whole ground is WHITE (no textured area): no warp needed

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
    faces = tuple(f for i, b in enumerate(layout.boxes) for f in box_faces(b, i))
    return World(layout=layout, texture=tex, texture_to_world=A, pyramid=tuple(levels), faces=faces,
                 ground_uniform=not mask.any())  # fmt: skip


def box_faces(box: Box, index: int = 0) -> list[Face]:
    """The four sides and the top of ``box`` as textured quads (deterministic in ``box.seed`` and ``index``)."""
    (cx, cy), (sx, sy, sz) = box.centre_m, box.size_m
    x0, x1, y0, y1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2
    # (corners: top-left, top-right, bottom-right, bottom-left as seen from outside; normal)
    quads = [
        ([[x1, y0, sz], [x1, y1, sz], [x1, y1, 0.0], [x1, y0, 0.0]], [1.0, 0.0, 0.0]),  # east
        ([[x1, y1, sz], [x0, y1, sz], [x0, y1, 0.0], [x1, y1, 0.0]], [0.0, 1.0, 0.0]),  # north
        ([[x0, y1, sz], [x0, y0, sz], [x0, y0, 0.0], [x0, y1, 0.0]], [-1.0, 0.0, 0.0]),  # west
        ([[x0, y0, sz], [x1, y0, sz], [x1, y0, 0.0], [x0, y0, 0.0]], [0.0, -1.0, 0.0]),  # south
        ([[x0, y1, sz], [x1, y1, sz], [x1, y0, sz], [x0, y0, sz]], [0.0, 0.0, 1.0]),  # top (north up)
    ]
    s = BOX_M_PER_PX
    out = []
    for k, (corners, normal) in enumerate(quads):
        c = np.array(corners, dtype=float)
        n = np.array(normal)
        w_px = max(2, round(np.linalg.norm(c[1] - c[0]) / s))
        h_px = max(2, round(np.linalg.norm(c[3] - c[0]) / s))
        shade = 0.75 + 0.25 * max(0.0, float(n @ LIGHT_W)) if k < 4 else 1.0  # room light: sides darker
        if box.texture == "white":
            value = int(round(WHITE * shade))
            levels = [np.full((h_px, w_px), value, np.uint8)]
        else:
            value = None
            tex = procedural_texture(h_px, w_px, s, np.random.default_rng([box.seed, index, k]))
            levels = [cv2.convertScaleAbs(tex, alpha=shade)]
            while len(levels) < PYRAMID_LEVELS and min(levels[-1].shape) >= 16:
                levels.append(cv2.pyrDown(levels[-1]))
        for level in levels:
            level.flags.writeable = False
        c.flags.writeable = False
        out.append(Face(corners_w_m=c, normal_w=n, pyramid=tuple(levels), value=value, m_per_px=s))
    return out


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
