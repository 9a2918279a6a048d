"""OT-MPC (11): point-mass vehicle + object information matrix; plans the chasing path p_b,k*.

State (8) x = [p_b (m), v_b (m/s), vech(S) (m^-2)] in R^12 (world ENU, vech order (9)), input
u = a_b (m/s^2) (10). The transition is RK4 (at least ``integrator_substeps`` substeps per dt) of

    p_b' = v_b,  v_b' = u,  S' = -S Q S + f_meas M(p_b, p_T(t))        ((7) with A = 0, (10))

where Q = ``object_estimator.process_noise_m2_s`` I, f_meas = min(``camera.rate_hz``, 1 / (2 tau)) the
effective independent measurements per second (so f_meas M is the information rate the real filter
receives, see ``information_filter``) and p_T(t) is linear between the predictor's p_T,k*
(parameters). Cost: sum_k w_p phi(S_k) + v_k^T W_v v_k + w_f L_k + sum_k u_k^T W_u u_k,
with phi selected by ``ot_mpc.objective``:

- ``trace_info``  phi = -log tr S      (the paper's)
- ``a_optimal``   phi =  log tr S^-1   (A-optimal: log of tr P)
- ``d_optimal``   phi = -log det S     (D-optimal)

and the localizability term L_k = |u_f| - u_f . e_k / |e_k| (|u_f| (1 - cos) of the angle from u_f),
e_k = p_T,k - p_b,k, u_f the feature direction (:func:`feature_direction`, a parameter): zero when the
vehicle looks at the object toward the feature map's features, 2 |u_f| from the opposite side, whatever
the distance (a term that grew with |e_k| drew the vehicle over the object, looking down at a blank floor;
in 3-D, looking steeply down at the object while the features stand on walls costs too). In the QP it
has its Gauss-Newton Hessian |u_f| J^T J, J = d(e/|e|)/dp_b = (I - e e^T / |e|^2) / |e|. Not in the paper:
its chase knows only the object, and in a room textured on one side the camera, which must keep the
object in view, then faces blank walls for whole laps (Table II Failed, docs/results/tables.md).
w_f = ``ot_mpc.w_features``.

Bounds: |v| <= v_max (k >= 1) and |u| <= u_max hard; the distance band d_min <= |p_b - p_T,k*| <= d_max
and the altitude band z_min <= z <= z_max (k >= 1) soft, with slacks on d^2 and z (exact L1 penalty
``slack_weight``), so that the QP stays feasible when the estimate jumps or the vehicle starts below
the band (take-off). A start that breaks the velocity bound beyond what u_max can fix within dt is
infeasible and reported as FAILED.
Naive chasing is the same problem with w_p = 0.

The NLP is built once at construction, stage-ordered so that HPIPM solves its QP by the Riccati
structure. ``mode: rti`` takes one SQP step per call (real-time iteration) with an
objective-only Hessian (Gauss-Newton-like; convexified: for a_optimal the Hessian of log g drops the
negative rank-1 part -grad g grad g^T / g^2), warm-started from the previous controls shifted by the
time since the previous call and rolled out from the current state. The rti step is damped: its QP adds
``step_damping`` |a_k - a_k,guess|^2 per stage to its cost (a proximal, Levenberg-Marquardt term; it vanishes
at a fixed point, so what the iteration converges to is unchanged). The Hessian leaves out the dynamics'
curvature (how S bends with p_b). With full steps the plans flipped every cycle at the chase's start, from one
side of the object, straight ahead, to the other: roll setpoints +-20 deg at 50 Hz for 0.3-0.5 s in every
lockstep scenario, and in ``fly`` the QPs of SL-MPC, which follows the path, then went infeasible.
``mode: converge`` iterates the same SQP with line search to convergence (``max_iter``), for reference. The
linearisation maps one stage's function over the horizon (its code holds one stage, not N). ``codegen: true``
compiles it and the warm start's roll-out to C once (cached on disk, keyed by a hash of the function) and falls
back to the uncompiled function when no compiler is present or compilation fails. The weights, the sensor model, q,
the information rate and the state scaling are a parameter of the functions (``_p_const``), not built in,
so that one compiled file serves every tuning of them.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ..config import Config
from ..estimation.information_filter import information_rate_hz
from .codegen import compile_cached
from .result import PlanResult, PlanStatus

NX, NU = 12, 3
NSLACK = 2  # per stage: distance band (on d^2), altitude band
_VECH = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # (9)
_REG = 1e-6  # diagonal regularisation of the QP Hessian (scaled variables)
_MIN_RANGE_M = 1e-3
_FEATURE_EPS_M = 0.1  # m, smooths the localizability term's direction e / |e| near the object
_HPIPM_STATUS = {
    "1": "iteration limit",
    "2": "minimum step length: usually an infeasible problem (state bounds that cannot hold)",
    "3": "NaN in the computation",
}


def vech(S: np.ndarray) -> np.ndarray:
    """Half-vectorisation (9) of a symmetric 3x3 matrix: [s_xx, s_xy, s_xz, s_yy, s_yz, s_zz]."""
    S = np.asarray(S, float)
    return np.array([S[i, j] for i, j in _VECH])


def unvech(s: np.ndarray) -> np.ndarray:
    """Inverse of :func:`vech`: symmetric 3x3 from its 6 entries."""
    s = np.asarray(s, float)
    S = np.empty((3, 3))
    for n, (i, j) in enumerate(_VECH):
        S[i, j] = S[j, i] = s[n]
    return S


def _sym_unvech(s) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(s[0], s[1], s[2]),
        ca.horzcat(s[1], s[3], s[4]),
        ca.horzcat(s[2], s[4], s[5]),
    )


def _sym_vech(S) -> ca.SX:
    return ca.vertcat(*[S[i, j] for i, j in _VECH])


def _sym_fim(rel, e_rho, e_beta) -> ca.SX:
    """M of (3) (m^-2) for relative position rel = p_T - p_C in the world frame (rotation invariant)."""
    r = ca.sqrt(ca.dot(rel, rel) + _MIN_RANGE_M**2)
    b = rel / r
    bbT = b @ b.T
    return bbT / (r**2 * e_rho) + (ca.SX.eye(3) - bbT) / (r * e_beta)


def _sym_det_and_adj_trace(S) -> tuple[ca.SX, ca.SX]:
    """det S and tr adj(S) (sum of principal 2x2 minors), so tr S^-1 = tr adj(S) / det S."""
    det = ca.det(S)
    minors = S[1, 1] * S[2, 2] - S[1, 2] ** 2 + S[0, 0] * S[2, 2] - S[0, 2] ** 2 + S[0, 0] * S[1, 1] - S[0, 1] ** 2
    return det, minors


def _phi_and_convex_hessian(objective: str, s_vars: ca.SX, info_scale) -> tuple[ca.SX, ca.SX]:
    """phi(S) of the selected objective and a positive semidefinite Hessian of it w.r.t. ``s_vars``.

    ``s_vars`` are the scaled entries vech(S) / info_scale.
    """
    S = _sym_unvech(s_vars * info_scale)
    if objective == "trace_info":
        phi = -ca.log(ca.trace(S))
        hess = ca.hessian(phi, s_vars)[0]  # convex in S: exact Hessian is PSD
    elif objective == "a_optimal":
        det, minors = _sym_det_and_adj_trace(S)
        g = minors / det  # tr S^-1, convex on S > 0
        phi = ca.log(g)
        hess = ca.hessian(g, s_vars)[0] / g  # Hessian of log g without -grad g grad g^T / g^2
    elif objective == "d_optimal":
        phi = -ca.log(ca.det(S))
        hess = ca.hessian(phi, s_vars)[0]  # convex on S > 0
    else:  # pragma: no cover - the schema restricts the literal
        raise ValueError(f"unknown objective {objective!r}")
    return phi, hess


class OtMpc:
    """The OCP (11), built once; call :meth:`solve` every control cycle.

    ``solve(x0, p_t_pred_w_m, t_s)``: current state (12,) = [p_b, v_b, vech(S)] and the predicted object
    positions p_T,k* (N+1, 3) for k = 0..N at ``dt_s``; returns a :class:`PlanResult` with
    ``u0`` the acceleration command (m/s^2, world), ``x_pred`` (N+1, 12), ``u_pred`` (N, 3) and
    ``extras``: ``path_w_m`` (N+1, 3) = p_b,k*, ``tr_p_pred_m2`` (N+1,) = tr S_k^-1,
    ``distance_m`` (N+1,), ``slack_max_m2`` (largest distance-band violation in d^2),
    ``altitude_slack_max_m`` (largest altitude-band violation).
    """

    def __init__(self, config: Config) -> None:
        c = config.ot_mpc
        self.cfg = c
        self.n = c.horizon_steps
        self.dt_s = c.dt_s
        self.mode = c.mode
        e_rho, e_beta = config.sensor_model.e_rho, config.sensor_model.e_beta
        q = config.object_estimator.process_noise_m2_s
        rate_hz = information_rate_hz(config.camera.rate_hz, config.object_estimator.noise_correlation_s)
        d_mid = 0.5 * (c.d_min_m + c.d_max_m)
        # typical steady-state lateral information sqrt(rate / (d e_beta q)), used to scale vech(S)
        self.info_scale = float(np.sqrt(rate_hz / (d_mid * e_beta * q)))
        # the numbers the OCP's functions take as a parameter (not built in), so that a compiled linearisation
        # serves every tuning of them (naive chasing's w_p = 0, the sensor model, the weights)
        self._p_const = np.concatenate([
            [q, rate_hz, e_rho, e_beta, self.info_scale, c.w_p, c.slack_weight, c.w_features], c.w_v, c.w_u,
        ]).astype(float)  # fmt: skip
        t0 = time.perf_counter()
        self._build(e_rho, e_beta, q, rate_hz)
        self.build_s = time.perf_counter() - t0
        self._warm: np.ndarray | None = None
        self._t_prev: float | None = None

    # ------------------------------------------------------------------ build
    def _build(self, e_rho: float, e_beta: float, q: float, rate_hz: float) -> None:
        """The OCP's functions. Built in as numbers: only the structure (N, dt, substeps, objective); the rest
        (``_p_const``: the weights, the sensor model, q, the information rate, the state scaling) is the parameter C."""
        c, N, dt = self.cfg, self.n, self.dt_s
        scale = np.concatenate([np.ones(6), np.full(6, self.info_scale)])  # physical = scale * scaled
        self._scale = scale
        C = ca.SX.sym("c", self._p_const.size)
        q_s, rate_s, e_rho_s, e_beta_s, sc = C[0], C[1], C[2], C[3], C[4]
        w_p_s, w_s, w_f_s = C[5], C[6], C[7]
        w_v_s, w_u_s = C[8:11], C[11:14]

        # continuous dynamics in scaled state
        xs = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        pt = ca.SX.sym("pt", 3)
        S = _sym_unvech(xs[6:] * sc)
        Sdot = -q_s * (S @ S) + rate_s * _sym_fim(pt - xs[:3], e_rho_s, e_beta_s)
        xdot = ca.vertcat(xs[3:6], u, _sym_vech(Sdot) / sc)
        f = ca.Function("f", [xs, u, pt, C], [xdot])

        # RK4 over one shooting interval, p_T linear between p_T,k* and p_T,k+1*
        pa, pb = ca.SX.sym("pa", 3), ca.SX.sym("pb", 3)
        # RK4 of S' = -S Q S + f M is stable for 2 q |S| h < 2.8; at the steady state of the nearest
        # distance |S| ~ sqrt(f |M| / q), |M| the larger of the range information 1 / (d^2 e_rho) and the
        # lateral 1 / (d e_beta): use at least enough substeps for 2 q |S| h <= 1.
        m_max = max(1.0 / (c.d_min_m**2 * e_rho), 1.0 / (c.d_min_m * e_beta))
        s_ss = np.sqrt(rate_hz * m_max / q)
        m = max(c.integrator_substeps, int(np.ceil(2.0 * q * s_ss * dt)))
        self.substeps = m
        h = dt / m
        self._info_max = 1.0 / (q * h)
        xk = xs
        for i in range(m):
            s0, s1 = i / m, (i + 1) / m
            p0 = pa + s0 * (pb - pa)
            p1 = pa + s1 * (pb - pa)
            ph = 0.5 * (p0 + p1)
            k1 = f(xk, u, p0, C)
            k2 = f(xk + h / 2 * k1, u, ph, C)
            k3 = f(xk + h / 2 * k2, u, ph, C)
            k4 = f(xk + h * k3, u, p1, C)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        F = ca.Function("F", [xs, u, pa, pb, C], [xk])
        self._rollout = F.mapaccum("rollout", N)
        self._p_const_rows = np.tile(self._p_const[:, None], (1, N))

        # objective pieces
        s_vars = ca.SX.sym("s", 6)
        phi, phi_hess = _phi_and_convex_hessian(c.objective, s_vars, sc)
        phi_f = ca.Function("phi", [s_vars, C], [phi, phi_hess])

        # One shooting stage k < N as a function, and the terminal stage N: the objective's terms on x_k
        # (phi, the velocity cost and, from k = 1 on (``on``), the localizability term) and on u_k, their
        # gradients and convexified Hessian blocks, and the stage's constraint rows with their Jacobians. The
        # horizon maps the stage function, so that its compiled code holds one stage, not N.
        nus = NU + NSLACK
        xk, xk1, uk = ca.SX.sym("xk", NX), ca.SX.sym("xk1", NX), ca.SX.sym("uk", nus)
        pta, ptb = ca.SX.sym("pta", 3), ca.SX.sym("ptb", 3)
        P_f = ca.SX.sym("p_f", 3)  # feature direction u_f (|u_f| <= 1)
        on = ca.SX.sym("on")  # 1: the stage's x carries the localizability term (k >= 1)
        u_f_norm = ca.sqrt(ca.dot(P_f, P_f))

        def x_terms(x, pt, on_k):
            phi_k, hphi_k = phi_f(x[6:], C)
            jx = w_p_s * phi_k + ca.dot(w_v_s, x[3:6] ** 2)
            hx = ca.SX(NX, NX)  # structurally sparse
            hx[3:6, 3:6] = ca.diag(2 * w_v_s)
            hx[6:, 6:] = w_p_s * hphi_k
            e = pt - x[:3]
            ne = ca.sqrt(ca.dot(e, e) + _FEATURE_EPS_M**2)
            jx += on_k * w_f_s * (u_f_norm - ca.dot(P_f, e) / ne)
            hx[:3, :3] = on_k * w_f_s * u_f_norm * (ca.SX.eye(3) - e @ e.T / ne**2) / ne**2
            return jx, ca.gradient(jx, x), hx

        jx, gx, hx = x_terms(xk, pta, on)
        a_k, sd, sz = uk[:NU], uk[NU], uk[NU + 1]
        ju = ca.dot(w_u_s, a_k**2) + w_s * (sd + sd**2 + sz + sz**2)
        hu = ca.diag(ca.vertcat(2 * w_u_s, 2 * w_s, 2 * w_s))
        x_next = F(xk, a_k, pta, ptb, C)
        rel = x_next[:3] - ptb
        d2 = ca.dot(rel, rel)
        gk = ca.vertcat(xk1 - x_next, d2 + sd, d2 - sd, x_next[2] + sz, x_next[2] - sz)  # d(gk)/d(xk1) = [I; 0]
        stage_fn = ca.Function(
            "ot_mpc_stage", [xk, uk, xk1, pta, ptb, P_f, C, on],
            [jx + ju, gx, ca.gradient(ju, uk), hx, hu, gk, ca.jacobian(gk, xk), ca.jacobian(gk, uk)],
        )  # fmt: skip
        jN, gN, hN = x_terms(xk, pta, 1.0)
        term_fn = ca.Function("ot_mpc_terminal", [xk, pta, P_f, C], [jN, gN, hN])
        ng_stage = NX + 4

        # Bounds, in the variable order [x0, u0, x1, u1, ..., x_N] (u_k = [a_k (3), sd_{k+1}, sz_{k+1}], slacks
        # >= 0 of the distance (m^2) and altitude (m) bands at stage k + 1); constraints per stage k: the gap
        # x_{k+1} - F(x_k, u_k) (12 rows), then the bands at stage k + 1 written on F(x_k, u_k) (4 rows), so each
        # row involves only stage k (and x_{k+1} in the gap): HPIPM's structure. x_0 is fixed by its bounds.
        inf = np.inf
        vmax, umax = np.array(c.v_max_m_s), np.array(c.u_max_m_s2)
        self._umax = umax
        lbw = [0.0] * NX  # x_0: replaced by x0 per solve
        ubw = [0.0] * NX
        lbg, ubg = [], []
        for _ in range(N):
            lbw += [*(-umax), 0.0, 0.0] + [-inf, -inf, -inf, *(-vmax)] + [-inf] * 6
            ubw += [*umax, inf, inf] + [inf, inf, inf, *vmax] + [inf] * 6
            lbg += [0.0] * NX + [c.d_min_m**2, -inf, c.z_min_m, -inf]
            ubg += [0.0] * NX + [inf, c.d_max_m**2, inf, c.z_max_m]
        stage = NX + nus
        nw, ng = N * stage + NX, N * ng_stage
        np_ = NX + 3 * (N + 1) + 3 + self._p_const.size  # p = [x0, vec(p_T) (3 x (N + 1)), u_f, C]
        self._idx_x = np.array([np.arange(k * stage, k * stage + NX) for k in range(N + 1)])
        self._idx_u = np.array([np.arange(k * stage + NX, k * stage + NX + NU) for k in range(N)])
        self._idx_s = np.array([k * stage + NX + NU for k in range(N)])  # distance slacks (m^2)
        self._idx_sz = self._idx_s + 1  # altitude slacks (m)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._nw, self._ng = nw, ng

        # Real-time iteration: one linearisation (objective gradient, constraints, their Jacobian and the
        # convexified objective Hessian, block-diagonal) and one structured QP (HPIPM) per call.
        wm, pm = ca.MX.sym("w", nw), ca.MX.sym("p", np_)
        ws = ca.reshape(wm[: N * stage], stage, N)  # column k = [x_k; u_k]
        xs_m, us_m, x_last = ws[:NX, :], ws[NX:, :], wm[N * stage :]
        pt_m = ca.reshape(pm[NX : NX + 3 * (N + 1)], 3, N + 1)
        pf_m, c_m = pm[NX + 3 * (N + 1) : NX + 3 * (N + 1) + 3], pm[NX + 3 * (N + 1) + 3 :]
        _, gx_m, gu_m, hx_m, hu_m, g_m, jx_m, ju_m = stage_fn.map(N)(
            xs_m, us_m, ca.horzcat(xs_m[:, 1:], x_last), pt_m[:, :N], pt_m[:, 1:], pf_m, c_m,
            ca.DM([[0.0] + [1.0] * (N - 1)]),
        )  # fmt: skip
        _, gN_m, hN_m = term_fn(x_last, pt_m[:, N], pf_m, c_m)
        e_next = ca.MX(ca.vertcat(ca.DM.eye(NX), ca.DM(4, NX)))  # d(gap)/d(x_{k+1}); the bands have none
        rows = []
        for k in range(N):
            blocks = [jx_m[:, k * NX : (k + 1) * NX], ju_m[:, k * nus : (k + 1) * nus], e_next]
            if k:
                blocks.insert(0, ca.MX(ng_stage, k * stage))
            if nw - (k + 1) * stage - NX:
                blocks.append(ca.MX(ng_stage, nw - (k + 1) * stage - NX))
            rows.append(ca.horzcat(*blocks))
        hess_blocks = []
        for k in range(N):
            hess_blocks += [hx_m[:, k * NX : (k + 1) * NX], hu_m[:, k * nus : (k + 1) * nus]]
        H = ca.diagcat(*hess_blocks, hN_m) + _REG * ca.MX.eye(nw)
        self._lin = ca.Function(
            "ot_mpc_lin", [wm, pm],
            [ca.vertcat(ca.vec(ca.vertcat(gx_m, gu_m)), gN_m), ca.vec(g_m), ca.vertcat(*rows), H],
            ["w", "p"], ["grad_f", "g", "jac_g", "hess"],
        )  # fmt: skip
        self.codegen_used, self.codegen_message = False, "codegen off"
        if c.codegen:
            size = stage_fn.n_instructions() + term_fn.n_instructions() + self._lin.n_instructions()
            self._lin, self.codegen_used, self.codegen_message = compile_cached(self._lin, size)
            if self.codegen_used:  # the warm start's roll-out too (its RK4 substeps are as many)
                self._rollout = compile_cached(self._rollout, F.n_instructions() + self._rollout.n_instructions())[0]
        qp_opts = {
            "error_on_fail": False, "print_time": False,
            "N": N, "nx": [NX] * (N + 1), "nu": [NU + NSLACK] * N + [0], "ng": [4] * N + [0],
            "hpipm": {  # residual tolerances 1e-6: the defaults (1e-8) are not reached within iter_max here
                "mode": "balance", "iter_max": 50,
                "res_g_max": 1e-6, "res_b_max": 1e-6, "res_d_max": 1e-6, "res_m_max": 1e-6,
            },
        }
        # the RTI step's proximal term on the accelerations (the fixed point is the same; see the module docstring)
        prox = np.zeros(nw)
        prox[self._idx_u.ravel()] = 2.0 * c.step_damping  # the cost's Hessian: step_damping |da|^2
        self._step_prox = ca.DM(ca.Sparsity.diag(nw), prox) if c.step_damping > 0 else None
        self._qp = ca.conic("ot_mpc_qp", "hpipm", {"h": self._lin.sparsity_out("hess"),
                                                   "a": self._lin.sparsity_out("jac_g")}, qp_opts)  # fmt: skip
        self._nlp = None
        if self.mode == "converge":  # the same stages, inlined, for CasADi's SQP
            X = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
            U = [ca.SX.sym(f"u{k}", nus) for k in range(N)]
            P_x0, P_t, P_fs, Cs = ca.SX.sym("p_x0", NX), ca.SX.sym("p_t", 3, N + 1), ca.SX.sym("p_f", 3), ca.SX.sym(
                "c", self._p_const.size)  # fmt: skip
            J, g = term_fn(X[N], P_t[:, N], P_fs, Cs)[0], []
            for k in range(N):
                out = stage_fn(X[k], U[k], X[k + 1], P_t[:, k], P_t[:, k + 1], P_fs, Cs, 1.0 if k else 0.0)
                J, g = J + out[0], [*g, out[5]]
            wv = ca.vertcat(*[v for k in range(N) for v in (X[k], U[k])], X[N])
            pv = ca.vertcat(P_x0, ca.vec(P_t), P_fs, Cs)
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
            hess_lag = ca.Function("hess_lag", [wm, pm, lam_f, lam_g], [lam_f * H],
                                   ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])  # fmt: skip
            self._nlp = ca.nlpsol(
                "ot_mpc", "sqpmethod", {"x": wv, "p": pv, "f": J, "g": ca.vertcat(*g)},
                {
                    "qpsol": "hpipm", "qpsol_options": qp_opts,
                    "hess_lag": hess_lag, "max_iter": c.max_iter, "tol_pr": 1e-6, "tol_du": 1e-4,
                    "print_header": False, "print_iteration": False, "print_status": False,
                    "print_time": False, "error_on_fail": False,
                },
            )

    # ------------------------------------------------------------------ solve
    def reset(self) -> None:
        """Forget the warm start (e.g. after the object was lost)."""
        self._warm = self._t_prev = None

    def _failed(self, message: str, t0: float, iterations: int = 0) -> PlanResult:
        self.reset()
        N = self.n
        return PlanResult(
            PlanStatus.FAILED, np.full(NU, np.nan), np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan),
            time.perf_counter() - t0, iterations, message,
        )

    def _initial_guess(self, x0s: np.ndarray, pt: np.ndarray, t_s: float | None) -> np.ndarray:
        """Warm start: the previous controls shifted by the time elapsed since the last solve (one stage
        when ``t_s`` is not given), states rolled out from the current state with them (so the guess
        is dynamically consistent and S stays physical), slacks set to the band violation."""
        N = self.n
        U = np.zeros((N, NU))
        if self._warm is not None:
            us = self._warm[self._idx_u]
            shift = 1.0 if t_s is None or self._t_prev is None else (t_s - self._t_prev) / self.dt_s
            tau = np.clip(np.arange(N) + max(shift, 0.0), 0.0, N - 1)
            lo = np.floor(tau).astype(int)
            hi = np.minimum(lo + 1, N - 1)
            frac = (tau - lo)[:, None]
            U = (1.0 - frac) * us[lo] + frac * us[hi]
        X = np.asarray(self._rollout(x0s, U.T, pt[:-1].T, pt[1:].T, self._p_const_rows)).T  # (N, 12), scaled
        X = np.vstack([x0s, X])
        w = np.zeros(self._nw)
        w[self._idx_x] = X
        w[self._idx_u] = U
        d2 = np.sum((X[1:, :3] - pt[1:]) ** 2, axis=1)
        c = self.cfg
        w[self._idx_s] = np.maximum(0.0, np.maximum(c.d_min_m**2 - d2, d2 - c.d_max_m**2))
        w[self._idx_sz] = np.maximum(0.0, np.maximum(c.z_min_m - X[1:, 2], X[1:, 2] - c.z_max_m))
        return w

    def solve(
        self, x0: np.ndarray, p_t_pred_w_m: np.ndarray, t_s: float | None = None, feature_dir: np.ndarray | None = None
    ) -> PlanResult:
        """One control cycle: plan from the state ``x0`` (12,) against p_T,k* ``p_t_pred_w_m`` (N+1, 3).

        ``t_s`` (s) is the caller's clock; the warm start is shifted by the time since the previous
        solve (by one stage dt when not given). ``feature_dir``: u_f (3,) of :func:`feature_direction`
        (None: no features known, the localizability term is off).

        Never raises for bad numbers: non-finite or malformed input, a non-positive-definite S, a QP
        failure or a non-finite solution give ``PlanStatus.FAILED`` (and reset the warm start).
        """
        t0 = time.perf_counter()
        N = self.n
        x0 = np.asarray(x0, float).ravel()
        pt = np.asarray(p_t_pred_w_m, float)
        if x0.shape != (NX,) or pt.shape != (N + 1, 3):
            return self._failed(f"bad input shapes x0 {x0.shape}, p_t {pt.shape}; want ({NX},), ({N + 1}, 3)", t0)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(pt))):
            return self._failed("non-finite state or object prediction", t0)
        if t_s is not None and not np.isfinite(t_s):
            return self._failed(f"non-finite time t_s {t_s}", t0)
        u_f = np.zeros(3) if feature_dir is None else np.asarray(feature_dir, float).ravel()
        if u_f.shape != (3,) or not np.all(np.isfinite(u_f)):
            return self._failed(f"bad feature direction {u_f!r}; want 3 finite numbers", t0)
        u_f = u_f / max(1.0, float(np.linalg.norm(u_f)))
        lam, vecs = np.linalg.eigh(unvech(x0[6:]))
        if lam[0] <= 0.0:
            return self._failed("information matrix S is not positive definite", t0)
        # Information above 1 / (q h) is forgotten within one RK4 substep h (exactly, S(h) < 1/(q h)),
        # and would make the explicit RK4 of S' = -S Q S unstable: clamp it for the prediction.
        clamped = bool(lam[-1] > self._info_max)
        if clamped:
            x0 = x0.copy()
            x0[6:] = vech((vecs * np.minimum(lam, self._info_max)) @ vecs.T)
        x0s = x0 / self._scale
        w0 = self._initial_guess(x0s, pt, t_s)
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[self._idx_x[0]] = ubw[self._idx_x[0]] = x0s  # x_0 = x(t)
        p = np.concatenate([x0, pt.ravel(), u_f, self._p_const])  # ca.vec of 3 x (N+1) = row-major (N+1, 3)
        try:
            if self._nlp is None:
                w, iters, ok, ret = self._rti_step(w0, p, lbw, ubw)
            else:
                w, iters, ok, ret = self._converge(w0, p, lbw, ubw)
        except RuntimeError as exc:  # CasADi raises on evaluation errors
            return self._failed(f"solver error: {exc}", t0)
        if not np.all(np.isfinite(w)):
            return self._failed(f"non-finite solution ({ret})", t0, iters)
        if ok is None:
            return self._failed(f"solver failed: {ret}", t0, iters)
        status = PlanStatus.OK if ok else PlanStatus.NOT_CONVERGED
        xs = w[self._idx_x] * self._scale
        us = w[self._idx_u]
        u0 = np.clip(us[0], -self._umax, self._umax)
        tr_p = _trace_inverse(xs[:, 6:])
        self._warm, self._t_prev = w, t_s
        return PlanResult(
            status, u0, xs, us, time.perf_counter() - t0, iters, "" if ok else ret,
            extras={
                "path_w_m": xs[:, :3].copy(),
                "tr_p_pred_m2": tr_p,
                "distance_m": np.linalg.norm(xs[:, :3] - pt, axis=1),
                "slack_max_m2": float(w[self._idx_s].max()),
                "altitude_slack_max_m": float(w[self._idx_sz].max()),
                "info_clamped": clamped,
            },
        )

    def _rti_step(
        self, w0: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray
    ) -> tuple[np.ndarray, int, bool | None, str]:
        """One SQP step: linearise at w0, solve the damped QP for the step, take it."""
        grad, g, jac, hess = self._lin(w0, p)
        g = np.asarray(g).ravel()
        h = hess + self._step_prox if self._step_prox is not None else hess
        sol = self._qp(h=h, g=grad, a=jac, lba=self._lbg - g, uba=self._ubg - g, lbx=lbw - w0, ubx=ubw - w0)
        st = self._qp.stats()
        ret = str(st.get("return_status", ""))
        if not st.get("success", False):
            return w0, 1, None, f"QP failed: HPIPM status {ret} ({_HPIPM_STATUS.get(ret, 'unknown')})"
        return w0 + np.asarray(sol["x"]).ravel(), 1, True, ret

    def _converge(
        self, w0: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray
    ) -> tuple[np.ndarray, int, bool | None, str]:
        """SQP with line search to convergence (reference mode)."""
        sol = self._nlp(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=self._lbg, ubg=self._ubg)
        st = self._nlp.stats()
        ret = str(st.get("return_status", ""))
        ok = True if st.get("success") else False if st.get("unified_return_status") == "SOLVER_RET_LIMITED" else None
        return np.asarray(sol["x"]).ravel(), int(st.get("iter_count", 0)), ok, ret


def feature_direction(features_w_m: np.ndarray, p_t_w_m: np.ndarray, min_range_m: float = 0.5) -> np.ndarray | None:
    """u_f (3,): the mean unit vector from the object ``p_t_w_m`` (3,) to the map's features
    ``features_w_m`` (M, 3), world frame. Its length (0..1) says how much the features lie to one side
    (about 0.8 for a room textured on one wall, near 0 for a textured floor all around); features within
    ``min_range_m`` (m) of the object are left out (no direction). None when no feature is left."""
    d = np.asarray(features_w_m, float).reshape(-1, 3) - np.asarray(p_t_w_m, float)
    r = np.linalg.norm(d, axis=1)
    keep = np.isfinite(r) & (r >= min_range_m)
    if not np.any(keep):
        return None
    return np.mean(d[keep] / r[keep, None], axis=0)


def _trace_inverse(vech_s: np.ndarray) -> np.ndarray:
    """tr S^-1 (m^2) for each row vech(S) of ``vech_s`` (n, 6); inf where S is not positive definite."""
    S = vech_s[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
    lam = np.linalg.eigvalsh(S)
    with np.errstate(divide="ignore"):
        return np.where(lam[:, 0] > 0, np.sum(1.0 / np.abs(lam), axis=1), np.inf)
