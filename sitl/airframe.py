"""Airframe parameters of the simulated multirotor, loaded from a YAML file with a unit on every line.

Frames: body FLU. ``load_airframe()`` without a path gives ``sitl/airframes/default.yaml`` (a
330 mm-class quadrotor, 1.3 kg). Every key is required; unknown keys, wrong types and impossible
values raise ``AirframeError`` naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

DEFAULT_AIRFRAME = Path(__file__).with_name("airframes") / "default.yaml"
GIMBAL_AXES = ("tilt", "pan")


class AirframeError(ValueError):
    """An airframe file is missing, malformed or physically impossible."""


@dataclass(frozen=True)
class GimbalJointSpec:
    """One gimbal joint: ``tilt`` about body +y (positive looks down), ``pan`` about +z (positive left)."""

    axis: str
    min_rad: float
    max_rad: float
    rate_max_rad_s: float
    accel_max_rad_s2: float


@dataclass(frozen=True)
class GimbalSpec:
    """Joints from the body outward (R_C^b = R_1(theta_1) R_2(theta_2)) and their 2nd-order response."""

    natural_freq_rad_s: float
    damping_ratio: float
    joints: tuple[GimbalJointSpec, ...]

    @property
    def n_g(self) -> int:
        return len(self.joints)

    @property
    def axes(self) -> tuple[str, ...]:
        return tuple(j.axis for j in self.joints)


@dataclass(frozen=True)
class ImuSpec:
    """IMU noise model (body FLU)."""

    rate_hz: float
    gyro_noise_density_rad_s_rthz: float
    gyro_bias_walk_rad_s2_rthz: float
    accel_noise_density_m_s2_rthz: float
    accel_bias_walk_m_s3_rthz: float


@dataclass(frozen=True)
class ControllerSpec:
    """Gains of the PX4-like cascaded controllers (per axis x, y, z unless said otherwise)."""

    physics_rate_hz: float
    att_p: tuple[float, float, float]
    rate_p: tuple[float, float, float]
    rate_i: tuple[float, float, float]
    rate_d: tuple[float, float, float]
    rate_max_rad_s: tuple[float, float, float]
    pos_p: tuple[float, float, float]
    vel_p: tuple[float, float, float]
    vel_i: tuple[float, float, float]
    vel_d: tuple[float, float, float]
    tilt_max_rad: float


@dataclass(frozen=True)
class Airframe:
    """Rigid body, rotors, gimbal, IMU and controller gains of one vehicle."""

    name: str
    mass_kg: float
    inertia_diag_kg_m2: tuple[float, float, float]
    gravity_m_s2: float
    drag_n_s_m: tuple[float, float, float]
    angular_drag_n_m_s_rad: tuple[float, float, float]
    ground_clearance_m: float
    rotor_pos_b_m: tuple[tuple[float, float], ...]
    rotor_spin: tuple[int, ...]  # +1 = counter-clockwise seen from above (yaw reaction -km T), -1 = clockwise
    kf_n_s2_rad2: float
    km_m: float
    motor_tau_s: float
    omega_idle_rad_s: float
    omega_max_rad_s: float
    gimbal: GimbalSpec
    imu: ImuSpec
    controller: ControllerSpec
    allocation: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = np.array([p[0] for p in self.rotor_pos_b_m])
        y = np.array([p[1] for p in self.rotor_pos_b_m])
        spin = np.array(self.rotor_spin, dtype=float)
        # [T, Mx, My, Mz] = A @ T_i: r x (0, 0, T) = (y T, -x T, 0); yaw reaction -spin km T.
        A = np.vstack([np.ones_like(x), y, -x, -spin * self.km_m])
        A.setflags(write=False)
        object.__setattr__(self, "allocation", A)

    @property
    def n_rotors(self) -> int:
        return len(self.rotor_spin)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.kf_n_s2_rad2 * self.omega_max_rad_s**2

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust at normalized thrust 1."""
        return self.n_rotors * self.rotor_thrust_max_n

    @property
    def hover_thrust(self) -> float:
        """Normalized thrust that hovers (PX4 MPC_THR_HOVER), m g / max thrust."""
        return self.weight_n / self.max_thrust_n

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.controller.physics_rate_hz


def _get(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict):
        raise AirframeError(f"{where}: expected a mapping")
    if key not in d:
        raise AirframeError(f"{where}.{key}: missing")
    return d[key]


def _num(d: dict, key: str, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    v = _get(d, key, where)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise AirframeError(f"{where}.{key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise AirframeError(f"{where}.{key}: must be > 0, got {v}")
    if nonneg and v < 0:
        raise AirframeError(f"{where}.{key}: must be >= 0, got {v}")
    return float(v)


def _vec(d: dict, key: str, where: str, n: int, *, positive: bool = False, nonneg: bool = False) -> tuple:
    v = _get(d, key, where)
    if not isinstance(v, list) or len(v) != n:
        raise AirframeError(f"{where}.{key}: expected a list of {n} numbers, got {v!r}")
    items = {str(i): x for i, x in enumerate(v)}
    return tuple(_num(items, str(i), f"{where}.{key}", positive=positive, nonneg=nonneg) for i in range(n))


def _check_keys(d: dict, allowed: set[str], where: str) -> None:
    if not isinstance(d, dict):
        raise AirframeError(f"{where}: expected a mapping")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise AirframeError(f"{where}: unknown key(s) {unknown}")


def airframe_from_dict(d: dict) -> Airframe:
    """Validate a parsed airframe mapping."""
    top = {
        "name", "mass_kg", "inertia_diag_kg_m2", "gravity_m_s2", "drag_n_s_m", "angular_drag_n_m_s_rad",
        "ground_clearance_m", "rotors", "kf_n_s2_rad2", "km_m", "motor_tau_s", "omega_idle_rad_s",
        "omega_max_rad_s", "gimbal", "imu", "controller",
    }  # fmt: skip
    _check_keys(d, top, "airframe")
    rotors = _get(d, "rotors", "airframe")
    if not isinstance(rotors, list) or len(rotors) < 4:
        raise AirframeError("airframe.rotors: expected a list of at least 4 rotors")
    pos, spin = [], []
    for i, r in enumerate(rotors):
        where = f"airframe.rotors[{i}]"
        _check_keys(r, {"pos_b_m", "spin"}, where)
        pos.append(_vec(r, "pos_b_m", where, 2))
        s = _get(r, "spin", where)
        if s not in ("ccw", "cw"):
            raise AirframeError(f"{where}.spin: expected 'ccw' or 'cw', got {s!r}")
        spin.append(1 if s == "ccw" else -1)
    g = _get(d, "gimbal", "airframe")
    _check_keys(g, {"natural_freq_rad_s", "damping_ratio", "joints"}, "airframe.gimbal")
    joints_raw = _get(g, "joints", "airframe.gimbal")
    if not isinstance(joints_raw, list) or not 1 <= len(joints_raw) <= 2:
        raise AirframeError("airframe.gimbal.joints: expected 1 (tilt) or 2 joints")
    joints = []
    for i, j in enumerate(joints_raw):
        where = f"airframe.gimbal.joints[{i}]"
        _check_keys(j, {"axis", "min_rad", "max_rad", "rate_max_rad_s", "accel_max_rad_s2"}, where)
        axis = _get(j, "axis", where)
        if axis not in GIMBAL_AXES:
            raise AirframeError(f"{where}.axis: expected one of {GIMBAL_AXES}, got {axis!r}")
        spec = GimbalJointSpec(
            axis, _num(j, "min_rad", where), _num(j, "max_rad", where),
            _num(j, "rate_max_rad_s", where, positive=True), _num(j, "accel_max_rad_s2", where, positive=True),
        )  # fmt: skip
        if spec.min_rad >= spec.max_rad:
            raise AirframeError(f"{where}: min_rad must be < max_rad")
        joints.append(spec)
    if len({j.axis for j in joints}) != len(joints):
        raise AirframeError("airframe.gimbal.joints: each axis at most once")
    gimbal = GimbalSpec(
        _num(g, "natural_freq_rad_s", "airframe.gimbal", positive=True),
        _num(g, "damping_ratio", "airframe.gimbal", positive=True),
        tuple(joints),
    )
    imu_d = _get(d, "imu", "airframe")
    imu_keys = [f for f in ImuSpec.__dataclass_fields__]
    _check_keys(imu_d, set(imu_keys), "airframe.imu")
    imu = ImuSpec(*(_num(imu_d, k, "airframe.imu", nonneg=True) for k in imu_keys))
    if imu.rate_hz <= 0:
        raise AirframeError("airframe.imu.rate_hz: must be > 0")
    c = _get(d, "controller", "airframe")
    c_keys = list(ControllerSpec.__dataclass_fields__)
    _check_keys(c, set(c_keys), "airframe.controller")
    ctrl = ControllerSpec(
        physics_rate_hz=_num(c, "physics_rate_hz", "airframe.controller", positive=True),
        tilt_max_rad=_num(c, "tilt_max_rad", "airframe.controller", positive=True),
        **{
            k: _vec(c, k, "airframe.controller", 3, nonneg=True)
            for k in c_keys
            if k not in ("physics_rate_hz", "tilt_max_rad")
        },
    )
    if ctrl.physics_rate_hz < 500.0:
        raise AirframeError("airframe.controller.physics_rate_hz: must be >= 500 Hz")
    name = _get(d, "name", "airframe")
    if not isinstance(name, str):
        raise AirframeError("airframe.name: expected a string")
    af = Airframe(
        name=name,
        mass_kg=_num(d, "mass_kg", "airframe", positive=True),
        inertia_diag_kg_m2=_vec(d, "inertia_diag_kg_m2", "airframe", 3, positive=True),
        gravity_m_s2=_num(d, "gravity_m_s2", "airframe", positive=True),
        drag_n_s_m=_vec(d, "drag_n_s_m", "airframe", 3, nonneg=True),
        angular_drag_n_m_s_rad=_vec(d, "angular_drag_n_m_s_rad", "airframe", 3, nonneg=True),
        ground_clearance_m=_num(d, "ground_clearance_m", "airframe", nonneg=True),
        rotor_pos_b_m=tuple(pos),
        rotor_spin=tuple(spin),
        kf_n_s2_rad2=_num(d, "kf_n_s2_rad2", "airframe", positive=True),
        km_m=_num(d, "km_m", "airframe", positive=True),
        motor_tau_s=_num(d, "motor_tau_s", "airframe", positive=True),
        omega_idle_rad_s=_num(d, "omega_idle_rad_s", "airframe", nonneg=True),
        omega_max_rad_s=_num(d, "omega_max_rad_s", "airframe", positive=True),
        gimbal=gimbal,
        imu=imu,
        controller=ctrl,
    )
    if af.omega_idle_rad_s >= af.omega_max_rad_s:
        raise AirframeError("airframe.omega_idle_rad_s: must be < omega_max_rad_s")
    if not 0.05 < af.hover_thrust < 0.9:
        raise AirframeError(f"airframe: hover thrust {af.hover_thrust:.3f} of max is not flyable (kf, omega_max, mass)")
    if np.linalg.matrix_rank(af.allocation) < 4:
        raise AirframeError("airframe.rotors: the layout cannot produce independent thrust, roll, pitch and yaw")
    return af


def load_airframe(path: str | Path | None = None) -> Airframe:
    """Load and validate an airframe YAML file (default: ``sitl/airframes/default.yaml``)."""
    p = Path(path) if path is not None else DEFAULT_AIRFRAME
    if not p.is_file() and path is not None and (DEFAULT_AIRFRAME.parent / f"{path}.yaml").is_file():
        p = DEFAULT_AIRFRAME.parent / f"{path}.yaml"  # a bundled airframe given by name
    try:
        text = p.read_text()
    except OSError as e:
        raise AirframeError(f"cannot read airframe file {p}: {e.strerror}") from None
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise AirframeError(f"{p}: not valid YAML ({e})") from None
    try:
        return airframe_from_dict(d)
    except AirframeError as e:
        raise AirframeError(f"{p}: {e}") from None
