"""Supervisor: the fallback policy for failed plans and the sanitizer every setpoint passes.

Policy (per control cycle, on the low-level planner's :class:`PlanResult`):

1. A usable plan (status OK / NOT_CONVERGED) with finite setpoints is sent (after sanitizing) and
   kept as the last good plan; the failure counter is reset.
2. A failed plan (FAILED, or any non-finite setpoint) counts a consecutive failure. For up to
   ``failsafe.max_consecutive_solver_failures`` cycles in a row the setpoint is read off the last
   good plan shifted by the time elapsed since it was made (source ``fallback_shifted``), as long as
   that plan still covers the lookahead.
3. After that (or without a usable previous plan): a level-attitude, hover-thrust setpoint at the
   current heading with the gimbal held (source ``fallback_hover``).

Sanitizing (every setpoint, including the fallbacks): the attitude quaternion is normalized and its
tilt clipped to ``failsafe.max_tilt_rad`` (heading kept), body rates clipped to
``sl_mpc.body_rate_max_rad_s``, normalized thrust to [0, 1], gimbal angles and rates to each joint's
limits. A setpoint with any non-finite entry or a wrong shape is never passed on: it is replaced by
the hover setpoint and counted in ``rejected``. Pure: time is an argument, nothing reads a clock.

Frames: world ENU, body FLU, quaternions (w, x, y, z); gimbal joints from the body outward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..geometry import euler_to_quat, quat_to_euler, quat_to_rot
from ..planning.quadrotor_model import StateLayout
from ..planning.result import PlanResult
from ..planning.sl_mpc import attitude_from_thrust_axis

SOURCES = ("sl_mpc", "pampc", "fallback_shifted", "fallback_hover")


def resample_rows(rows: np.ndarray, t0_s: float, dt_s: float, t_s: float, n: int, out_dt_s: float) -> np.ndarray:
    """Rows sampled at t0 + k dt (k = 0..len-1) resampled at t + j out_dt (j = 0..n-1): linear, held at the ends."""
    rows = np.asarray(rows, float)
    if len(rows) == 1:
        return np.repeat(rows, n, axis=0)
    s = np.clip((t_s - t0_s + np.arange(n) * out_dt_s) / dt_s, 0.0, len(rows) - 1.0)
    i = np.minimum(np.floor(s).astype(int), len(rows) - 2)
    a = (s - i)[:, None]
    return (1.0 - a) * rows[i] + a * rows[i + 1]


@dataclass(frozen=True)
class Setpoint:
    """One setpoint for the autopilot (SET_ATTITUDE_TARGET + gimbal manager), always finite and in bounds.

    ``q_wb`` attitude (ENU/FLU, type_mask 7); ``body_rates_b_rad_s`` (FLU, type_mask 128);
    ``thrust_norm`` 0..1 (through ``vehicle.hover_thrust``); gimbal joint targets (n_g,);
    ``source`` one of :data:`SOURCES`.
    """

    t_s: float
    q_wb: np.ndarray
    body_rates_b_rad_s: np.ndarray
    thrust_norm: float
    gimbal_angles_rad: np.ndarray
    gimbal_rates_rad_s: np.ndarray
    source: str

    def as_dict(self) -> dict:
        """JSON-able copy."""
        return {
            "t_s": float(self.t_s), "q_wb": [float(v) for v in self.q_wb],
            "body_rates_b_rad_s": [float(v) for v in self.body_rates_b_rad_s], "thrust_norm": float(self.thrust_norm),
            "gimbal_angles_rad": [float(v) for v in self.gimbal_angles_rad],
            "gimbal_rates_rad_s": [float(v) for v in self.gimbal_rates_rad_s], "source": self.source,
        }  # fmt: skip


@dataclass
class _GoodPlan:
    t_s: float
    dt_s: float
    x_pred: np.ndarray  # (N+1, nx) whole-body states
    u_pred: np.ndarray  # (N, nu)
    source: str


@dataclass
class SupervisorCounts:
    """Counters since the last reset (JSON-able through :meth:`as_dict`)."""

    consecutive_failures: int = 0
    plan_failures: int = 0
    fallback_shifted: int = 0
    fallback_hover: int = 0
    rejected: int = 0
    tilt_clipped: int = 0
    last_reason: str = ""
    by_source: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


class AheadStages(Sequence):
    """A plan's time-shifted setpoints at ``times_s`` (s), each sanitized and made on first read (then kept);
    an entry is None from the first time the plan no longer covers. Read from one thread only."""

    def __init__(self, supervisor: Supervisor, plan: _GoodPlan | None, times_s: tuple[float, ...]) -> None:
        self._supervisor, self._plan, self.times_s = supervisor, plan, times_s
        self._made: list[Setpoint | None] = []

    def __len__(self) -> int:
        return len(self.times_s)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        k = range(len(self))[k]
        sup = self._supervisor
        while len(self._made) <= k:
            prev = self._made[-1] if self._made else True
            covered = prev is not None and self._plan is not None  # (never another plan than the one made with)
            sp = sup._shifted(self.times_s[len(self._made)], self._plan) if covered else None
            self._made.append(sup._bounded(sp)[0] if sp is not None and sup._finite(sp) else None)
        return self._made[k]


class Supervisor:
    """Fallback policy + setpoint sanitizer for one vehicle (see the module docstring)."""

    def __init__(self, config: Config) -> None:
        self.cfg = config
        joints = config.gimbal.joints
        self.n_g = config.gimbal.n_g
        self.layout = StateLayout(self.n_g)
        self.max_tilt_rad = float(config.failsafe.max_tilt_rad)
        self.max_failures = int(config.failsafe.max_consecutive_solver_failures)
        self.rate_max = np.asarray(config.sl_mpc.body_rate_max_rad_s, float)
        self.gimbal_lo = np.array([j.min_rad for j in joints], float)
        self.gimbal_hi = np.array([j.max_rad for j in joints], float)
        self.gimbal_rate_max = np.array([j.rate_max_rad_s for j in joints], float)
        la = config.sl_mpc.attitude_lookahead_s
        self.lookahead_rp_s, self.lookahead_yaw_s = float(la[0]), float(la[2])
        self.lookahead_gimbal_s = float(config.sl_mpc.gimbal_lookahead_s)
        self.reset()

    def reset(self) -> None:
        self._good: _GoodPlan | None = None
        self.counts = SupervisorCounts()

    # ------------------------------------------------------------------ policy
    def from_plan(
        self, t_s: float, result: PlanResult, source: str, plan_dt_s: float, yaw_rad: float, gimbal_rad: np.ndarray
    ) -> Setpoint:
        """The setpoint for this cycle from the low-level planner's ``result`` (``source`` names it).

        ``plan_dt_s`` is the planner's stage length; ``yaw_rad`` and ``gimbal_rad`` (the vehicle's now)
        are held by the hover fallback.
        """
        sp = self._plan_setpoint(t_s, result, source) if result.usable else None
        if sp is not None and self._finite(sp):
            self.counts.consecutive_failures = 0
            self._good = _GoodPlan(t_s, plan_dt_s, np.asarray(result.x_pred, float), np.asarray(result.u_pred, float),
                                   source)  # fmt: skip
            return self.sanitize(sp, yaw_rad, gimbal_rad)
        self.counts.plan_failures += 1
        self.counts.consecutive_failures += 1
        self.counts.last_reason = f"{source}: {result.message or 'non-finite setpoint'}"
        if self.counts.consecutive_failures <= self.max_failures:
            shifted = self._shifted(t_s)
            if shifted is not None:
                self.counts.fallback_shifted += 1
                return self.sanitize(shifted, yaw_rad, gimbal_rad)
        return self.hover(t_s, yaw_rad, gimbal_rad, reason=self.counts.last_reason)

    def ahead(self, t_s: float, offsets_s) -> AheadStages:
        """The last good plan's setpoints at ``t_s`` + each offset (s), made when first read (most are
        never read: they go on the wire only if the next cycle is late). Not counted."""
        return AheadStages(self, self._good, tuple(float(t_s) + float(dt) for dt in offsets_s))

    def hover(self, t_s: float, yaw_rad: float, gimbal_rad: np.ndarray, reason: str = "") -> Setpoint:
        """Level attitude at ``yaw_rad``, hover thrust, zero rates, gimbal held at ``gimbal_rad`` (clipped)."""
        self.counts.fallback_hover += 1
        if reason:
            self.counts.last_reason = reason
        return self._count(self._hover(t_s, yaw_rad, gimbal_rad))

    def _hover(self, t_s: float, yaw_rad: float, gimbal_rad) -> Setpoint:
        yaw = float(yaw_rad) if np.isfinite(yaw_rad) else 0.0
        g = np.asarray(gimbal_rad, float).reshape(-1) if gimbal_rad is not None else np.zeros(0)
        if g.shape != (self.n_g,) or not np.all(np.isfinite(g)):
            g = np.clip(np.zeros(self.n_g), self.gimbal_lo, self.gimbal_hi)
        return Setpoint(
            float(t_s) if math.isfinite(t_s) else 0.0, euler_to_quat(0.0, 0.0, yaw), np.zeros(3),
            float(self.cfg.vehicle.hover_thrust), np.clip(g, self.gimbal_lo, self.gimbal_hi), np.zeros(self.n_g),
            "fallback_hover",
        )  # fmt: skip

    # ------------------------------------------------------------------ plan -> setpoint
    def _plan_setpoint(self, t_s: float, result: PlanResult, source: str) -> Setpoint | None:
        e = result.extras
        try:
            return Setpoint(
                t_s, np.asarray(e["q_wb_sp"], float), np.asarray(e["body_rate_sp_flu_rad_s"], float),
                float(e["thrust_sp_normalized"]), np.asarray(e["gimbal_angle_sp_rad"], float).reshape(-1),
                np.asarray(e["gimbal_rate_sp_rad_s"], float).reshape(-1), source,
            )  # fmt: skip
        except (KeyError, TypeError, ValueError):
            return None

    def _state_at(self, plan: _GoodPlan, tau_s: float) -> np.ndarray:
        """Whole-body state of ``plan`` at ``tau_s`` after it was made (linear between nodes, held at the end)."""
        x = resample_rows(plan.x_pred, 0.0, plan.dt_s, tau_s, 1, plan.dt_s)[0]
        q = x[self.layout.quat]
        x[self.layout.quat] = q / max(np.linalg.norm(q), 1e-9)
        return x

    def _shifted(self, t_s: float, plan: _GoodPlan | None = None) -> Setpoint | None:
        """The setpoint ``plan`` (default: the last good plan) gives at ``t_s`` (its lookaheads included), or
        None when there is none or the plan no longer covers the lookahead."""
        plan = self._good if plan is None else plan
        if plan is None or len(plan.x_pred) < 2 or len(plan.u_pred) < 1:
            return None
        elapsed = t_s - plan.t_s
        horizon = (len(plan.x_pred) - 1) * plan.dt_s
        if not (0.0 <= elapsed and elapsed + max(self.lookahead_rp_s, self.lookahead_yaw_s) <= horizon):
            return None
        L = self.layout
        x_rp = self._state_at(plan, elapsed + self.lookahead_rp_s)
        x_yaw = self._state_at(plan, elapsed + self.lookahead_yaw_s)
        x_g = self._state_at(plan, elapsed + self.lookahead_gimbal_s)
        z_b = quat_to_rot(x_rp[L.quat])[:, 2]
        if not np.all(np.isfinite(z_b)) or z_b[2] <= 0.0:
            return None
        q, _ = attitude_from_thrust_axis(z_b, float(quat_to_euler(x_yaw[L.quat])[2]), self.max_tilt_rad)
        u = plan.u_pred[min(int(elapsed / plan.dt_s), len(plan.u_pred) - 1)]
        thrust = self.cfg.vehicle.thrust_to_normalized(float(u[L.thrust]))
        return Setpoint(t_s, q, x_rp[L.rate], thrust, x_g[L.gimbal_angle], x_g[L.gimbal_rate], "fallback_shifted")

    # ------------------------------------------------------------------ sanitizer
    def _finite(self, sp: Setpoint) -> bool:
        try:
            arrays = (np.asarray(sp.q_wb, float), np.asarray(sp.body_rates_b_rad_s, float),
                      np.asarray(sp.gimbal_angles_rad, float), np.asarray(sp.gimbal_rates_rad_s, float))  # fmt: skip
        except (TypeError, ValueError):
            return False
        shapes_ok = (arrays[0].shape == (4,) and arrays[1].shape == (3,) and arrays[2].shape == (self.n_g,)
                     and arrays[3].shape == (self.n_g,))  # fmt: skip
        return bool(
            shapes_ok and all(np.all(np.isfinite(a)) for a in arrays) and math.isfinite(float(sp.thrust_norm))
            and math.isfinite(float(sp.t_s)) and np.linalg.norm(arrays[0]) > 0.5
        )  # fmt: skip

    def sanitize(self, sp: Setpoint, yaw_rad: float = 0.0, gimbal_rad: np.ndarray | None = None) -> Setpoint:
        """``sp`` inside every bound; a non-finite or malformed one becomes the hover setpoint (counted)."""
        if not self._finite(sp):
            self.counts.rejected += 1
            self.counts.fallback_hover += 1
            self.counts.last_reason = f"non-finite or malformed setpoint from {sp.source}"
            return self._count(self._hover(sp.t_s if math.isfinite(float(sp.t_s)) else 0.0, yaw_rad, gimbal_rad))
        out, tilt_clipped = self._bounded(sp)
        self.counts.tilt_clipped += tilt_clipped
        return self._count(out)

    def _bounded(self, sp: Setpoint) -> tuple[Setpoint, bool]:
        """A finite ``sp`` inside every bound (tilt, rates, thrust, gimbal), and whether its tilt was clipped."""
        q = np.asarray(sp.q_wb, float)
        q = q / np.linalg.norm(q)
        if q[0] < 0.0:
            q = -q
        R = quat_to_rot(q)
        tilt = float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))
        clipped = tilt > self.max_tilt_rad
        if clipped:
            yaw = float(quat_to_euler(q)[2])
            z = R[:, 2]
            if np.hypot(z[0], z[1]) < 1e-9:  # upside down: no tilt direction left; level it
                z = np.array([0.0, 0.0, 1.0])
            q, _ = attitude_from_thrust_axis(z, yaw, self.max_tilt_rad)
        out = Setpoint(
            float(sp.t_s), q, np.clip(np.asarray(sp.body_rates_b_rad_s, float), -self.rate_max, self.rate_max),
            float(np.clip(float(sp.thrust_norm), 0.0, 1.0)),
            np.clip(np.asarray(sp.gimbal_angles_rad, float), self.gimbal_lo, self.gimbal_hi),
            np.clip(np.asarray(sp.gimbal_rates_rad_s, float), -self.gimbal_rate_max, self.gimbal_rate_max),
            sp.source if sp.source in SOURCES else "fallback_hover",
        )  # fmt: skip
        return out, clipped

    def _count(self, sp: Setpoint) -> Setpoint:
        self.counts.by_source[sp.source] = self.counts.by_source.get(sp.source, 0) + 1
        return sp
