"""SL-MPC: the whole-body NMPC (20) of quadrotor + gimbal, and the OCP builder it shares with PAMPC.

One builder, :class:`WholeBodyOcp`, turns the model of ``quadrotor_model`` (RK4), a least-squares
cost set and the bounds of (20) into a Gauss-Newton SQP, built once. Single shooting: the inputs
u_0..u_{N-1} are the variables, the states their RK4 roll-out from the measured x_0 (the condensed
QP of multiple shooting, as ACADO condenses for qpOASES). Each SQP step solves the dense QP with
H = 2 J_r^T J_r (all inputs are regularised, so H > 0) by ``daqp`` (config ``qp_solver``; qpOASES
was seen to abort with "TQ factorisation" and qrqp to report convergence on QPs whose solution broke
a bound). The QP solver's own status is checked every step: a failed QP gives FAILED.
``mode: rti`` takes one SQP step per call (real-time iteration, as the paper's ACADO setup), warm
started from the previous inputs shifted by the elapsed time; ``mode: converge`` iterates (full
Gauss-Newton steps) until the step is below ``CONVERGED_STEP`` or ``max_iter``, for reference.

SL-MPC's cost set (18) + (19) + velocity damping, per stage k (all weights from ``sl_mpc``):
  w_sl (1 - c_k . c_k*)          = || sqrt(w_sl / 2) (c_k - c_k*) ||^2  (c, c* unit)
  (p - p*)^T W_pt (p - p*)       position tracking of the OT-MPC path
  (v - v*)^T W_vel (v - v*)      velocity damping relative to the path's velocity
  W_ur on [f_u - m g, M_u, alpha_g]  (thrust about hover, so the regulariser does not bias altitude)
Bounds: |roll|, |pitch| <= max_tilt (exact polynomial form), body rates, gimbal angles and rates, the
altitude floor as a barrier v_z >= -a (z - z_floor), a = ``floor_rate_1_s``: the sink rate allowed shrinks to 0
at the floor, so the plan never needs a last-moment brake that the real vehicle, lagging, overshoots, and from
below the floor it climbs. Where x_0 is beyond the barrier (sinking too fast, or under the floor), the bound
starts at x_0's value and comes back at half the spare vertical acceleration, within what the inputs can do
(k >= 1; x_0 is the measured state), thrust in [thrust_min, max_thrust], |M| <= max_moment,
|alpha_g| <= accel_max. Without the floor, chasing at 1.8 m/s 0.8 m up (the OT-MPC path's z_min), the plan
took the thrust to near its minimum for 0.15 s, and the vehicle sank 0.35 m, into the failsafe.
A QP step that cannot meet the state bounds (a measured body rate, tilt, gimbal motion or sink
beyond its bound that the bounded inputs cannot undo by the next stage) is solved again elastic:
each state bound gets a slack with an exact L1 penalty, so the plan violates the bounds only as much and as
long as it must, and comes back inside (status NOT_CONVERGED, the violation in ``extras["elastic_violation"]``);
the inputs' bounds stay hard. Without it such a state failed every cycle until the failsafe. An elastic step
whose slack sum exceeds ``max_elastic_violation`` is no way back inside: it fails (the supervisor's fallbacks
fly) and the warm start is dropped. Slack sums measured: 0.44 and 1.24 for a gimbal at its stop and a yaw rate
65 % over its bound (planned back inside in 0.4 s); 3.3-10.8 in `fly` flights on a busy machine, where
successive elastic steps alternated full and minimum thrust and one flew the vehicle to 3.3 m/s and 3.27 m.

The setpoints for the autopilot are read off the plan ahead of t (the attitude loop must be told
where the attitude should be, not where it is): roll and pitch at t + ``attitude_lookahead_s[0]``,
yaw at t + ``[2]`` (~ 1 / the autopilot's attitude P gain per axis, so that its P loop commands the
planned rate), gimbal angle and rate targets at t + ``gimbal_lookahead_s`` (~ 1 / the gimbal
servo's gain). Thrust is u_0, normalized through the hover-thrust setting.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..config import Config
from ..geometry import quat_to_euler, quat_to_rot, rot_to_quat
from .codegen import compile_cached
from .quadrotor_model import QuadrotorModel
from .result import PlanResult, PlanStatus

#: per-stage parameter row: p* (3, m), v* (3, m/s), c* (3, unit), p_T (3, m), v_T (3, m/s); world frame.
REF_WIDTH = 15
REF_POS, REF_VEL, REF_VIEW, REF_OBJ, REF_OBJ_VEL = (slice(i, i + 3) for i in range(0, 15, 3))

#: options of the QP solvers (quiet, no exceptions: a failure is read from the solver's stats)
QP_OPTIONS = {
    "qpoases": {"printLevel": "none", "error_on_fail": False, "sparse": False},
    "daqp": {"error_on_fail": False},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
}

#: daqp's exit codes (its stats give only the number)
DAQP_EXIT = {"1": "optimal", "2": "soft optimal", "-1": "infeasible", "-2": "cycling", "-3": "unbounded",
             "-4": "iteration limit", "-5": "nonconvex", "-6": "overdetermined initial active set"}  # fmt: skip

#: converge mode stops when the SQP step is below this (max abs entry: N, N m, rad/s^2)
CONVERGED_STEP = 1e-6
#: The elastic QP step (as SNOPT's elastic mode): slacks s >= 0 on the state bounds, cost + L1 * sum(s) + L2/2 * s's.
#: L1 is far above the cost's gradients (~1e2 here), so a bound is given up only where no input can meet it.
ELASTIC_L1 = 1e4
ELASTIC_L2 = 1e2

Residual = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]
TerminalResidual = Callable[[ca.SX, ca.SX], ca.SX]


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level writes to stdout (file descriptor 1) for the duration."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class OcpBounds:
    """Box and tilt bounds of (20)."""

    thrust_n: tuple[float, float]
    moment_n_m: np.ndarray
    gimbal_accel_rad_s2: np.ndarray
    body_rate_rad_s: np.ndarray
    gimbal_angle_rad: tuple[np.ndarray, np.ndarray]
    gimbal_rate_rad_s: np.ndarray
    max_tilt_rad: float
    z_floor_m: float
    floor_rate_1_s: float
    max_elastic_violation: float

    @classmethod
    def from_config(cls, cfg: Config) -> OcpBounds:
        joints = cfg.gimbal.joints
        return cls(
            thrust_n=(cfg.sl_mpc.thrust_min_n, cfg.vehicle.max_thrust_n),
            moment_n_m=np.array(cfg.vehicle.max_moment_n_m),
            gimbal_accel_rad_s2=np.array([j.accel_max_rad_s2 for j in joints]),
            body_rate_rad_s=np.array(cfg.sl_mpc.body_rate_max_rad_s),
            gimbal_angle_rad=(np.array([j.min_rad for j in joints]), np.array([j.max_rad for j in joints])),
            gimbal_rate_rad_s=np.array([j.rate_max_rad_s for j in joints]),
            max_tilt_rad=cfg.sl_mpc.max_tilt_rad,
            z_floor_m=cfg.sl_mpc.z_floor_m,
            floor_rate_1_s=cfg.sl_mpc.floor_rate_1_s,
            max_elastic_violation=cfg.sl_mpc.max_elastic_violation,
        )


def input_regulariser(model: QuadrotorModel, cfg: Config, u: ca.SX) -> ca.SX:
    """sqrt(W_ur) [f_u - m g, M_u, alpha_g]: the actuator regulariser both cost sets use."""
    s = cfg.sl_mpc
    L = model.layout
    hover = model.mass_kg * model.gravity_m_s2
    return ca.vertcat(
        np.sqrt(s.w_ur_thrust) * (u[L.thrust] - hover),
        np.sqrt(np.array(s.w_ur_moment)) * u[L.moment],
        np.sqrt(s.w_ur_gimbal) * u[L.gimbal_accel],
    )


def sl_mpc_cost(model: QuadrotorModel, cfg: Config) -> tuple[Residual, TerminalResidual]:
    """Residuals of SL-MPC's cost (18), (19) + velocity damping, stage and terminal."""
    s = cfg.sl_mpc
    L = model.layout
    w_pt, w_vel, w_sl = np.sqrt(np.array(s.w_pt)), np.sqrt(np.array(s.w_vel)), np.sqrt(0.5 * s.w_sl)

    def terminal(x: ca.SX, ref: ca.SX) -> ca.SX:
        return ca.vertcat(
            w_sl * (model.view(x) - ref[REF_VIEW]),
            w_pt * (x[L.pos] - ref[REF_POS]),
            w_vel * (x[L.vel] - ref[REF_VEL]),
        )

    def stage(x: ca.SX, u: ca.SX, ref: ca.SX) -> ca.SX:
        return ca.vertcat(terminal(x, ref), input_regulariser(model, cfg, u))

    return stage, terminal


class WholeBodyOcp:
    """The OCP (20) for one cost set (single shooting), built once; ``solve`` per control cycle.

    ``solve(x0, ref, elapsed_s)`` warm-starts from the previous solution shifted by ``elapsed_s``
    (the time since the previous solve), runs one SQP iteration (``rti``) or up to ``max_iter``
    (``converge``), and returns a :class:`PlanResult` whose ``extras`` carry the setpoints.
    """

    def __init__(
        self,
        model: QuadrotorModel,
        cfg: Config,
        horizon_steps: int,
        dt_s: float,
        stage_residual: Residual,
        terminal_residual: TerminalResidual,
        name: str,
    ) -> None:
        self.model, self.cfg, self.name = model, cfg, name
        self.N, self.dt_s = int(horizon_steps), float(dt_s)
        self.nx, self.nu = model.nx, model.nu
        self.bounds = OcpBounds.from_config(cfg)
        self.mode = cfg.sl_mpc.mode
        N, nx, nu = self.N, self.nx, self.nu
        L = model.layout

        # single shooting (the condensed QP of multiple shooting, as ACADO + qpOASES): the inputs are
        # the variables, the states are expressions of them and the measured state x_0 (a parameter)
        x0_sym = ca.SX.sym("x0", nx)
        U = ca.SX.sym("U", nu, N)
        P = ca.SX.sym("P", REF_WIDTH, N + 1)
        F = model.discrete(self.dt_s)
        xs = [x0_sym]
        residuals, g = [], []
        for k in range(N):
            residuals.append(stage_residual(xs[k], U[:, k], P[:, k]))
            xs.append(F(xs[k], U[:, k]))
        residuals.append(terminal_residual(xs[N], P[:, N]))
        for k in range(1, N + 1):
            x = xs[k]
            g.append(ca.vertcat(x[L.rate], x[L.gimbal_angle], x[L.gimbal_rate]))
            g.append(model.tilt_margins(x, self.bounds.max_tilt_rad))
            g.append(self._floor_barrier(x))
        w = ca.vec(U)
        r = ca.vertcat(*residuals)
        p = ca.vertcat(x0_sym, ca.vec(P))
        g_all = ca.vertcat(*g)
        self.n_residuals = r.numel()
        self._rollout = ca.Function("rollout", [w, p], [ca.horzcat(*xs).T])

        # Gauss-Newton QP of one SQP step in dw: min 1/2 dw' H dw + grad' dw, lbg <= g + A dw <= ubg,
        # lbw <= w + dw <= ubw, with H = 2 J_r' J_r, grad = 2 J_r' r, A = dg/dw
        Jr = ca.jacobian(r, w)
        A = ca.jacobian(g_all, w)
        sx_data = ca.Function(f"{name}_qp_data", [w, p], [r, Jr, g_all, A], ["w", "p"], ["r", "Jr", "g", "A"])
        self.codegen_used, self.codegen_message = False, "codegen off"
        if cfg.sl_mpc.codegen:
            sx_data, self.codegen_used, self.codegen_message = compile_cached(sx_data)
        # H and grad from the sparse J_r by CasADi's matrix product on the evaluated values (as an SX expression
        # J_r' J_r is far slower to evaluate; in numpy, converting the sparse J_r costs more than the product)
        w_mx, p_mx = ca.MX.sym("w", w.numel()), ca.MX.sym("p", p.numel())
        r_mx, Jr_mx, g_mx, A_mx = sx_data(w_mx, p_mx)
        self._qp_data = ca.Function(
            f"{name}_qp_gn", [w_mx, p_mx],
            [r_mx, ca.densify(2.0 * ca.mtimes(Jr_mx.T, Jr_mx)), 2.0 * ca.mtimes(Jr_mx.T, r_mx), g_mx, A_mx],
            ["w", "p"], ["r", "H", "grad", "g", "A"],
        )  # fmt: skip
        with _quiet_stdout():  # qpOASES prints its licence banner when it is instantiated
            self.qpsol = ca.conic(
                f"{name}_qp", cfg.sl_mpc.qp_solver, {"h": ca.Sparsity.dense(w.numel(), w.numel()), "a": A.sparsity()},
                QP_OPTIONS[cfg.sl_mpc.qp_solver],
            )  # fmt: skip
        self.max_iter = 1 if self.mode == "rti" else cfg.sl_mpc.max_iter
        n_w, n_c = w.numel(), g_all.numel()
        with _quiet_stdout():
            self.qpsol_elastic = ca.conic(
                f"{name}_qp_elastic", cfg.sl_mpc.qp_solver,
                {"h": ca.Sparsity.dense(n_w + n_c, n_w + n_c), "a": ca.Sparsity.dense(2 * n_c, n_w + n_c)},
                QP_OPTIONS[cfg.sl_mpc.qp_solver],
            )  # fmt: skip

        # constraint bounds per stage k = 1..N: body rates, gimbal angles and rates, tilt margins <= 0, the floor's
        # barrier v_z + a z >= a z_floor (its bound is set per solve)
        b = self.bounds
        rates, angles = (-b.body_rate_rad_s, b.body_rate_rad_s), b.gimbal_angle_rad
        lbg_k = np.concatenate([rates[0], angles[0], -b.gimbal_rate_rad_s, np.full(4, -np.inf), [0.0]])
        ubg_k = np.concatenate([rates[1], angles[1], b.gimbal_rate_rad_s, np.zeros(4), [np.inf]])
        self._lbg, self._ubg = np.tile(lbg_k, N), np.tile(ubg_k, N)
        self._floor_rows = np.arange(N) * lbg_k.size + lbg_k.size - 1
        # from beyond the barrier, its bound comes back at half the spare vertical acceleration (m/s^2) per stage
        spare_m_s2 = b.thrust_n[1] / model.mass_kg - model.gravity_m_s2
        self._floor_recovery_m_s = 0.5 * spare_m_s2 * self.dt_s * np.arange(1, N + 1)
        u_lb = np.concatenate([[b.thrust_n[0]], -b.moment_n_m, -b.gimbal_accel_rad_s2])
        u_ub = np.concatenate([[b.thrust_n[1]], b.moment_n_m, b.gimbal_accel_rad_s2])
        self.u_bounds = (u_lb, u_ub)
        self._lbw, self._ubw = np.tile(u_lb, N), np.tile(u_ub, N)
        la = cfg.sl_mpc.attitude_lookahead_s
        self._ahead = self._lookaheads((la[0], la[2], cfg.sl_mpc.gimbal_lookahead_s))
        self.reset()

    def _floor_barrier(self, x):
        """v_z + a z (m/s) of state ``x`` (numpy or CasADi): the altitude floor's barrier row."""
        L = self.model.layout
        return x[L.vel][2] + self.bounds.floor_rate_1_s * x[L.pos][2]

    # ------------------------------------------------------------------ warm start
    def reset(self) -> None:
        """Forget the previous solution (next solve is a cold start from hover inputs)."""
        self._t_prev_s: float | None = None
        self._U: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None

    def _input_guess(self, elapsed_s: float | None) -> tuple[np.ndarray, bool]:
        """Inputs of the previous solution shifted by ``elapsed_s`` (linear interpolation, last input
        held), or hover inputs when there is none or it has run out. Returns (U, warm)."""
        if self._U is None or elapsed_s is None or not 0.0 <= elapsed_s < self.N * self.dt_s:
            return np.tile(self.model.hover_input(), (self.N, 1)), False
        s = np.arange(self.N) + elapsed_s / self.dt_s
        i = np.floor(s).astype(int)
        a = (s - i)[:, None]
        last = self.N - 1  # beyond the plan the last input is held
        return (1 - a) * self._U[np.minimum(i, last)] + a * self._U[np.minimum(i + 1, last)], True

    # ------------------------------------------------------------------ solve
    def _failed(self, message: str, t0: float) -> PlanResult:
        return PlanResult(
            status=PlanStatus.FAILED,
            u0=self.model.hover_input(),
            x_pred=np.zeros((self.N + 1, self.nx)),
            u_pred=np.tile(self.model.hover_input(), (self.N, 1)),
            solve_time_s=time.perf_counter() - t0,
            iterations=0,
            message=message,
        )

    def solve_at(self, t_s: float, x0: np.ndarray, z_floor_m: float | None = None, **reference) -> PlanResult:
        """Solve at the caller's time ``t_s`` (s) with the stage references built by
        :func:`build_reference` from ``reference``; the warm start is shifted by the time since the
        previous usable solve. ``z_floor_m``: the altitude floor in x_0's frame (default ``sl_mpc.z_floor_m``)."""
        try:
            ref = build_reference(self.N + 1, self.dt_s, **reference)
        except ValueError as exc:
            return self._failed(f"bad reference: {exc}", time.perf_counter())
        elapsed = None if self._t_prev_s is None else t_s - self._t_prev_s
        res = self.solve(x0, ref, elapsed, z_floor_m)
        self._t_prev_s = t_s if res.usable else None
        return res

    def solve(self, x0: np.ndarray, ref: np.ndarray, elapsed_s: float | None = None,
              z_floor_m: float | None = None) -> PlanResult:  # fmt: skip
        """One control cycle. ``x0`` (nx,) measured state; ``ref`` (N+1, REF_WIDTH) stage references;
        ``elapsed_s`` time since the previous solve (None or beyond the horizon: cold start); ``z_floor_m``
        the altitude floor (m, world z of x_0's frame; None: ``sl_mpc.z_floor_m``)."""
        t0 = time.perf_counter()
        x0 = np.array(x0, dtype=float).ravel()
        ref = np.asarray(ref, dtype=float)
        if x0.shape != (self.nx,):
            return self._failed(f"state has {x0.size} entries, expected {self.nx}", t0)
        if ref.shape != (self.N + 1, REF_WIDTH):
            return self._failed(f"reference has shape {ref.shape}, expected {(self.N + 1, REF_WIDTH)}", t0)
        if not np.all(np.isfinite(x0)):
            return self._failed("non-finite state", t0)
        if not np.all(np.isfinite(ref)):
            return self._failed("non-finite reference", t0)
        qn = np.linalg.norm(x0[self.model.layout.quat])
        if qn < 1e-6:
            return self._failed("zero attitude quaternion", t0)
        x0[self.model.layout.quat] /= qn

        U, warm = self._input_guess(elapsed_s)
        lbw, ubw = self._lbw, self._ubw
        lbg = self._lbg.copy()
        z_floor = self.bounds.z_floor_m if z_floor_m is None or not np.isfinite(z_floor_m) else float(z_floor_m)
        lbg[self._floor_rows] = np.minimum(self.bounds.floor_rate_1_s * z_floor,
                                           self._floor_barrier(x0) + self._floor_recovery_m_s)  # fmt: skip
        w = np.clip(U.ravel(), lbw, ubw)
        p = np.concatenate([x0, ref.ravel()])
        lam_a, lam_x = (self._lam_g, self._lam_x) if warm and self._lam_g is not None else (None, None)
        converged, iterations, qp_status, elastic = False, 0, "", -1.0
        try:
            for iterations in range(1, self.max_iter + 1):
                _, H, grad, g, A = self._qp_data(w, p)
                g = g.full().ravel()
                qp_args = {"h": H, "g": grad, "a": A,
                           "lba": lbg - g, "uba": self._ubg - g, "lbx": lbw - w, "ubx": ubw - w}  # fmt: skip
                if lam_a is not None:
                    qp_args["lam_a0"], qp_args["lam_x0"] = lam_a, lam_x
                sol = self.qpsol(**qp_args)
                qp_stats = self.qpsol.stats()
                qp_status = str(qp_stats.get("return_status", ""))
                qp_status = DAQP_EXIT.get(qp_status, qp_status)
                if not qp_stats.get("success", False):
                    dw, violation, el_status = self._elastic_step(qp_args)
                    if dw is None:
                        self.reset()
                        return self._failed(f"QP step {iterations} failed: {qp_status}; elastic: {el_status}", t0)
                    qp_status, elastic = f"{qp_status}; elastic: {el_status}", max(elastic, violation)
                    lam_a = lam_x = None
                else:
                    dw = np.asarray(sol["x"]).ravel()
                    lam_a, lam_x = np.asarray(sol["lam_a"]).ravel(), np.asarray(sol["lam_x"]).ravel()
                w = np.clip(w + dw, lbw, ubw)
                if np.max(np.abs(dw)) < CONVERGED_STEP:
                    converged = True
                    break
            cost = float(np.sum(np.asarray(self._qp_data(w, p)[0]) ** 2)) if self.mode == "converge" else None
        except RuntimeError as exc:  # CasADi raises on evaluation errors (e.g. NaN in a function)
            self.reset()
            return self._failed(f"solver error: {exc}", t0)
        Us = w.reshape(self.N, self.nu)
        Xs = np.asarray(self._rollout(w, p))
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(Xs))):
            self.reset()
            return self._failed(f"non-finite solution (QP: {qp_status})", t0)
        if elastic > self.bounds.max_elastic_violation:  # not a way back inside the bounds: a runaway step
            self.reset()
            return self._failed(f"elastic step's slack sum {elastic:.2f} > {self.bounds.max_elastic_violation:g} "
                                f"(QP: {qp_status})", t0)  # fmt: skip
        status_text = f"{iterations} SQP iteration(s), QP: {qp_status}"
        if elastic >= 0.0:  # usable, but the state bounds were not all met: said
            status = PlanStatus.NOT_CONVERGED
        elif self.mode == "rti":
            status = PlanStatus.OK
        else:
            status = PlanStatus.OK if converged else PlanStatus.NOT_CONVERGED
        self._U = Us.copy()
        self._lam_g, self._lam_x = lam_a, lam_x
        u0 = Us[0].copy()
        extras = self._setpoints(Xs, Us)
        if elastic >= 0.0:
            extras["elastic_violation"] = elastic  # sum of the elastic step's slacks (rad/s, rad, tilt margins, m/s)
        if cost is not None:
            extras["cost"] = cost
        return PlanResult(
            status=status,
            u0=u0,
            x_pred=Xs,
            u_pred=Us,
            solve_time_s=time.perf_counter() - t0,
            iterations=iterations,
            message="" if status is PlanStatus.OK else status_text,
            extras=extras,
        )

    def _elastic_step(self, qp: dict) -> tuple[np.ndarray | None, float, str]:
        """The QP step of ``qp`` (the arguments of ``qpsol``) with slacks on its general (state-bound) rows:
        ``lba - s <= A dw <= uba + s``, ``s >= 0``, L1 + L2 penalised. Returns (dw or None, sum(s), status)."""
        A = np.asarray(ca.DM(qp["a"]))
        n_c, n_w = A.shape
        eye, inf = np.eye(n_c), np.full(n_c, np.inf)
        sol = self.qpsol_elastic(
            h=np.block([[np.asarray(qp["h"]), np.zeros((n_w, n_c))], [np.zeros((n_c, n_w)), ELASTIC_L2 * eye]]),
            g=np.concatenate([np.asarray(qp["g"]).ravel(), np.full(n_c, ELASTIC_L1)]),
            a=np.block([[A, eye], [A, -eye]]),
            lba=np.concatenate([qp["lba"], -inf]), uba=np.concatenate([inf, qp["uba"]]),
            lbx=np.concatenate([qp["lbx"], np.zeros(n_c)]), ubx=np.concatenate([qp["ubx"], inf]),
        )  # fmt: skip
        stats = self.qpsol_elastic.stats()
        status = DAQP_EXIT.get(str(stats.get("return_status", "")), str(stats.get("return_status", "")))
        z = np.asarray(sol["x"]).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(z)):
            return None, 0.0, status
        return z[:n_w], float(np.sum(np.maximum(z[n_w:], 0.0))), status

    # ------------------------------------------------------------------ setpoints
    def _lookaheads(self, taus_s: tuple[float, ...]) -> ca.Function:
        """(X (N+1, nx), U (N, nx)) -> the plan's state at t + tau for each tau of ``taus_s``, in one call: node
        k = floor(tau / dt), then RK4 under u_k for the rest."""
        X, U = ca.SX.sym("X", self.N + 1, self.nx), ca.SX.sym("U", self.N, self.nu)
        out = []
        for tau_s in taus_s:
            k = min(int(tau_s // self.dt_s), self.N - 1)
            rest = tau_s - k * self.dt_s
            x_k = X[k, :].T
            out.append(self.model.discrete(rest, max(1, int(np.ceil(rest / 0.02))))(x_k, U[k, :].T) if rest > 1e-9
                       else x_k)  # fmt: skip
        return ca.Function("lookaheads", [X, U], out)

    def _setpoints(self, X: np.ndarray, U: np.ndarray) -> dict:
        """Autopilot setpoints read off the plan ahead of t, clipped into the bounds (flag if clipped).

        The thrust axis (roll, pitch) comes from the plan at t + attitude_lookahead_s[0], the heading
        from t + [2]: an attitude P loop of gain K turns a lead of 1 / K into the planned rate. They are
        combined as PX4 combines a thrust vector and a yaw (not as Euler angles, which would turn the
        thrust axis with the heading). The body rates are the plan's at the first lookahead; the gimbal
        targets at gimbal_lookahead_s.
        """
        L = self.model.layout
        b = self.bounds
        x_rp, x_yaw, xg = (np.asarray(x).ravel() for x in self._ahead(X, U))
        q_wb, clipped = attitude_from_thrust_axis(
            quat_to_rot(x_rp[L.quat])[:, 2], quat_to_euler(x_yaw[L.quat])[2], b.max_tilt_rad
        )
        rate = x_rp[L.rate]
        rate_c = np.clip(rate, -b.body_rate_rad_s, b.body_rate_rad_s)
        th = xg[L.gimbal_angle]
        th_c = np.clip(th, *b.gimbal_angle_rad)
        thr = xg[L.gimbal_rate]
        thr_c = np.clip(thr, -b.gimbal_rate_rad_s, b.gimbal_rate_rad_s)
        u0 = np.clip(U[0], *self.u_bounds)
        thrust_n = float(u0[L.thrust])
        thrust_norm = self.cfg.vehicle.thrust_to_normalized(thrust_n)
        thrust_norm_c = float(np.clip(thrust_norm, 0.0, 1.0))
        clipped = clipped or not (
            np.array_equal(rate, rate_c) and np.array_equal(th, th_c) and np.array_equal(thr, thr_c)
            and thrust_norm == thrust_norm_c
        )  # fmt: skip
        return {
            "q_wb_sp": q_wb,
            "body_rate_sp_flu_rad_s": rate_c,
            "thrust_sp_n": thrust_n,
            "thrust_sp_normalized": thrust_norm_c,
            "gimbal_angle_sp_rad": th_c,
            "gimbal_rate_sp_rad_s": thr_c,
            "setpoint_clipped": bool(clipped),
        }


def attitude_from_thrust_axis(z_b_w: np.ndarray, yaw_rad: float, max_tilt_rad: float) -> tuple[np.ndarray, bool]:
    """q_wb whose body z axis is ``z_b_w`` (tilted at most ``max_tilt_rad``) and whose heading is
    ``yaw_rad``; also whether the tilt was clipped. An axis pointing straight down (no horizontal
    direction to keep) is clipped toward the heading."""
    z = np.asarray(z_b_w, dtype=float) / np.linalg.norm(z_b_w)
    tilt = float(np.arccos(np.clip(z[2], -1.0, 1.0)))
    clipped = tilt > max_tilt_rad
    if clipped:
        h = np.hypot(z[0], z[1])
        d = z[:2] / h if h > 1e-12 else np.array([np.cos(yaw_rad), np.sin(yaw_rad)])
        z = np.array([d[0] * np.sin(max_tilt_rad), d[1] * np.sin(max_tilt_rad), np.cos(max_tilt_rad)])
    x_c = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    y_b = _cross(z, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = _cross(y_b, z)
    return rot_to_quat(np.column_stack([x_b, y_b, z])), clipped


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross takes ~25 us here, this ~2 us: it runs every control cycle)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _resample_rows(a: np.ndarray | None, n: int, dt_out_s: float, dt_in_s: float, name: str) -> np.ndarray:
    """Rows sampled dt_in_s apart (m, 3) -> n rows dt_out_s apart, linear in between, the last row
    held beyond the end; (3,) is broadcast."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape (m, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} is not finite")
    s = np.minimum(np.arange(n) * (dt_out_s / dt_in_s), a.shape[0] - 1)
    i = np.minimum(np.floor(s + 1e-9).astype(int), a.shape[0] - 1)
    j = np.minimum(i + 1, a.shape[0] - 1)
    f = np.clip(s - i, 0.0, 1.0)[:, None]
    return (1.0 - f) * a[i] + f * a[j]


def path_velocity(path_w_m: np.ndarray, dt_s: float) -> np.ndarray:
    """Velocity (m/s) of a sampled path by finite differences (central inside, one-sided at the ends)."""
    if len(path_w_m) < 2:
        return np.zeros_like(path_w_m)
    return np.gradient(path_w_m, dt_s, axis=0)


def build_reference(
    n_stages: int,
    dt_s: float,
    path_w_m: np.ndarray,
    path_vel_w_m_s: np.ndarray | None = None,
    views_w: np.ndarray | None = None,
    object_w_m: np.ndarray | None = None,
    object_vel_w_m_s: np.ndarray | None = None,
    sample_dt_s: float | None = None,
) -> np.ndarray:
    """Stage references (n_stages, REF_WIDTH) for k = 0..N, dt_s apart, from inputs whose rows are
    ``sample_dt_s`` apart (default dt_s; e.g. the OT-MPC's grid), resampled linearly, the last row
    held. ``views_w`` is normalized; without views the horizontal +x direction (unused by PAMPC)."""
    dt_in = dt_s if sample_dt_s is None else float(sample_dt_s)
    if not dt_in > 0.0:
        raise ValueError(f"sample_dt_s must be > 0, got {sample_dt_s}")

    def rows(a: np.ndarray, name: str) -> np.ndarray:
        return _resample_rows(a, n_stages, dt_s, dt_in, name)

    path = rows(path_w_m, "path_w_m")
    vel = path_velocity(path, dt_s) if path_vel_w_m_s is None else rows(path_vel_w_m_s, "path_vel")
    ref = np.zeros((n_stages, REF_WIDTH))
    ref[:, REF_POS], ref[:, REF_VEL] = path, vel
    if views_w is not None:
        v = rows(views_w, "views_w")
        n = np.linalg.norm(v, axis=1, keepdims=True)
        if np.any(n < 1e-9):
            raise ValueError("view vectors must be non-zero")
        ref[:, REF_VIEW] = v / n
    else:
        ref[:, REF_VIEW] = [1.0, 0.0, 0.0]
    if object_w_m is not None:
        ref[:, REF_OBJ] = rows(object_w_m, "object_w_m")
    if object_vel_w_m_s is not None:
        ref[:, REF_OBJ_VEL] = rows(object_vel_w_m_s, "object_vel")
    return ref


class SlMpc:
    """SL-MPC (20): tracks the OT-MPC path and drives the camera view to the planned views c_k*.

    ``solve(t_s, state, path_w_m, views_w)``: ``state`` = x_r (13 + 2 n_g) in ENU/FLU; ``path_w_m``
    the OT-MPC path p_b,k* for k = 0..M (or 1..M with M = SL-MPC's N; the first row is then repeated
    for k = 0); ``views_w`` c_k* for k = 1..M (one row fewer than the path; unit, world; the first
    row is repeated for k = 0) or k = 0..M; rows ``sample_dt_s`` apart (default OT-MPC's dt,
    resampled to SL-MPC's grid when that differs). Returns a :class:`PlanResult`; see
    :meth:`WholeBodyOcp._setpoints` for the ``extras``.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.model = QuadrotorModel(cfg.vehicle, cfg.gimbal)
        stage, terminal = sl_mpc_cost(self.model, cfg)
        self.ocp = WholeBodyOcp(self.model, cfg, cfg.sl_mpc.horizon_steps, cfg.sl_mpc.dt_s, stage, terminal, "sl_mpc")
        self.N, self.dt_s = self.ocp.N, self.ocp.dt_s

    def reset(self) -> None:
        self.ocp.reset()

    def solve(
        self,
        t_s: float,
        state: np.ndarray,
        path_w_m: np.ndarray,
        views_w: np.ndarray,
        path_vel_w_m_s: np.ndarray | None = None,
        sample_dt_s: float | None = None,
        z_floor_m: float | None = None,
    ) -> PlanResult:
        path = np.asarray(path_w_m, dtype=float)
        if path.ndim == 2 and path.shape[0] == self.N:
            path = np.vstack([path[:1], path])
        views = np.asarray(views_w, dtype=float)
        n_path = path.shape[0] if path.ndim == 2 else self.N + 1  # a (3,) path is a constant k = 0..N
        if views.ndim == 2 and views.shape[0] == n_path - 1:
            views = np.vstack([views[:1], views])
        dt_in = self.cfg.ot_mpc.dt_s if sample_dt_s is None else sample_dt_s
        return self.ocp.solve_at(
            t_s, state, z_floor_m, path_w_m=path, path_vel_w_m_s=path_vel_w_m_s, views_w=views, sample_dt_s=dt_in
        )
