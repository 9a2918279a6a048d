"""The moving object: a ground robot (box with an ArUco tag on top) and its scripted motion.

Entry points (all pure functions of time, world ENU frame)::

    robot = GroundRobot(motion=EllipseMotion(centre_m=(0, 0), semi_axes_m=(2.0, 1.2), speed_m_s=0.25))
    robot.position_w_m(t_s)   # (3,) centre of the body, z = height_m / 2
    robot.velocity_w_m_s(t_s) # (3,) z = 0
    robot.yaw_rad(t_s)        # heading of the body +x axis (direction of travel), rad from east
    robot.tag_centre_w_m(t_s) # (3,) centre of the ArUco tag = centre of the top face, z = height_m
    robot.R_w_o(t_s)          # 3x3 body-to-world rotation (yaw about z)

Motions (``motion_from_dict`` builds them from a scenario's ``object.motion`` mapping; every
motion waits at its start until ``t_start_s`` and then runs on motion time ``tau = t - t_start_s``):

- ``static``: ``position_m: [x, y]``, ``yaw_rad``.
- ``line``: ``start_m: [x, y]``, ``heading_rad``, ``speed_m_s``; optional ``length_m`` after which
  it stops (default: never).
- ``ellipse``: ``centre_m``, ``semi_axes_m: [a, b]`` (along the rotated x / y axes),
  ``rotation_rad``, ``speed_m_s`` (constant along the path, by arc-length parametrization),
  ``phase_rad`` (start angle of the parametric angle), ``clockwise``.
- ``waypoints``: ``points: [[t_s, x_m, y_m], ...]`` with strictly increasing t, piecewise linear,
  held at the first point before and at the last point after. Heading follows the current
  segment (kept through stops). Times are motion times (``t_start_s`` shifts them too).

Velocity is the right derivative (at a waypoint the next segment's velocity).

Faults (``sitl.faults``, ``object_leaves``): ``DashedMotion(base, dashes)`` adds ``Dash`` excursions, straight
out-and-back runs off the path, to any motion (``with_dashes(robot, dashes)`` gives the robot that runs them).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

DEFAULT_COLOUR_RGB = (220, 30, 20)  # saturated red: OpenCV HSV hue ~1, S ~230


def _require(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


def _finite(*vals: float) -> bool:
    return all(math.isfinite(float(v)) for v in vals)


@dataclass(frozen=True)
class StaticMotion:
    position_m: tuple[float, float] = (0.0, 0.0)
    yaw_rad: float = 0.0
    t_start_s: float = 0.0

    def state(self, tau_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(xy_m, v_xy_m_s, yaw_rad) at motion time tau_s >= 0."""
        return np.asarray(self.position_m, float), np.zeros(2), self.yaw_rad


@dataclass(frozen=True)
class LineMotion:
    start_m: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_m_s: float = 0.25
    length_m: float = math.inf
    t_start_s: float = 0.0

    def __post_init__(self) -> None:
        _require(self.speed_m_s >= 0 and _finite(self.speed_m_s), f"speed_m_s must be >= 0, got {self.speed_m_s}")
        _require(self.length_m > 0, f"length_m must be > 0, got {self.length_m}")

    def state(self, tau_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        u = np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
        s = self.speed_m_s * tau_s
        moving = s < self.length_m
        s = min(s, self.length_m)
        v = self.speed_m_s * u if moving else np.zeros(2)
        return np.asarray(self.start_m, float) + s * u, v, self.heading_rad


@dataclass(frozen=True)
class EllipseMotion:
    centre_m: tuple[float, float] = (0.0, 0.0)
    semi_axes_m: tuple[float, float] = (2.0, 1.2)
    rotation_rad: float = 0.0
    speed_m_s: float = 0.25
    phase_rad: float = 0.0
    clockwise: bool = False
    t_start_s: float = 0.0
    _table: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a, b = self.semi_axes_m
        _require(a > 0 and b > 0 and _finite(a, b), f"semi_axes_m must be > 0, got {self.semi_axes_m}")
        _require(self.speed_m_s > 0 and _finite(self.speed_m_s), f"speed_m_s must be > 0, got {self.speed_m_s}")
        theta = np.linspace(0.0, 2.0 * math.pi, 4097)
        ds = np.hypot(a * np.sin(theta), b * np.cos(theta))
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(theta))])
        object.__setattr__(self, "_table", (s, theta))

    @property
    def perimeter_m(self) -> float:
        return float(self._table[0][-1])

    @property
    def period_s(self) -> float:
        return self.perimeter_m / self.speed_m_s

    def state(self, tau_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        a, b = self.semi_axes_m
        s_tab, th_tab = self._table
        sgn = -1.0 if self.clockwise else 1.0
        # arc length from phase_rad, travelled in the direction of sgn
        s0 = float(np.interp(self.phase_rad % (2 * math.pi), th_tab, s_tab))
        s = (s0 + sgn * self.speed_m_s * tau_s) % self.perimeter_m
        th = float(np.interp(s, s_tab, th_tab))
        cr, sr = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        R = np.array([[cr, -sr], [sr, cr]])
        p = np.asarray(self.centre_m, float) + R @ np.array([a * math.cos(th), b * math.sin(th)])
        tangent = sgn * (R @ np.array([-a * math.sin(th), b * math.cos(th)]))
        u = tangent / np.linalg.norm(tangent)
        return p, self.speed_m_s * u, math.atan2(u[1], u[0])


@dataclass(frozen=True)
class WaypointMotion:
    points: tuple[tuple[float, float, float], ...]  # (t_s, x_m, y_m)
    t_start_s: float = 0.0
    _segments: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        _require(pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 1,
                 "points must be a list of [t_s, x_m, y_m]")  # fmt: skip
        _require(bool(np.all(np.isfinite(pts))), "points must be finite")
        _require(bool(np.all(np.diff(pts[:, 0]) > 0)), "points: times must be strictly increasing")
        t, xy = pts[:, 0], pts[:, 1:]
        vel = np.diff(xy, axis=0) / np.diff(t)[:, None]
        heading = np.arctan2(vel[:, 1], vel[:, 0])
        moving = np.linalg.norm(vel, axis=1) > 1e-9
        # a stop keeps the heading of the last moving segment (before any motion: the first one's)
        last_h = heading[int(np.argmax(moving))] if moving.any() else 0.0
        for i in range(len(vel)):
            last_h = heading[i] if moving[i] else last_h
            heading[i] = last_h
        object.__setattr__(self, "_segments", (t, xy, vel, heading))

    def state(self, tau_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        t, xy, vel, heading = self._segments
        if len(vel) == 0 or tau_s < t[0]:
            return xy[0].copy(), np.zeros(2), float(heading[0]) if len(heading) else 0.0
        if tau_s >= t[-1]:
            return xy[-1].copy(), np.zeros(2), float(heading[-1])
        i = int(np.searchsorted(t, tau_s, side="right") - 1)
        return xy[i] + vel[i] * (tau_s - t[i]), vel[i].copy(), float(heading[i])


@dataclass(frozen=True)
class Dash:
    """A straight out-and-back excursion off the path (the ``object_leaves`` fault), world ENU.

    For ``t0_s <= t < t1_s`` the object is displaced by ``d(t) u``, u = (cos heading_rad, sin heading_rad),
    d(t) = min(speed_m_s (t - t0_s), distance_m, speed_m_s (t1_s - t)) m: it runs off at ``speed_m_s``,
    waits ``distance_m`` away and runs back, on its path again at t1_s (a triangle, peak below distance_m,
    when the window is shorter than 2 distance_m / speed_m_s). Continuous in position.
    """

    t0_s: float
    t1_s: float
    heading_rad: float
    distance_m: float = 12.0
    speed_m_s: float = 4.0

    def __post_init__(self) -> None:
        _require(_finite(self.t0_s, self.t1_s, self.heading_rad) and self.t1_s > self.t0_s,
                 f"dash window must be finite with t1_s > t0_s, got {self.t0_s}..{self.t1_s}")  # fmt: skip
        _require(self.distance_m > 0 and self.speed_m_s > 0 and _finite(self.distance_m, self.speed_m_s),
                 "dash distance_m and speed_m_s must be > 0")  # fmt: skip

    def offset(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(offset_xy_m, offset velocity_xy_m_s) at time t_s (zero outside the window; right derivative)."""
        if not self.t0_s <= t_s < self.t1_s:
            return np.zeros(2), np.zeros(2)
        u = np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
        out, back = self.speed_m_s * (t_s - self.t0_s), self.speed_m_s * (self.t1_s - t_s)
        d = min(out, self.distance_m, back)
        if out < self.distance_m and out <= back:
            rate = self.speed_m_s  # running off
        elif back < self.distance_m:
            rate = -self.speed_m_s  # running back
        else:
            rate = 0.0  # waiting distance_m away
        return d * u, rate * u


@dataclass(frozen=True)
class DashedMotion:
    """A base motion with ``Dash`` excursions added (faults). Runs on absolute time (``t_start_s`` = 0): the base
    motion keeps its own start (waits at its start until then), the dashes use absolute times."""

    base: StaticMotion | LineMotion | EllipseMotion | WaypointMotion
    dashes: tuple[Dash, ...] = ()
    t_start_s: float = 0.0

    def state(self, tau_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(xy_m, v_xy_m_s, yaw_rad) at time tau_s (= t_s: this motion starts at 0); the yaw is the base path's."""
        t0 = self.base.t_start_s
        xy, v, yaw = self.base.state(max(0.0, tau_s - t0))
        if tau_s < t0:
            v = np.zeros(2)
        for d in self.dashes:
            dxy, dv = d.offset(tau_s)
            xy, v = xy + dxy, v + dv
        return xy, v, yaw


Motion = StaticMotion | LineMotion | EllipseMotion | WaypointMotion | DashedMotion


@dataclass(frozen=True)
class ArucoTag:
    dictionary: str = "DICT_4X4_50"
    id: int = 0
    size_m: float = 0.2  # side of the marker's black border square

    def __post_init__(self) -> None:
        _require(hasattr(cv2.aruco, self.dictionary) and self.dictionary.startswith("DICT_"),
                 f"dictionary: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")  # fmt: skip
        n = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        _require(0 <= self.id < n, f"id {self.id} out of range for {self.dictionary} (0..{n - 1})")
        _require(self.size_m > 0, f"size_m must be > 0, got {self.size_m}")


@dataclass(frozen=True)
class GroundRobot:
    """A box robot of ``size_m = (length, width, height)`` (m); coloured sides, a white top with the tag centred."""

    motion: Motion = field(default_factory=StaticMotion)
    size_m: tuple[float, float, float] = (0.25, 0.25, 0.2)
    colour_rgb: tuple[int, int, int] = DEFAULT_COLOUR_RGB
    tag: ArucoTag = field(default_factory=ArucoTag)

    def __post_init__(self) -> None:
        _require(len(self.size_m) == 3 and all(0 < s < 5 for s in self.size_m),
                 f"size_m must be 3 lengths in (0, 5) m, got {self.size_m}")  # fmt: skip
        _require(self.tag.size_m <= min(self.size_m[:2]),
                 f"aruco.size_m {self.tag.size_m} does not fit on the top face {self.size_m[:2]}")  # fmt: skip
        _require(len(self.colour_rgb) == 3 and all(0 <= int(c) <= 255 for c in self.colour_rgb),
                 f"colour_rgb must be 3 values 0..255, got {self.colour_rgb}")  # fmt: skip

    @property
    def height_m(self) -> float:
        return self.size_m[2]

    def _state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        if not math.isfinite(t_s):
            raise ValueError(f"time must be finite, got {t_s}")
        return self.motion.state(max(0.0, t_s - self.motion.t_start_s))

    def position_w_m(self, t_s: float) -> np.ndarray:
        """Centre of the body in world ENU, m (z = height / 2)."""
        xy, _, _ = self._state(t_s)
        return np.array([xy[0], xy[1], 0.5 * self.height_m])

    def tag_centre_w_m(self, t_s: float) -> np.ndarray:
        """Centre of the top face (= of the ArUco tag) in world ENU, m (z = height)."""
        xy, _, _ = self._state(t_s)
        return np.array([xy[0], xy[1], self.height_m])

    def velocity_w_m_s(self, t_s: float) -> np.ndarray:
        """Velocity in world ENU, m/s (right derivative; zero before t_start_s)."""
        if t_s < self.motion.t_start_s:
            return np.zeros(3)
        _, v, _ = self._state(t_s)
        return np.array([v[0], v[1], 0.0])

    def yaw_rad(self, t_s: float) -> float:
        """Heading of the body +x axis, rad counter-clockwise from east."""
        return float(self._state(t_s)[2])

    def R_w_o(self, t_s: float) -> np.ndarray:
        """Body-to-world rotation (yaw about world z)."""
        c, s = math.cos(self.yaw_rad(t_s)), math.sin(self.yaw_rad(t_s))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def with_dashes(robot: GroundRobot, dashes) -> GroundRobot:
    """``robot`` with ``Dash`` excursions added to its motion (the same robot when there are none)."""
    dashes = tuple(dashes)
    if not dashes:
        return robot
    return dataclasses.replace(robot, motion=DashedMotion(robot.motion, dashes))


def _pair(d: dict, key: str, default=None) -> tuple[float, float]:
    v = d.get(key, default)
    _require(isinstance(v, list | tuple) and len(v) == 2 and all(_is_num(x) for x in v),
             f"{key} must be a list of two numbers, got {v!r}")  # fmt: skip
    return float(v[0]), float(v[1])


def _is_num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _num(d: dict, key: str, default=None) -> float:
    v = d.get(key, default)
    _require(_is_num(v), f"{key} must be a finite number, got {v!r}")
    return float(v)


_MOTION_KEYS = {
    "static": {"type", "position_m", "yaw_rad", "t_start_s"},
    "line": {"type", "start_m", "heading_rad", "speed_m_s", "length_m", "t_start_s"},
    "ellipse": {"type", "centre_m", "semi_axes_m", "rotation_rad", "speed_m_s", "phase_rad", "clockwise", "t_start_s"},
    "waypoints": {"type", "points", "t_start_s"},
}


def motion_from_dict(d: dict) -> Motion:
    """Build a motion from its scenario mapping (``type`` selects the kind); ValueError naming the key."""
    _require(isinstance(d, dict), f"motion must be a mapping, got {d!r}")
    kind = d.get("type")
    _require(kind in _MOTION_KEYS, f"type must be one of {sorted(_MOTION_KEYS)}, got {kind!r}")
    unknown = sorted(set(d) - _MOTION_KEYS[kind])
    known = sorted(_MOTION_KEYS[kind])
    _require(not unknown, f"{unknown[0] if unknown else ''}: unknown key for a {kind} motion (known: {known})")
    t0 = _num(d, "t_start_s", 0.0)
    _require(t0 >= 0, f"t_start_s must be >= 0, got {t0}")
    if kind == "static":
        return StaticMotion(_pair(d, "position_m", [0.0, 0.0]), _num(d, "yaw_rad", 0.0), t0)
    if kind == "line":
        length = d.get("length_m")
        return LineMotion(_pair(d, "start_m", [0.0, 0.0]), _num(d, "heading_rad", 0.0), _num(d, "speed_m_s"),
                          math.inf if length is None else _num(d, "length_m"), t0)  # fmt: skip
    if kind == "ellipse":
        cw = d.get("clockwise", False)
        _require(isinstance(cw, bool), f"clockwise must be true or false, got {cw!r}")
        return EllipseMotion(_pair(d, "centre_m", [0.0, 0.0]), _pair(d, "semi_axes_m"), _num(d, "rotation_rad", 0.0),
                             _num(d, "speed_m_s"), _num(d, "phase_rad", 0.0), cw, t0)  # fmt: skip
    pts = d.get("points")
    _require(isinstance(pts, list) and len(pts) >= 1 and all(
        isinstance(p, list | tuple) and len(p) == 3 and all(_is_num(x) for x in p) for p in pts),
        f"points must be a non-empty list of [t_s, x_m, y_m], got {pts!r}")  # fmt: skip
    return WaypointMotion(tuple(tuple(float(x) for x in p) for p in pts), t0)
