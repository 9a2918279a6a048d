"""COFEE view information (12)-(14) and the time-based RRT view sequence (15)."""

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.estimation.measurement import fim_trace
from slot_companion.planning.view_planner import (
    InformationModel,
    ViewPlanner,
    incidence_angles,
    view_information,
    visibility,
)

N = 10
DT_S = 0.1


def _cfg(**vp):
    over = ["view_planner.time_budget_s=10.0"] + [f"view_planner.{k}={v}" for k, v in vp.items()]
    return load_config([], over)


def _dir(az, el):
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _path(v=(0.3, 0.0, 0.0)):
    return np.array([0.0, 0.0, 1.5]) + np.outer(np.arange(1, N + 1) * DT_S, v)


def _cluster(center, n, spread, rng):
    return center + rng.normal(0.0, spread, (n, 3)) * np.array([1.0, 1.0, 0.0])


def _check_sequence(planner, seq, c0, path, feats, obj):
    """Everything (15) asks, recomputed independently of the planner."""
    cos_d = np.cos(planner.cfg.delta_max_rad)
    views = np.vstack([c0, seq.views_w])
    assert np.allclose(np.linalg.norm(seq.views_w, axis=1), 1.0)
    assert np.all(np.sum(views[1:] * views[:-1], axis=1) > cos_d - 1e-9)
    assert np.all(planner.reachable(seq.views_w, tol_rad=1e-6))
    objs = [None] * N if obj is None else np.broadcast_to(obj, (N, 3))
    tr = np.array([planner.info.trace(seq.views_w[k], path[k], feats, objs[k])[0] for k in range(N)])
    assert np.allclose(tr, seq.traces, rtol=1e-9)
    return tr


# ---------------------------------------------------------------------------- information
def test_visibility_is_one_on_axis_half_at_fov_and_falls_off_outside():
    fov, a = 0.52, 10.0
    beta = np.linspace(0.0, np.pi, 400)
    vis = visibility(beta, fov, a)
    assert vis[0] > 0.9999 and np.isclose(visibility(fov, fov, a), 0.5)
    assert np.all(np.diff(vis) <= 1e-15)  # monotone, also beyond 2 fov (where (14) as printed turns up)
    floor = 1.0 / (1.0 + np.exp(a))
    assert np.isclose(visibility(np.pi, fov, a), floor) and np.isclose(visibility(5 * fov, fov, a), floor)
    assert visibility(1.3 * fov, fov, a) < 0.05


def test_trace_equals_trace_of_the_information_matrix_and_is_vectorized():
    cfg = load_config()
    m = InformationModel.from_config(cfg)
    rng = np.random.default_rng(0)
    feats = rng.uniform([-3, -3, 0], [3, 3, 0.5], (300, 3))
    p_b, obj = np.array([0.0, 0.0, 1.5]), np.array([1.5, 0.2, 0.0])
    views = np.array([_dir(az, el) for az, el in rng.uniform([-np.pi, -1.5], [np.pi, 0.3], (20, 2))])
    tr = m.trace(views, p_b, feats, obj)
    assert tr.shape == (20,)
    for c, t in zip(views, tr):
        assert np.isclose(np.trace(view_information(m, c, p_b, feats, obj)), t, rtol=1e-10)
    beta = incidence_angles(views, p_b, feats)
    assert beta.shape == (20, 300) and np.all((beta >= 0) & (beta <= np.pi))


def test_information_is_gathered_only_inside_the_field_of_view():
    cfg = load_config()
    m = InformationModel.from_config(cfg)
    rng = np.random.default_rng(1)
    p_b = np.array([0.0, 0.0, 1.5])
    feats = _cluster(np.array([2.0, 0.0, 0.0]), 50, 0.1, rng)
    at = feats.mean(axis=0) - p_b
    at /= np.linalg.norm(at)
    full = np.sum(fim_trace(p_b, feats, cfg.sensor_model.e_rho, cfg.sensor_model.e_beta))
    assert m.trace(at, p_b, feats, None)[0] > 0.99 * full
    away = _dir(np.pi, -0.3)  # looking backwards
    assert m.trace(away, p_b, feats, None)[0] < 1e-3 * full
    # sliding the view off the cluster lowers the information monotonically
    az0, el0 = np.arctan2(at[1], at[0]), np.arcsin(at[2])
    vals = [m.trace(_dir(az0 + d, el0), p_b, feats, None)[0] for d in np.linspace(0.0, 1.5, 16)]
    assert np.all(np.diff(vals) < 0) and vals[-1] < 0.05 * vals[0]


def test_object_term_is_weighted_by_w_t_and_needs_the_object_in_view():
    cfg = load_config()
    m = InformationModel.from_config(cfg)
    p_b, obj = np.array([0.0, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    at = (obj - p_b) / np.linalg.norm(obj - p_b)
    tr_t = fim_trace(p_b, obj, cfg.sensor_model.e_rho, cfg.sensor_model.e_beta)
    empty = np.zeros((0, 3))
    expected = cfg.view_planner.w_t * tr_t * visibility(0.0, m.fov_rad, m.vis_a)
    assert np.isclose(m.trace(at, p_b, empty, obj)[0], expected)
    assert m.trace(_dir(np.pi, 0.0), p_b, empty, obj)[0] < 1e-3 * cfg.view_planner.w_t * tr_t
    assert m.trace(at, p_b, empty, None)[0] == 0.0


# ---------------------------------------------------------------------------- time-based RRT
def test_planner_meets_15_when_a_feasible_sequence_exists():
    """Features lie in one patch 40 deg to the left of the current view; the object is ahead. Only
    views that turn toward the patch at <= delta_max per step and keep the object near the edge of
    the view pass trace_min; the planner must find such a sequence."""
    rng = np.random.default_rng(2)
    path = _path()
    obj = np.array([2.0, 0.0, 0.0])
    feats = _cluster(np.array([1.8, 1.6, 0.0]), 120, 0.3, rng)
    c0 = _dir(0.0, -0.6)
    cfg = _cfg(w_t=10.0, trace_min=1.0e5, max_samples=4000)
    planner = ViewPlanner(cfg)
    tr_c0 = planner.info.trace(c0, path[0], feats, obj)[0]
    assert tr_c0 < cfg.view_planner.trace_min  # the current view does not satisfy it: the RRT must turn
    seq = planner.plan(c0, path, feats, obj)
    assert seq.feasible
    tr = _check_sequence(planner, seq, c0, path, feats, obj)
    assert np.all(tr > cfg.view_planner.trace_min)


def test_first_view_infeasible_but_later_ones_reachable():
    """Level 1 is only feasible within delta_max of c0 at the right side; a search is needed."""
    rng = np.random.default_rng(5)
    path = _path((0.0, 0.0, 0.0))
    feats = _cluster(np.array([1.5, -1.0, 0.0]), 150, 0.25, rng)
    c0 = _dir(-0.2, -0.5)
    cfg = _cfg(trace_min=1.5e5, max_samples=4000)
    planner = ViewPlanner(cfg)
    seq = planner.plan(c0, path, feats, None)
    assert seq.feasible
    assert np.all(_check_sequence(planner, seq, c0, path, feats, None) > cfg.view_planner.trace_min)


def test_no_feasible_sequence_is_flagged_and_best_is_returned():
    """A featureless ground (the paper's white floor) and no object: tr(I) = 0 < trace_min anywhere."""
    rng = np.random.default_rng(3)
    path = _path()
    c0 = _dir(0.3, -0.4)
    cfg = _cfg(max_samples=300)
    planner = ViewPlanner(cfg)
    seq = planner.plan(c0, path, np.zeros((0, 3)), None)
    assert not seq.feasible and seq.views_w.shape == (N, 3)
    _check_sequence(planner, seq, c0, path, np.zeros((0, 3)), None)
    # a patch far behind, out of reach within N delta_max turns: infeasible, but the best is toward it
    feats = _cluster(np.array([-4.0, 0.0, 0.0]), 100, 0.3, rng)
    seq = planner.plan(c0, path, feats, None)
    assert not seq.feasible
    tr = _check_sequence(planner, seq, c0, path, feats, None)
    assert np.all(np.isfinite(tr)) and seq.samples >= cfg.view_planner.max_samples


def test_planner_is_deterministic_with_a_seed_and_the_sample_cap_binding():
    rng = np.random.default_rng(4)
    path = _path()
    feats = _cluster(np.array([-4.0, 0.0, 0.0]), 100, 0.3, rng)  # infeasible: runs to the cap
    c0 = _dir(0.3, -0.4)
    cfg = _cfg(max_samples=250, seed=7)
    a = ViewPlanner(cfg).plan(c0, path, feats, None)
    b = ViewPlanner(cfg).plan(c0, path, feats, None)
    assert a.samples == b.samples and np.array_equal(a.views_w, b.views_w) and np.array_equal(a.traces, b.traces)
    # where the random draws matter (a feasible search), the seed changes the answer, and only the seed
    feats = _cluster(np.array([1.8, 1.6, 0.0]), 120, 0.3, np.random.default_rng(2))
    obj, c0 = np.array([2.0, 0.0, 0.0]), _dir(0.0, -0.6)
    cfg7, cfg8 = (_cfg(w_t=10.0, trace_min=1.0e5, max_samples=4000, seed=s) for s in (7, 8))
    a, b = ViewPlanner(cfg7).plan(c0, path, feats, obj), ViewPlanner(cfg7).plan(c0, path, feats, obj)
    c = ViewPlanner(cfg8).plan(c0, path, feats, obj)
    assert a.feasible and c.feasible and np.array_equal(a.views_w, b.views_w)
    assert not np.array_equal(a.views_w, c.views_w)


def test_time_budget_bounds_the_call_on_the_injected_clock():
    ticks = iter(np.arange(0.0, 100.0, 1e-3))  # each clock read advances 1 ms
    cfg = load_config([], ["view_planner.time_budget_s=0.005", "view_planner.max_samples=100000"])
    planner = ViewPlanner(cfg, clock=lambda: float(next(ticks)))
    rng = np.random.default_rng(6)
    seq = planner.plan(_dir(0.0, -0.4), _path(), _cluster(np.array([-4.0, 0, 0]), 50, 0.3, rng), None)
    S = cfg.view_planner.samples_per_step
    # about one extension per clock read until the budget, then the greedy completion (N steps)
    assert not seq.feasible and seq.samples <= 6 * S + N * (S + 1) and seq.elapsed_s <= 0.008
    assert seq.timed_out  # (cut short by the budget: the pipeline does not fly it)
    # the same search with time to spare ends on its samples: infeasible, not timed out
    cfg = load_config([], ["view_planner.time_budget_s=10.0", "view_planner.max_samples=60"])
    seq = ViewPlanner(cfg, clock=lambda: 0.0).plan(_dir(0.0, -0.4), _path(), _cluster(np.array([-4.0, 0, 0]), 50,
                                                                                      0.3, rng), None)  # fmt: skip
    assert not seq.feasible and not seq.timed_out


def test_views_stay_in_the_gimbal_reach():
    cfg = _cfg(max_samples=2000)
    planner = ViewPlanner(cfg)
    lo, hi = planner.elevation_range_rad
    assert np.isclose(lo, -cfg.gimbal.joints[0].max_rad) and np.isclose(hi, -cfg.gimbal.joints[0].min_rad)
    rng = np.random.default_rng(8)
    feats = _cluster(np.array([0.0, 0.0, 6.0]), 80, 0.3, rng)  # straight above: unreachable for a down-tilt
    seq = planner.plan(_dir(0.0, 0.3), _path(), feats, None)
    el = np.arcsin(seq.views_w[:, 2])
    assert np.all(el <= hi + 1e-9) and np.all(el >= lo - 1e-9)


@pytest.mark.parametrize("bad", [np.array([np.nan, 0, 0]), np.zeros(3)])
def test_bad_current_view_raises_a_clear_error(bad):
    planner = ViewPlanner(load_config())
    with pytest.raises(ValueError, match="view"):
        planner.plan(bad, _path(), np.zeros((0, 3)), None)
