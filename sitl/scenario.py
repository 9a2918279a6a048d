"""Scenarios: world layout, object and its motion, vehicle start pose, duration, camera.

Entry points::

    sc = load_scenario("ellipse")            # a bundled name (sitl/scenarios/<name>.yaml) or a file path
    sc.world()                               # sitl.world.World (texture built once, cached)
    cam = sc.make_camera(rng)                # sitl.camera.Camera of this world and object
    sc.robot.position_w_m(t_s)               # the object (sitl.objects.GroundRobot)
    sc.vehicle_position_w_m, sc.vehicle_yaw_rad, sc.duration_s, sc.seed
    sc.camera_errors                         # sitl.camera_errors.CameraErrors (make_camera uses it)
    sc.attitude_error(rng)                   # AttitudeErrorProcess for SimVehicle(attitude_error=...), or None
    sc.faults                                # timed faults (sitl.faults.Fault), applied by sitl.runner

Bad input raises :class:`ScenarioError` (a ValueError) with one line naming the file and the key
path, e.g. ``scenario line.yaml: object.motion.speed_m_s must be a finite number, got 'fast'``.

Schema (every key except ``object.motion`` is optional; defaults in brackets; world ENU, metres)::

    name: ellipse                     # [file stem]
    description: "..."                # free text
    duration_s: 90.0                  # s, length of a run [60]
    seed: 0                           # seed of the camera noise (and other scenario randomness) [0]
    world:
      extent_m: [-12, 12, -12, 12]    # m, [x_min, x_max, y_min, y_max] of the textured ground image
      m_per_px: 0.01                  # m per texture pixel [0.01]
      base: white                     # white | textured: kind of the whole extent [white]
      seed: 0                         # texture seed [0]
      areas:                          # painted over the base, in order
        - {kind: textured, rect_m: [x_min, x_max, y_min, y_max]}
      walls:                          # axis-aligned boxes standing on the ground (a wall: a thin one)
        - {position_m: [x, y], size_m: [sx, sy, sz], texture: textured | white, seed: 0}
      boxes:                          # the same keys as walls [texture textured, seed 0]
        - {position_m: [x, y], size_m: [sx, sy, sz], texture: textured, seed: 4}
    object:
      size_m: [0.25, 0.25, 0.2]       # m, length (along heading), width, height of the box
      colour_rgb: [220, 30, 20]       # side colour (saturated red: OpenCV hue ~1)
      aruco: {dictionary: DICT_4X4_50, id: 0, size_m: 0.2}    # tag centred on the white top face, side in m
      motion: {type: static | line | ellipse | waypoints, ...}  # see sitl/objects.py
    vehicle:
      position_m: [x, y, z]           # m, start position (z = 0: landed) [0, 0, 0]
      yaw_rad: 0.0                    # rad, start heading (ENU, from east) [0]
    camera:                           # sitl.camera.CameraSpec fields [defaults = config/default.yaml camera]
      width_px: 640, height_px: 480, fx_px: 457.0, fy_px: 457.0, cx_px: 319.5, cy_px: 239.5,
      depth_min_m: 0.25, depth_max_m: 9.0, rate_hz: 30.0,
      rgb_noise_std: 2.0, depth_noise_std0_m: 0.0015, depth_noise_std_per_m: 0.0012   # legacy noise model
    camera_errors:                    # omitted: the legacy model (the camera.* noise above only)
                                      # l515 | off | a mapping of sections over the l515 values
      depth: {std0_m: 0.0023, std_per_m: 0.0, std_per_m2: 0.00016, bias_per_m: 0.0015}   # or off
      pixel_noise: {std_dn: 2.0}      # DN per channel, or off
      blur: {defocus_sigma_px: 0.5, exposure_s: 0.008}  # px, s; or off
      latency: {mean_s: 0.030, jitter_s: 0.005}         # s, uniform +- jitter; or off
      attitude: {tilt_std_rad: 0.00873, yaw_std_rad: 0.01745, tau_s: 20.0}  # rad, s; or off
    faults:                           # timed faults, off unless listed (sitl/faults.py, docs/sitl.md) [none]
      - {kind: link_drop, t_s: 20.0, duration_s: 2.0}        # s on the simulated clock; + the kind's params
      - gcs_mode_switch@30:mode=POSCTL                        # or the --fault grammar as a string
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .camera import Camera, CameraSpec
from .camera_errors import AttitudeError, AttitudeErrorProcess, BlurError, CameraErrors, DepthError, LatencyError
from .faults import Fault, FaultError, faults_from_list
from .objects import ArucoTag, GroundRobot, motion_from_dict
from .world import Area, Box, World, WorldLayout, build_world

SCENARIO_DIR = Path(__file__).with_name("scenarios")


class ScenarioError(ValueError):
    """A scenario that cannot be loaded; the message is one line naming the file and key."""


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` as a number (YAML 1.2)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    seed: int
    layout: WorldLayout
    robot: GroundRobot
    vehicle_position_w_m: tuple[float, float, float]
    vehicle_yaw_rad: float
    camera: CameraSpec
    source: str
    camera_errors: CameraErrors | None = None  # None: the legacy model, CameraErrors.legacy(camera)
    faults: tuple[Fault, ...] = ()  # timed faults (sitl.faults), applied by the runner

    def world(self) -> World:
        """The ground and its boxes / walls (textures generated on first use, cached per layout)."""
        return build_world(self.layout)

    @property
    def errors(self) -> CameraErrors:
        """The camera error model in effect (the legacy one when the scenario has no ``camera_errors``)."""
        return self.camera_errors if self.camera_errors is not None else CameraErrors.legacy(self.camera)

    def make_camera(self, rng: np.random.Generator | None = None) -> Camera:
        """A renderer of this scenario's world and object with its camera errors; noise from ``rng``
        [default_rng(seed)]."""
        rng = rng if rng is not None else np.random.default_rng(self.seed)
        return Camera(self.camera, self.world(), [self.robot], rng, errors=self.errors)

    def attitude_error(self, rng: np.random.Generator) -> AttitudeErrorProcess | None:
        """The autopilot attitude-estimate error process for ``SimVehicle(attitude_error=...)``, or None if off."""
        spec = self.errors.attitude
        return AttitudeErrorProcess(spec, rng) if spec is not None else None


def scenario_names() -> list[str]:
    """Names of the bundled scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a bundled scenario by name, or any scenario file by path; ScenarioError on bad input."""
    p = Path(name_or_path)
    if not p.is_file() and p.suffix == "" and len(p.parts) == 1:
        p = SCENARIO_DIR / f"{name_or_path}.yaml"
        if not p.is_file():
            raise ScenarioError(f"unknown scenario {str(name_or_path)!r}; bundled: {', '.join(scenario_names())}")
    if not p.is_file():
        raise ScenarioError(f"scenario file {str(name_or_path)!r} not found")
    try:
        d = yaml.load(p.read_text(), Loader=_Loader)  # noqa: S506 - SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f" at line {mark.line + 1}" if mark else ""
        raise ScenarioError(f"scenario {p.name}: YAML syntax error{where}: {exc.problem}") from None
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario {p.name}: cannot read: {exc}") from None
    return scenario_from_dict(d, source=p.name, default_name=p.stem)


# -- validation helpers: each raises _Bad(key path, message) ---------------------------------------


MAX_ERROR_CHARS = 160  # an error quotes at most this much (path, rule and a short excerpt of the value)


class _Bad(Exception):
    """A bad key: ``path`` ending in "." is a prefix of a message that starts with the key. The message is cut
    at ``MAX_ERROR_CHARS``: a quoted value (a whole file read as a string, say) is only excerpted."""

    def __init__(self, path: str, msg: str) -> None:
        if not path or path.endswith("."):
            text = path + msg
        else:
            text = f"{path}{' ' if msg.startswith(('must', 'is ')) else ': '}{msg}"
        if len(text) > MAX_ERROR_CHARS:
            text = text[: MAX_ERROR_CHARS - 3] + "..."
        super().__init__(text)


def _is_num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _map(d, path: str, allowed: set[str]) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise _Bad(path, f"must be a mapping, got {d!r}")
    for k in d:
        if k not in allowed:
            raise _Bad(f"{path}.{k}" if path else str(k), f"is not a known key (known: {', '.join(sorted(allowed))})")
    return d


def _num(d: dict, key: str, path: str, default=None, *, positive: bool = False) -> float:
    v = d.get(key, default)
    if not _is_num(v) or (positive and v <= 0):
        raise _Bad(f"{path}{key}", f"must be a {'positive' if positive else 'finite'} number, got {v!r}")
    return float(v)


def _vec(d: dict, key: str, path: str, n: int, default=None) -> tuple[float, ...]:
    v = d.get(key, default)
    if not (isinstance(v, list | tuple) and len(v) == n and all(_is_num(x) for x in v)):
        raise _Bad(f"{path}{key}", f"must be a list of {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _int(d: dict, key: str, path: str, default=None) -> int:
    v = d.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool):
        raise _Bad(f"{path}{key}", f"must be an integer, got {v!r}")
    return v


def _boxes(w: dict, key: str) -> list[Box]:
    items = w.get(key, []) or []
    if not isinstance(items, list):
        raise _Bad(f"world.{key}", "must be a list of {position_m, size_m, texture, seed}")
    out = []
    for i, b in enumerate(items):
        path = f"world.{key}[{i}]"
        b = _map(b, path, {"position_m", "size_m", "texture", "seed"})
        texture = b.get("texture", "textured")
        if texture not in ("white", "textured"):
            raise _Bad(f"{path}.texture", f"must be white or textured, got {texture!r}")
        try:
            out.append(Box(_vec(b, "position_m", path + ".", 2), _vec(b, "size_m", path + ".", 3), texture,
                           _int(b, "seed", path + ".", 0)))  # fmt: skip
        except ValueError as exc:
            raise _Bad(path + ".", str(exc)) from None
    return out


def _layout(d: dict) -> WorldLayout:
    w = _map(d.get("world"), "world", {"extent_m", "m_per_px", "base", "seed", "areas", "walls", "boxes"})
    base = w.get("base", "white")
    if base not in ("white", "textured"):
        raise _Bad("world.base", f"must be white or textured, got {base!r}")
    areas_in = w.get("areas", []) or []
    if not isinstance(areas_in, list):
        raise _Bad("world.areas", "must be a list of {kind, rect_m}")
    areas = []
    for i, a in enumerate(areas_in):
        path = f"world.areas[{i}]"
        a = _map(a, path, {"kind", "rect_m"})
        try:
            areas.append(Area(a.get("kind"), _vec(a, "rect_m", path + ".", 4)))
        except ValueError as exc:
            raise _Bad(path + ".", str(exc)) from None
    try:
        return WorldLayout(
            extent_m=_vec(w, "extent_m", "world.", 4, [-12.0, 12.0, -12.0, 12.0]),
            m_per_px=_num(w, "m_per_px", "world.", 0.01, positive=True),
            base=base,
            areas=tuple(areas),
            seed=_int(w, "seed", "world.", 0),
            boxes=tuple(_boxes(w, "walls") + _boxes(w, "boxes")),
        )
    except ValueError as exc:
        raise _Bad("world.", str(exc)) from None


def _robot(d: dict) -> GroundRobot:
    o = _map(d.get("object"), "object", {"size_m", "colour_rgb", "aruco", "motion"})
    if "motion" not in o:
        raise _Bad("object.motion", "is required (type: static | line | ellipse | waypoints)")
    if not isinstance(o["motion"], dict):
        raise _Bad("object.motion", f"must be a mapping with a type, got {o['motion']!r}")
    try:
        motion = motion_from_dict(o["motion"])
    except ValueError as exc:
        raise _Bad("object.motion.", str(exc)) from None
    t = _map(o.get("aruco"), "object.aruco", {"dictionary", "id", "size_m"})
    colour = o.get("colour_rgb", [220, 30, 20])
    if not (isinstance(colour, list) and len(colour) == 3 and all(type(c) is int and 0 <= c <= 255 for c in colour)):
        raise _Bad("object.colour_rgb", f"must be 3 integers 0..255, got {colour!r}")
    try:
        tag = ArucoTag(str(t.get("dictionary", "DICT_4X4_50")), _int(t, "id", "object.aruco.", 0),
                       _num(t, "size_m", "object.aruco.", 0.2, positive=True))  # fmt: skip
    except ValueError as exc:
        raise _Bad("object.aruco.", str(exc)) from None
    try:
        return GroundRobot(motion=motion, size_m=_vec(o, "size_m", "object.", 3, [0.25, 0.25, 0.2]),
                           colour_rgb=tuple(colour), tag=tag)  # fmt: skip
    except ValueError as exc:
        raise _Bad("object.", str(exc)) from None


def _camera(d: dict) -> CameraSpec:
    fields = {f.name: f for f in dataclasses.fields(CameraSpec)}
    c = _map(d.get("camera"), "camera", set(fields))
    kw = {}
    for k in c:
        if k in ("width_px", "height_px"):
            kw[k] = _int(c, k, "camera.")
        else:
            kw[k] = _num(c, k, "camera.")
    try:
        return CameraSpec(**kw)
    except ValueError as exc:
        raise _Bad("camera.", str(exc)) from None


_ERROR_SECTIONS = {  # section -> its keys (the fields of its camera_errors dataclass)
    name: {f.name for f in dataclasses.fields(cls)}
    for name, cls in (("depth", DepthError), ("blur", BlurError), ("latency", LatencyError),
                      ("attitude", AttitudeError))
}  # fmt: skip


def _camera_errors(d: dict) -> CameraErrors | None:
    """``camera_errors``: absent -> None (legacy); l515 / off; or a mapping of sections over the l515 values."""
    if "camera_errors" not in d:
        return None
    e = d["camera_errors"]
    if e is False or e == "off":
        return CameraErrors.off()
    if e == "l515" or e is True:
        return CameraErrors.l515()
    e = _map(e, "camera_errors", {"pixel_noise", *_ERROR_SECTIONS})
    base = CameraErrors.l515()
    kw = {}
    for name, keys in _ERROR_SECTIONS.items():
        if name not in e:
            continue
        sec = e[name]
        if sec is False or sec == "off":
            kw[name] = None
            continue
        sec = _map(sec, f"camera_errors.{name}", keys)
        path = f"camera_errors.{name}."
        vals = {k: _int(sec, k, path) if k == "max_samples" else _num(sec, k, path) for k in sec}
        try:
            kw[name] = dataclasses.replace(getattr(base, name), **vals)
        except ValueError as exc:
            raise _Bad(f"camera_errors.{name}.", str(exc)) from None
    if "pixel_noise" in e:
        sec = e["pixel_noise"]
        if sec is False or sec == "off":
            kw["pixel_noise_std_dn"] = 0.0
        else:
            sec = _map(sec, "camera_errors.pixel_noise", {"std_dn"})
            kw["pixel_noise_std_dn"] = _num(sec, "std_dn", "camera_errors.pixel_noise.", base.pixel_noise_std_dn)
    try:
        return dataclasses.replace(base, **kw)
    except ValueError as exc:
        raise _Bad("camera_errors.", str(exc)) from None


def _camera_errors_checked(d: dict) -> CameraErrors | None:
    errors = _camera_errors(d)
    legacy = {"rgb_noise_std", "depth_noise_std0_m", "depth_noise_std_per_m"} & set(d.get("camera") or {})
    if errors is not None and legacy:
        key = sorted(legacy)[0]
        raise _Bad(f"camera.{key}", "is the legacy noise model; with camera_errors set the noise there instead")
    return errors


def _faults(d: dict) -> tuple[Fault, ...]:
    try:
        return faults_from_list(d.get("faults"))
    except FaultError as exc:
        raise _Bad("", str(exc)) from None


def scenario_from_dict(d, source: str = "<dict>", default_name: str = "scenario") -> Scenario:
    """Validate a scenario mapping; ScenarioError naming ``source`` and the key path."""
    try:
        d = _map(d, "", {"name", "description", "duration_s", "seed", "world", "object", "vehicle", "camera",
                         "camera_errors", "faults"})  # fmt: skip
        if not d:
            raise _Bad("", "is empty (needs at least object.motion)")
        v = _map(d.get("vehicle"), "vehicle", {"position_m", "yaw_rad"})
        pos = _vec(v, "position_m", "vehicle.", 3, [0.0, 0.0, 0.0])
        if pos[2] < 0:
            raise _Bad("vehicle.position_m", f"must have z >= 0 (above the ground), got {pos[2]}")
        name = d.get("name", default_name)
        if not isinstance(name, str) or not name:
            raise _Bad("name", f"must be a non-empty string, got {name!r}")
        desc = d.get("description", "")
        if not isinstance(desc, str):
            raise _Bad("description", f"must be a string, got {desc!r}")
        return Scenario(
            name=name,
            description=desc.strip(),
            duration_s=_num(d, "duration_s", "", 60.0, positive=True),
            seed=_int(d, "seed", "", 0),
            layout=_layout(d),
            robot=_robot(d),
            vehicle_position_w_m=pos,
            vehicle_yaw_rad=_num(v, "yaw_rad", "vehicle.", 0.0),
            camera=_camera(d),
            source=source,
            camera_errors=_camera_errors_checked(d),
            faults=_faults(d),
        )
    except _Bad as exc:
        raise ScenarioError(f"scenario {source}: {exc}") from None
