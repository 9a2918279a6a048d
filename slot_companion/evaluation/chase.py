"""Closed-loop point-mass chase: OT-MPC (or naive chasing, w_p = 0) against a moving object.

A pure function of its arguments: the vehicle is a point mass driven by the planner's acceleration
(zero-order hold over each control period, integrated exactly), the object moves ``static`` /
``line`` / ``ellipse`` on the ground, and the camera (ideally pointed at the object, as the
low-level controller would) delivers measurements at ``camera.rate_hz`` drawn from V (6) with the
seeded ``rng``, their errors correlated over ``object_estimator.noise_correlation_s`` (a first-order
Gauss-Markov process in the world frame whose marginal covariance is V; white if 0). The real
information filter (7) and Kalman predictor estimate the object; the planner sees only their
output. Returns time series of tr(P), distance and positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..estimation.information_filter import ObjectInformationFilter
from ..estimation.measurement import measurement_cam, sample_measurement
from ..estimation.predictor import ConstantVelocityPredictor, predict_object
from ..geometry import look_at_w_c
from ..planning.ot_mpc import OtMpc, vech
from ..planning.result import PlanStatus

MOTIONS = ("static", "line", "ellipse")
LINE_SPEED_M_S = 0.2  # Turtlebot3-class ground robot (max 0.22 m/s)
ELLIPSE_AXES_M = (1.2, 0.8)
ELLIPSE_RATE_RAD_S = 0.25  # 0.2-0.3 m/s along the ellipse
BRAKE_TIME_S = 0.5  # fallback when a solve fails: u = -v / BRAKE_TIME_S, clipped


def object_position_w_m(motion: str, t_s: float) -> np.ndarray:
    """Ground-truth object position (m, world) at ``t_s`` for ``static`` / ``line`` / ``ellipse`` (z = 0)."""
    if motion == "static":
        return np.zeros(3)
    if motion == "line":
        return np.array([LINE_SPEED_M_S * t_s, 0.0, 0.0])
    if motion == "ellipse":
        a, b = ELLIPSE_AXES_M
        th = ELLIPSE_RATE_RAD_S * t_s
        return np.array([a * np.sin(th), b * (1.0 - np.cos(th)), 0.0])
    raise ValueError(f"unknown motion {motion!r}; known: {MOTIONS}")


@dataclass(frozen=True)
class ChaseResult:
    """Time series of one run, sampled every control period; ``settle_s`` is skipped by the means."""

    t_s: np.ndarray  # (T,)
    tr_p_m2: np.ndarray  # (T,) trace of the filter's P (nan before the first measurement)
    distance_m: np.ndarray  # (T,) true vehicle-object distance
    distance_est_m: np.ndarray  # (T,) distance to the predictor's p_T,0* (what the planner constrains)
    p_b_w_m: np.ndarray  # (T, 3)
    p_t_w_m: np.ndarray  # (T, 3) true object position
    p_t_est_w_m: np.ndarray  # (T, 3) estimated object position (nan before the first measurement)
    solve_time_s: np.ndarray  # (number of solves,)
    n_failed: int
    settle_s: float

    @property
    def _settled(self) -> np.ndarray:
        return (self.t_s >= self.settle_s) & np.isfinite(self.tr_p_m2)

    @property
    def mean_tr_p_m2(self) -> float:
        return float(np.mean(self.tr_p_m2[self._settled]))

    @property
    def mean_distance_m(self) -> float:
        return float(np.mean(self.distance_m[self._settled]))

    @property
    def distance_range_m(self) -> tuple[float, float]:
        d = self.distance_m[self._settled]
        return float(d.min()), float(d.max())


def run_chase(
    config: Config,
    motion: str,
    duration_s: float,
    rng: np.random.Generator,
    planner: OtMpc | None = None,
    control_rate_hz: float | None = None,
    start_offset_w_m: tuple[float, float, float] | None = None,
    settle_s: float = 0.0,
) -> ChaseResult:
    """Fly the point mass for ``duration_s`` (s) with OT-MPC built from ``config`` (or the given ``planner``).

    ``control_rate_hz`` defaults to ``runtime.control_rate_hz``; the vehicle starts at rest at the
    object's initial position + ``start_offset_w_m`` (default: 1 m behind it in x at
    ``runtime.flight_altitude_m``). A failed solve is counted and answered by braking.
    """
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; known: {MOTIONS}")
    planner = planner or OtMpc(config)
    planner.reset()
    filt = ObjectInformationFilter(config.object_estimator)
    pred = ConstantVelocityPredictor(config.object_estimator)
    e_rho, e_beta = config.sensor_model.e_rho, config.sensor_model.e_beta
    dt = 1.0 / (control_rate_hz or config.runtime.control_rate_hz)
    meas_period = 1.0 / config.camera.rate_hz
    n_steps = int(round(duration_s / dt))
    umax = np.array(config.ot_mpc.u_max_m_s2)

    offset = np.array(start_offset_w_m or (-1.0, 0.0, config.runtime.flight_altitude_m), float)
    p_b = object_position_w_m(motion, 0.0) + offset
    v_b = np.zeros(3)
    next_meas_t = 0.0
    tau = config.object_estimator.noise_correlation_s
    a_corr = float(np.exp(-meas_period / tau)) if tau > 0.0 else 0.0
    noise_w = None

    out_t = np.empty(n_steps)
    out_tr = np.full(n_steps, np.nan)
    out_d = np.empty(n_steps)
    out_d_est = np.full(n_steps, np.nan)
    out_pb = np.empty((n_steps, 3))
    out_pt = np.empty((n_steps, 3))
    out_est = np.full((n_steps, 3), np.nan)
    solve_times: list[float] = []
    n_failed = 0
    for k in range(n_steps):
        t = k * dt
        p_t = object_position_w_m(motion, t)
        if k > 0:
            predict_object(filt, pred, dt)
        if t >= next_meas_t - 1e-9:
            R_w_c = look_at_w_c(p_b, p_t)
            z, V = sample_measurement(p_t, p_b, R_w_c, e_rho, e_beta, rng)
            z0 = measurement_cam(p_t, p_b, R_w_c)
            white_w = R_w_c @ (z - z0)
            noise_w = white_w if noise_w is None else a_corr * noise_w + np.sqrt(1.0 - a_corr**2) * white_w
            z = z0 + R_w_c.T @ noise_w
            filt.update(z, V, R_w_c, p_b)
            pred.update(z, V, R_w_c, p_b)
            next_meas_t += meas_period
        u = -v_b / BRAKE_TIME_S
        if filt.initialized:
            x0 = np.concatenate([p_b, v_b, vech(filt.info_matrix)])
            p_t_pred = pred.horizon(planner.n, planner.dt_s)
            res = planner.solve(x0, p_t_pred, t)
            out_d_est[k] = np.linalg.norm(p_b - p_t_pred[0])
            solve_times.append(res.solve_time_s)
            if res.status is PlanStatus.FAILED:
                n_failed += 1
            else:
                u = res.u0
            out_tr[k] = np.trace(filt.cov_w_m2)
            out_est[k] = filt.position_w_m
        u = np.clip(u, -umax, umax)
        out_t[k], out_d[k], out_pb[k], out_pt[k] = t, np.linalg.norm(p_b - p_t), p_b, p_t
        p_b = p_b + v_b * dt + 0.5 * u * dt**2
        v_b = v_b + u * dt
    return ChaseResult(
        out_t, out_tr, out_d, out_d_est, out_pb, out_pt, out_est, np.array(solve_times), n_failed, settle_s
    )
