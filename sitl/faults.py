"""Timed fault injection for the SITL: what a fault is, its grammar, and its schedule (pure).

A fault is ``Fault(kind, t_s, duration_s, params)``: active on the SITL's simulated clock for
``t_s <= t < t_s + duration_s`` (s). Faults are off unless named (a scenario's ``faults:`` list or
``slot-sitl --fault SPEC``), deterministic (no wall clock, randomness only from seeded generators) and
applied by ``sitl.runner.SitlRunner``, which also logs each start and end in its ground-truth log.

Grammar of one ``--fault`` (also accepted as a string item of a scenario's ``faults:`` list)::

    KIND@T[+DURATION][:KEY=VALUE[,KEY=VALUE...]]      e.g.  link_drop@20+2
                                                            gcs_mode_switch@30:mode=POSCTL
                                                            telemetry_nan@12+1.5:messages=ATTITUDE|ODOMETRY

T and DURATION in seconds of simulated time; a list value joins its items with ``|``. In YAML the
same as a mapping: ``{kind: link_drop, t_s: 20.0, duration_s: 2.0, endpoint: 0}``.

Kinds (parameters with their defaults; ``sitl/runner.py`` and ``docs/sitl.md`` say exactly what each does):

========================  ===================================================================================
``link_drop``             MAVLink neither sent nor received (both directions; datagrams arriving are lost).
                          ``endpoint``: index of the endpoint (0 companion, 1 GCS, then ``--mavlink``) [all]
``telemetry_loss``        one way: nothing sent (telemetry, ACKs, replies), everything received and obeyed.
                          ``endpoint`` as above [all]
``camera_stall``          no frame delivered (frames due in the window are lost; the connection stays open)
``camera_corrupt``        frames delivered corrupted. ``mode``: noise (random payload, valid CRC) | crc
                          (payload bytes overwritten, CRC of the original) | size (header width off by one:
                          ``rgb_len != width*height*3``) | truncated (half the payload, then the next frame) |
                          mixed (noise, crc, size, truncated in turn) [mixed]
``object_occluded``       the object is not drawn (ground truth unchanged)
``object_leaves``         the object dashes straight off its path and back: ``distance_m`` [12] m away at
                          ``speed_m_s`` [4] m/s along ``heading_rad`` (ENU, from east) [its heading at T],
                          back on its path at T + DURATION (ground truth follows it)
``telemetry_nan``         NaN / infinite / absurd values in the state messages. ``values``: nan | inf |
                          absurd | mixed (in turn) [mixed]; ``messages``: names of TELEMETRY_NAN_MESSAGES [all]
``imu_dropout``           HIGHRES_IMU not sent
``autopilot_reboot``      the autopilot's MAVLink side restarts: silent both ways, then a new boot
                          (time_boot_ms from 0); the flight controller keeps holding (see docs/sitl.md)
``gcs_mode_switch``       a ground station sets ``mode`` (POSCTL, HOLD = AUTO.LOITER, LAND, OFFBOARD, ...) at T;
                          with ``restore: true`` the previous mode is set back at T + DURATION [false].
                          DURATION may be omitted (0) unless restore is set.
========================  ===================================================================================

Bad input raises :class:`FaultError` (a ValueError) with one line naming the spec or key, e.g.
``--fault 'link_drop@x+2': t_s must be a finite number >= 0, got 'x'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sitl.autopilot import MODES

KINDS = (
    "link_drop", "telemetry_loss", "camera_stall", "camera_corrupt", "object_occluded", "object_leaves",
    "telemetry_nan", "imu_dropout", "autopilot_reboot", "gcs_mode_switch",
)  # fmt: skip
#: Messages ``telemetry_nan`` corrupts (every float field; integer fields of GLOBAL_POSITION_INT get absurd values).
TELEMETRY_NAN_MESSAGES = (
    "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT", "HIGHRES_IMU",
)  # fmt: skip
CAMERA_CORRUPT_MODES = ("noise", "crc", "size", "truncated")
#: Mode names a ``gcs_mode_switch`` accepts besides the autopilot's own (``sitl.autopilot.MODES``).
MODE_ALIASES = {"HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND", "TAKEOFF": "AUTO.TAKEOFF",
                "POSITION": "POSCTL"}  # fmt: skip
CAMERA_KINDS = ("camera_stall", "camera_corrupt")
OBJECT_KINDS = ("object_occluded", "object_leaves")
LINK_KINDS = ("link_drop", "telemetry_loss")


class FaultError(ValueError):
    """A fault spec that cannot be used; the message is one line naming the spec or key."""


# parameter kinds: (name, rule, default); default None = not set (the runner picks, see the table above)
_INT_INDEX, _POS, _NUM, _BOOL, _MODE, _MESSAGES = "index", "positive", "number", "bool", "mode", "messages"
_PARAMS: dict[str, dict[str, tuple[str | tuple[str, ...], object]]] = {
    "link_drop": {"endpoint": (_INT_INDEX, None)},
    "telemetry_loss": {"endpoint": (_INT_INDEX, None)},
    "camera_stall": {},
    "camera_corrupt": {"mode": (("mixed", *CAMERA_CORRUPT_MODES), "mixed")},
    "object_occluded": {},
    "object_leaves": {"distance_m": (_POS, 12.0), "speed_m_s": (_POS, 4.0), "heading_rad": (_NUM, None)},
    "telemetry_nan": {
        "values": (("mixed", "nan", "inf", "absurd"), "mixed"),
        "messages": (_MESSAGES, TELEMETRY_NAN_MESSAGES),
    },  # fmt: skip
    "imu_dropout": {},
    "autopilot_reboot": {},
    "gcs_mode_switch": {"mode": (_MODE, None), "restore": (_BOOL, False)},
}


@dataclass(frozen=True)
class Fault:
    """One timed fault: ``kind`` (one of ``KINDS``) active for ``t_s <= t < t_s + duration_s`` (s, simulated
    clock); ``params`` with every default filled in (``None`` = chosen by the runner, see the module doc)."""

    kind: str
    t_s: float
    duration_s: float
    params: dict = field(default_factory=dict, compare=True)

    @property
    def end_s(self) -> float:
        """s, when the fault ends (simulated clock)."""
        return self.t_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.t_s <= t_s < self.end_s

    def describe(self) -> dict:
        """JSON-ready record of the fault (the ground-truth log's fault lines carry it)."""
        return {"kind": self.kind, "t_s": self.t_s, "duration_s": self.duration_s,
                "params": {k: list(v) if isinstance(v, tuple) else v for k, v in self.params.items()}}  # fmt: skip


# ------------------------------------------------------------------ validation
def _is_num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _fail(where: str, key: str, msg: str) -> FaultError:
    return FaultError(f"{where}{key} {msg}" if key else f"{where}{msg}")


def _param(kind: str, key: str, value, where: str, from_text: bool):
    rule, _ = _PARAMS[kind][key]
    if from_text:  # CLI text: convert by the rule
        if rule in (_POS, _NUM):
            try:
                value = float(value)
            except ValueError:
                pass
        elif rule == _INT_INDEX:
            value = int(value) if value.strip().isdigit() else value
        elif rule == _BOOL:
            value = {"true": True, "false": False}.get(value.strip().lower(), value)
    if rule == _POS and not (_is_num(value) and value > 0):
        raise _fail(where, key, f"must be a positive number, got {value!r}")
    if rule == _NUM and not _is_num(value):
        raise _fail(where, key, f"must be a finite number, got {value!r}")
    if rule == _INT_INDEX and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise _fail(where, key, f"must be an endpoint index >= 0, got {value!r}")
    if rule == _BOOL and not isinstance(value, bool):
        raise _fail(where, key, f"must be true or false, got {value!r}")
    if rule == _MODE:
        name = MODE_ALIASES.get(str(value).upper(), str(value).upper()) if isinstance(value, str) else None
        if name not in MODES:
            raise _fail(where, key, f"must be one of {', '.join([*MODES, *MODE_ALIASES])}, got {value!r}")
        return name
    if rule == _MESSAGES:
        items = value.split("|") if isinstance(value, str) else value
        if not (isinstance(items, list | tuple) and items and all(isinstance(m, str) for m in items)):
            raise _fail(where, key, f"must be a list of message names, got {value!r}")
        items = tuple(m.strip().upper() for m in items)
        bad = [m for m in items if m not in TELEMETRY_NAN_MESSAGES]
        if bad:
            raise _fail(where, key, f"has {bad[0]!r}, not one of {', '.join(TELEMETRY_NAN_MESSAGES)}")
        return items
    if isinstance(rule, tuple) and value not in rule:
        raise _fail(where, key, f"must be one of {' | '.join(rule)}, got {value!r}")
    return float(value) if rule in (_POS, _NUM) else value


def make_fault(kind, t_s, duration_s, params: dict, where: str = "", from_text: bool = False) -> Fault:
    """A validated Fault; FaultError prefixed with ``where`` (e.g. ``"faults[0]."``) naming the key."""
    if kind not in KINDS:
        raise _fail(where, "kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    if not (_is_num(t_s) and t_s >= 0):
        raise _fail(where, "t_s", f"must be a finite number >= 0, got {t_s!r}")
    instant = kind == "gcs_mode_switch"
    if duration_s is None and instant:
        duration_s = 0.0
    if duration_s is None:
        raise _fail(where, "duration_s", "is required for " + kind + " (s > 0: KIND@T+DURATION)")
    if not (_is_num(duration_s) and (duration_s >= 0 if instant else duration_s > 0)):
        need = "a finite number >= 0" if instant else "a positive number (s)"
        raise _fail(where, "duration_s", f"must be {need}, got {duration_s!r}")
    spec = _PARAMS[kind]
    for key in params:
        if key not in spec:
            known = ", ".join(sorted(spec)) or "none"
            raise _fail(where, str(key), f"is not a parameter of {kind} (known: {known})")
    out = {}
    for key, (_, default) in spec.items():
        out[key] = _param(kind, key, params[key], where, from_text) if key in params else default
    if instant and out["mode"] is None:
        raise _fail(where, "mode", "is required for gcs_mode_switch (e.g. mode=POSCTL)")
    if instant and out["restore"] and duration_s <= 0:
        raise _fail(where, "duration_s", "must be > 0 with restore (the mode is set back at t_s + duration_s)")
    return Fault(kind, float(t_s), float(duration_s), out)


def parse_fault_spec(spec: str) -> Fault:
    """``KIND@T[+DURATION][:KEY=VALUE,...]`` -> Fault; FaultError ``--fault 'SPEC': ...`` on bad input."""
    where = f"--fault {spec!r}: "
    if not isinstance(spec, str) or "@" not in spec:
        raise FaultError(f"{where}expected KIND@T[+DURATION][:KEY=VALUE,...], e.g. link_drop@20+2")
    head, _, rest = spec.partition(":")
    kind, _, when = head.partition("@")
    kind = kind.strip()
    t_txt, plus, d_txt = when.partition("+")

    def num(txt: str):
        try:
            return float(txt)
        except ValueError:
            return txt.strip()

    params = {}
    if rest.strip():
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            if not eq or not key.strip():
                raise FaultError(f"{where}parameter {item!r} is not KEY=VALUE")
            params[key.strip()] = value.strip()
    return make_fault(kind, num(t_txt), num(d_txt) if plus else None, params, where, from_text=True)


def fault_from_item(item, index: int) -> Fault:
    """One item of a scenario's ``faults:`` list: a mapping ``{kind, t_s, duration_s, ...params}`` or a spec
    string; FaultError naming ``faults[index]``."""
    where = f"faults[{index}]."
    if isinstance(item, str):
        try:
            return parse_fault_spec(item)
        except FaultError as exc:
            prefix = f"--fault {item!r}: "
            raise FaultError(f"faults[{index}]: {str(exc).removeprefix(prefix)}") from None
    if not isinstance(item, dict):
        raise FaultError(f"faults[{index}] must be a mapping {{kind, t_s, duration_s, ...}} or a spec, got {item!r}")
    params = {k: v for k, v in item.items() if k not in ("kind", "t_s", "duration_s")}
    return make_fault(item.get("kind"), item.get("t_s"), item.get("duration_s"), params, where)


def faults_from_list(items) -> tuple[Fault, ...]:
    """A scenario's ``faults:`` value (None or a list) -> faults, checked with ``check_schedule``."""
    if items is None:
        return ()
    if not isinstance(items, list):
        raise FaultError(f"faults must be a list of {{kind, t_s, duration_s, ...}}, got {items!r}")
    faults = tuple(fault_from_item(x, i) for i, x in enumerate(items))
    check_schedule(faults)
    return faults


def check_schedule(faults) -> None:
    """FaultError if two faults of one kind overlap in time (each kind is one switch: on, then off)."""
    by_kind: dict[str, list[Fault]] = {}
    for f in faults:
        by_kind.setdefault(f.kind, []).append(f)
    for kind, fs in by_kind.items():
        fs = sorted(fs, key=lambda f: f.t_s)
        for a, b in zip(fs, fs[1:]):
            if b.t_s < a.end_s or (a.duration_s == 0 and b.t_s == a.t_s):
                raise FaultError(f"faults: two {kind} faults overlap (at {a.t_s:g} s for {a.duration_s:g} s "
                                 f"and at {b.t_s:g} s)")  # fmt: skip


class FaultSchedule:
    """The faults of one run, in start order; pure functions of the simulated time t (s)."""

    def __init__(self, faults=()) -> None:
        self.faults: tuple[Fault, ...] = tuple(sorted(faults, key=lambda f: (f.t_s, KINDS.index(f.kind))))
        check_schedule(self.faults)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def __iter__(self):
        return iter(self.faults)

    def active(self, t_s: float) -> tuple[Fault, ...]:
        """The faults active at t_s (an instant fault, duration 0, is never active; only its events happen)."""
        return tuple(f for f in self.faults if f.active(t_s))

    def of_kind(self, kind: str) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.kind == kind)


# ------------------------------------------------------------------ pure effects
def nan_value(n: int, values: str, sign: int = 1) -> float:
    """The value a ``telemetry_nan`` fault writes into every float field of its n-th corrupted message (n >= 0):
    nan -> NaN; inf -> +inf / -inf alternating; absurd -> +1e9 / -1e9 alternating (finite, as float32);
    mixed -> NaN, +-inf, +-1e9 in turn. ``sign`` flips the sign of the non-NaN values."""
    pick = {"nan": 0, "inf": 1, "absurd": 2}.get(values, n % 3)
    period = 3 if values == "mixed" else 1
    s = sign if (n // period) % 2 == 0 else -sign
    return (math.nan, s * math.inf, s * 1.0e9)[pick]


def corrupt_mode(n: int, mode: str) -> str:
    """The corruption of the n-th frame (n >= 0) of a ``camera_corrupt`` fault: ``mode`` itself, or for mixed
    noise, crc, size, truncated in turn."""
    return CAMERA_CORRUPT_MODES[n % len(CAMERA_CORRUPT_MODES)] if mode == "mixed" else mode


__all__ = [
    "CAMERA_CORRUPT_MODES",
    "KINDS",
    "MODE_ALIASES",
    "TELEMETRY_NAN_MESSAGES",
    "Fault",
    "FaultError",
    "FaultSchedule",
    "check_schedule",
    "corrupt_mode",
    "fault_from_item",
    "faults_from_list",
    "make_fault",
    "nan_value",
    "parse_fault_spec",
]
