"""``slot-companion bench`` entries for the planners: OT-MPC, SL-MPC, the view planner, PAMPC, and
one full control cycle (OT-MPC -> view planner -> SL-MPC).

Each entry is ``(config, rng) -> dict`` with :func:`slot_companion.timing.timing_summary`'s keys plus
what else it measured. Times are wall-clock (``perf_counter``) on this machine.
"""

from __future__ import annotations

import time

import numpy as np

from ..config import Config
from ..estimation.information_filter import ObjectInformationFilter
from ..estimation.measurement import sample_measurement
from ..estimation.predictor import ConstantVelocityPredictor, predict_object
from ..geometry import look_at_w_c
from ..planning.ot_mpc import OtMpc, vech
from ..planning.pampc import Pampc
from ..planning.sl_mpc import SlMpc
from ..planning.view_planner import ViewPlanner
from ..timing import timing_summary
from .chase import object_position_w_m, run_chase


def ot_mpc(config: Config, rng: np.random.Generator) -> dict:
    """``slot-companion bench`` entry: per-cycle OT-MPC solve time over >= 500 closed-loop cycles.

    Runs the point-mass chase (ellipse, 100 Hz control, RTI unless configured otherwise) and times
    every solve; reports the one-time build time too.
    """

    t0 = time.perf_counter()
    planner = OtMpc(config)
    build_s = time.perf_counter() - t0
    rate_hz = config.runtime.control_rate_hz
    result = run_chase(config, "ellipse", max(6.0, 600 / rate_hz), rng, planner=planner, settle_s=1.0)
    out = timing_summary(result.solve_time_s)
    out.update(
        build_s=round(build_s, 3), mode=config.ot_mpc.mode, objective=config.ot_mpc.objective,
        codegen=planner.codegen_used, failed=result.n_failed, mean_tr_p_m2=round(result.mean_tr_p_m2, 5),
        mean_distance_m=round(result.mean_distance_m, 3),
    )
    return out


def sl_mpc(config: Config, rng: np.random.Generator) -> dict:
    """SL-MPC closed-loop timing: 600 cycles at 100 Hz on the model itself, tracking a path step."""

    t0 = time.perf_counter()
    mpc = SlMpc(config)
    build_s = time.perf_counter() - t0
    model = mpc.model
    x = model.hover_state(np.zeros(3), 0.0, np.full(config.gimbal.n_g, 0.3))
    x[:3] += rng.normal(0.0, 0.05, 3)
    dt = 1.0 / config.runtime.control_rate_hz
    times, statuses = [], []
    target = np.array([2.0, 0.0, 0.0])
    view = np.array([np.cos(0.4), 0.0, -np.sin(0.4)])
    for i in range(600):
        path = np.tile(target if i >= 50 else np.zeros(3), (mpc.N + 1, 1))
        res = mpc.solve(i * dt, x, path, np.tile(view, (mpc.N, 1)))
        times.append(res.solve_time_s)
        statuses.append(res.status.value)
        x = model.step(x, res.u0, dt, substeps=2)
    out = timing_summary(times)
    out.update(
        failed=statuses.count("failed"), not_converged=statuses.count("not_converged"),
        final_pos_err_m=round(float(np.linalg.norm(x[:3] - target)), 4), build_s=round(build_s, 3),
        mode=config.sl_mpc.mode, qp_solver=config.sl_mpc.qp_solver, codegen=mpc.ocp.codegen_used, n_g=config.gimbal.n_g,
    )  # fmt: skip
    return out


def view_planner(config: Config, rng: np.random.Generator) -> dict:
    """View planner timing over 500 calls on a 300-feature textured patch along a moving path."""

    planner = ViewPlanner(config, rng=np.random.default_rng(config.view_planner.seed))
    N = config.sl_mpc.horizon_steps
    dt = config.sl_mpc.dt_s
    feats = np.column_stack([rng.uniform(0.0, 6.0, 300), rng.uniform(-3.0, 3.0, 300), np.zeros(300)])
    times, feasible, samples = [], 0, []
    view = np.array([np.cos(0.6), 0.0, -np.sin(0.6)])
    for i in range(500):
        t = i * 0.1
        start = np.array([0.3 * np.sin(0.2 * t), 0.3 * np.cos(0.2 * t), 1.5])
        path = start + np.outer(np.arange(1, N + 1) * dt, [0.3, 0.0, 0.0])
        obj = path + np.array([1.5, 0.0, -1.3])
        seq = planner.plan(view, path, feats, obj)
        times.append(seq.elapsed_s)
        feasible += seq.feasible
        samples.append(seq.samples)
        view = seq.views_w[0]
    out = timing_summary(times)
    out["feasible_fraction"] = round(feasible / len(times), 3)
    out["median_samples"] = int(np.median(samples))
    out["time_budget_ms"] = config.view_planner.time_budget_s * 1e3
    return out


def pampc(config: Config, rng: np.random.Generator) -> dict:
    """PAMPC closed-loop timing: 600 cycles at 100 Hz on the model, a static object off to the side."""

    mpc = Pampc(config)
    model = mpc.model
    x = model.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.full(config.gimbal.n_g, 0.3))
    x[:3] += rng.normal(0.0, 0.05, 3)
    obj = np.array([1.5, 1.0, 0.0])
    dt = 1.0 / config.runtime.control_rate_hz
    times, failed = [], 0
    for i in range(600):
        res = mpc.solve(i * dt, x, np.array([0.0, 0.0, 1.5]), obj)
        times.append(res.solve_time_s)
        failed += not res.usable
        x = model.step(x, res.u0, dt, substeps=2)
    out = timing_summary(times)
    out["failed"] = failed
    s = mpc.projection(x, obj)
    out["final_off_axis_deg"] = round(float(np.degrees(np.arctan(np.linalg.norm(s)))), 3)
    return out


def cycle(config: Config, rng: np.random.Generator) -> dict:
    """One full 100 Hz control cycle, 600 cycles: OT-MPC (object information filter + predictor fed
    by simulated range-bearing measurements) -> view planner (at ``runtime.view_planner_rate_hz``,
    300 ground features) -> SL-MPC, with the whole-body CasADi model as the plant and an object on
    the chase evaluator's ellipse. Times the planners' work per cycle (not the plant step)."""

    ot, sl = OtMpc(config), SlMpc(config)
    planner = ViewPlanner(config, rng=np.random.default_rng(config.view_planner.seed))
    filt, pred = ObjectInformationFilter(config.object_estimator), ConstantVelocityPredictor(config.object_estimator)
    model = sl.model
    e_rho, e_beta = config.sensor_model.e_rho, config.sensor_model.e_beta
    dt = 1.0 / config.runtime.control_rate_hz
    plan_every = max(1, int(round(config.runtime.control_rate_hz / config.runtime.view_planner_rate_hz)))
    meas_every = max(1, int(round(config.runtime.control_rate_hz / config.camera.rate_hz)))
    feats = np.column_stack([rng.uniform(-4.0, 4.0, 300), rng.uniform(-4.0, 4.0, 300), np.zeros(300)])
    p0 = object_position_w_m("ellipse", 0.0) + np.array([-1.5, 0.0, config.runtime.flight_altitude_m])
    x = model.hover_state(p0, 0.0, np.full(config.gimbal.n_g, 0.6))
    views = np.tile(model.view_vector(x), (sl.N, 1))
    total, t_ot, t_vp, t_sl, planned, failed = [], [], [], [], [], 0
    for k in range(600 + 50):
        t = k * dt
        p_t = object_position_w_m("ellipse", t)
        if k > 0:
            predict_object(filt, pred, dt)
        if k % meas_every == 0:
            R_w_c = look_at_w_c(x[:3], p_t)
            z, V = sample_measurement(p_t, x[:3], R_w_c, e_rho, e_beta, rng)
            filt.update(z, V, R_w_c, x[:3])
            pred.update(z, V, R_w_c, x[:3])
        if not filt.initialized:
            x = model.step(x, model.hover_input(), dt, substeps=2)
            continue
        c0 = time.perf_counter()
        p_t_pred = pred.horizon(ot.n, ot.dt_s)
        ot_res = ot.solve(np.concatenate([x[:3], x[7:10], vech(filt.info_matrix)]), p_t_pred, t)
        path = ot_res.extras["path_w_m"] if ot_res.usable else np.tile(x[:3], (sl.N + 1, 1))
        c1 = time.perf_counter()
        if k % plan_every == 0:
            views = planner.plan(model.view_vector(x), path[1:], feats, p_t_pred[1:]).views_w
        c2 = time.perf_counter()
        res = sl.solve(t, x, path, views)
        c3 = time.perf_counter()
        failed += (not res.usable) + (not ot_res.usable)
        x = model.step(x, res.u0 if res.usable else model.hover_input(), dt, substeps=2)
        if k >= 50:  # after the estimator has settled
            planned.append(k % plan_every == 0)
            total.append(c3 - c0)
            t_ot.append(c1 - c0)
            t_vp.append(c2 - c1)
            t_sl.append(c3 - c2)
    out = timing_summary(total)
    total_ms, planned = np.asarray(total) * 1e3, np.asarray(planned)
    out.update(
        p99_ms_planner_cycles=round(float(np.percentile(total_ms[planned], 99)), 4),
        p99_ms_other_cycles=round(float(np.percentile(total_ms[~planned], 99)), 4),
        ot_mpc_median_ms=round(float(np.median(t_ot)) * 1e3, 4),
        view_planner_p99_ms=round(float(np.percentile(t_vp, 99)) * 1e3, 4),
        sl_mpc_median_ms=round(float(np.median(t_sl)) * 1e3, 4),
        failed_solves=failed,
        mean_distance_m=round(float(np.linalg.norm(x[:3] - p_t)), 3),
    )
    return out
