"""OT-MPC (11): build, one solve, result fields, failures reported (not raised), naive path, warm start."""

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.estimation.measurement import fim_world
from slot_companion.planning.ot_mpc import OtMpc, unvech, vech
from slot_companion.planning.result import PlanStatus


@pytest.fixture(scope="module")
def mpc():
    return OtMpc(load_config())


def _state(p_b=(-0.7, 0.0, 1.5), v_b=(0.0, 0.0, 0.0), p_t=(0.0, 0.0, 0.0)):
    S = 0.2 * fim_world(np.array(p_b), np.array(p_t), 0.04, 4e-4) + np.eye(3)
    return np.concatenate([p_b, v_b, vech(S)])


def _static(mpc, p_t=(0.0, 0.0, 0.0)):
    return np.tile(p_t, (mpc.n + 1, 1))


def test_vech_round_trip_follows_eq_9():
    S = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [3.0, 5.0, 6.0]])
    np.testing.assert_array_equal(vech(S), [1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(unvech(vech(S)), S)


def test_one_solve_gives_a_complete_finite_result(mpc):
    cfg = load_config().ot_mpc
    res = mpc.solve(_state(), _static(mpc), 0.0)
    assert res.status is PlanStatus.OK and res.usable and res.iterations == 1
    N = cfg.horizon_steps
    assert res.u0.shape == (3,) and res.x_pred.shape == (N + 1, 12) and res.u_pred.shape == (N, 3)
    assert res.extras["path_w_m"].shape == (N + 1, 3)
    np.testing.assert_allclose(res.extras["path_w_m"][0], [-0.7, 0.0, 1.5], atol=1e-9)
    assert np.all(np.isfinite(res.x_pred)) and np.all(np.abs(res.u0) <= np.array(cfg.u_max_m_s2) + 1e-9)
    assert np.all(np.abs(res.x_pred[1:, 3:6]) <= np.array(cfg.v_max_m_s) + 1e-6)
    assert np.all(res.x_pred[1:, 2] >= cfg.z_min_m - 1e-6) and np.all(res.x_pred[1:, 2] <= cfg.z_max_m + 1e-6)
    # information grows along the plan (measurements keep coming), and tr P is reported
    tr_p = res.extras["tr_p_pred_m2"]
    assert tr_p[-1] < tr_p[0] and res.solve_time_s > 0
    # the plan keeps the band, up to the linearisation of one RTI step
    d = res.extras["distance_m"][1:]
    assert np.all(d > cfg.d_min_m - 0.05) and np.all(d < cfg.d_max_m + 0.05)


@pytest.mark.parametrize(
    "x0,pt,why",
    [
        ("nan_state", None, "non-finite"),
        (None, "nan_object", "non-finite"),
        ("indefinite_S", None, "positive definite"),
        ("short", None, "shape"),
    ],
)
def test_bad_input_gives_failed_not_an_exception(mpc, x0, pt, why):
    state, obj = _state(), _static(mpc)
    if x0 == "nan_state":
        state[0] = np.nan
    elif x0 == "indefinite_S":
        state[6:] = vech(-np.eye(3))
    elif x0 == "short":
        state = state[:5]
    if pt == "nan_object":
        obj[3, 1] = np.inf
    res = mpc.solve(state, obj, 0.0)
    assert res.status is PlanStatus.FAILED and not res.usable
    assert why in res.message
    assert np.all(np.isnan(res.u0))  # never a silent control


def test_non_finite_time_gives_failed_not_an_index_error(mpc):
    """A NaN clock once made the warm-start shift index the previous plan at INT_MIN (IndexError)."""
    state, obj = _state(), _static(mpc)
    assert mpc.solve(state, obj, 0.0).usable  # a warm start exists, so the shift is computed
    res = mpc.solve(state, obj, float("nan"))
    assert res.status is PlanStatus.FAILED and "non-finite time" in res.message
    assert np.all(np.isnan(res.u0))  # never a silent control
    assert mpc.solve(state, obj, 0.01).usable  # and it recovers on the next good input


def test_infeasible_start_is_reported_not_raised():
    """Far too fast towards the object and the altitude floor: the state bounds cannot all hold."""
    mpc = OtMpc(load_config())
    res = mpc.solve(_state(p_b=(-1.0, 0.0, 0.81), v_b=(30.0, 0.0, -30.0)), _static(mpc), 0.0)
    assert res.status is PlanStatus.FAILED and not res.usable
    assert "infeasible" in res.message and np.all(np.isnan(res.u0))
    # the planner recovers on the next, feasible state
    assert mpc.solve(_state(), _static(mpc), 0.01).status is PlanStatus.OK


def test_naive_chasing_is_the_same_problem_with_w_p_zero():
    naive = OtMpc(load_config(overrides=["ot_mpc.w_p=0"]))
    res = naive.solve(_state(), _static(naive), 0.0)
    assert res.status is PlanStatus.OK
    # at rest inside the band (d = 1.66 m) with no information term there is nothing to gain by moving
    np.testing.assert_allclose(res.u0, 0.0, atol=1e-3)
    assert np.max(np.abs(res.extras["path_w_m"] - [-0.7, 0.0, 1.5])) < 1e-3
    # outside the band the naive chaser still closes in
    far = naive.solve(_state(p_b=(-3.0, 0.0, 1.5)), _static(naive), 0.0)
    assert far.status is PlanStatus.OK and far.u0[0] > 0.5


def test_warm_start_is_the_previous_plan_shifted_in_time():
    mpc = OtMpc(load_config())
    x0, pt = _state(), _static(mpc)
    first = mpc.solve(x0, pt, 0.0)
    w_shift = mpc._initial_guess(x0 / mpc._scale, pt, mpc.dt_s)  # one full stage later
    np.testing.assert_allclose(w_shift[mpc._idx_u[:-1]], first.u_pred[1:], atol=1e-12)
    np.testing.assert_allclose(w_shift[mpc._idx_u[-1]], first.u_pred[-1], atol=1e-12)
    w_half = mpc._initial_guess(x0 / mpc._scale, pt, 0.5 * mpc.dt_s)
    np.testing.assert_allclose(w_half[mpc._idx_u[0]], 0.5 * (first.u_pred[0] + first.u_pred[1]), atol=1e-12)
    # the converged solution (converge mode) is a fixed point of the RTI step (same problem, same Hessian model)
    conv = OtMpc(load_config(overrides=["ot_mpc.mode=converge"]))
    ref = conv.solve(x0, pt, 0.0)
    assert ref.status is PlanStatus.OK and ref.iterations > 1
    mpc._warm, mpc._t_prev = conv._warm, 0.0
    res = mpc.solve(x0, pt, 0.0)  # no time elapsed: no shift
    np.testing.assert_allclose(res.u_pred, ref.u_pred, atol=2e-3)
    mpc.reset()
    assert mpc._warm is None


def test_the_damped_rti_step_does_not_flip_the_chase_from_side_to_side():
    """The chase's start in every lockstep scenario: at rest 2.2 m from the object straight ahead (beyond the
    band), the SITL's sensor model, the same state each 10 ms cycle. With full RTI steps (step_damping 0) the
    plan's stage-5 lateral position flipped between +0.255 and -0.255 m every cycle (measured; the roll setpoints
    followed at +-20 deg); damped, it stays within 0.01 m of straight ahead (measured 0.001-0.003 m) and never
    reverses by more than 0.05 m."""
    from slot_companion.config import sitl_config_files

    def lateral(overrides):
        mpc = OtMpc(load_config(sitl_config_files(), overrides))
        p_t = (2.0, -0.001, 0.09)
        x0, pt = _state(p_b=(0.4, 0.0, 1.5), p_t=p_t), _static(mpc, p_t)
        ys = []
        for k in range(40):
            res = mpc.solve(x0, pt, 0.01 * k)
            assert res.status is PlanStatus.OK, res.message
            ys.append(res.extras["path_w_m"][5, 1])
        d = np.diff(ys)
        return np.array(ys), int(np.sum((d[1:] * d[:-1] < 0) & (np.abs(d[1:]) > 0.05)))

    ys, flips = lateral([])
    assert flips == 0 and np.max(np.abs(ys)) < 0.01
    ys, flips = lateral(["ot_mpc.step_damping=0"])  # the full step: what the damping is for
    assert flips > 30 and np.max(np.abs(ys)) > 0.2


def test_codegen_falls_back_to_the_uncompiled_solver_without_a_compiler(monkeypatch):
    import slot_companion.planning.codegen as codegen

    monkeypatch.setattr(codegen.shutil, "which", lambda name: None)
    mpc = OtMpc(load_config(overrides=["ot_mpc.codegen=true"]))
    assert not mpc.codegen_used and "no C compiler" in mpc.codegen_message
    assert mpc.solve(_state(), _static(mpc), 0.0).status is PlanStatus.OK


def test_codegen_falls_back_when_compilation_fails(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    monkeypatch.setenv("SLOT_COMPANION_CACHE", str(tmp_path))
    mpc = OtMpc(load_config(overrides=["ot_mpc.codegen=true"]))
    assert not mpc.codegen_used and "code generation failed" in mpc.codegen_message
    assert not list(tmp_path.glob("*.so"))  # nothing half-written left in the cache
    assert mpc.solve(_state(), _static(mpc), 0.0).status is PlanStatus.OK


def test_codegen_skips_a_function_too_large_to_compile_quickly(monkeypatch, tmp_path):
    import slot_companion.planning.codegen as codegen

    monkeypatch.setattr(codegen, "MAX_INSTRUCTIONS", 1000)
    monkeypatch.setenv("SLOT_COMPANION_CACHE", str(tmp_path))
    mpc = OtMpc(load_config(overrides=["ot_mpc.codegen=true"]))
    assert not mpc.codegen_used and "too large to compile" in mpc.codegen_message
    assert not list(tmp_path.iterdir())  # nothing compiled
    assert mpc.solve(_state(), _static(mpc), 0.0).status is PlanStatus.OK


def test_the_weights_and_the_sensor_model_are_parameters_not_built_into_the_compiled_function():
    """One compiled linearisation serves naive chasing (w_p = 0), other weights and another sensor model."""
    base = OtMpc(load_config(overrides=["ot_mpc.codegen=false"]))._lin.serialize()
    for change in ("ot_mpc.w_p=0", "ot_mpc.w_v=[1,2,3]", "ot_mpc.w_u=[0.2,0.2,0.3]", "ot_mpc.slack_weight=10",
                   "ot_mpc.w_features=0.5", "sensor_model.e_beta=0.001", "object_estimator.process_noise_m2_s=0.02",
                   "ot_mpc.d_min_m=1.2"):  # fmt: skip
        assert OtMpc(load_config(overrides=["ot_mpc.codegen=false", change]))._lin.serialize() == base, change


def test_compiled_and_uncompiled_plans_agree(mpc):
    """The default (compiled where a C compiler is found) plans what the CasADi function itself plans."""
    ref = OtMpc(load_config(overrides=["ot_mpc.codegen=false"]))
    assert mpc.codegen_used == (mpc.codegen_message.startswith("compiled")) and not ref.codegen_used
    mpc.reset()
    x0 = _state(v_b=(0.3, -0.2, 0.1))
    for i, p_t in enumerate([(0.0, 0.0, 0.0), (0.1, 0.05, 0.0), (0.2, 0.1, 0.0)]):
        a, b = mpc.solve(x0, _static(mpc, p_t), 0.01 * i), ref.solve(x0, _static(ref, p_t), 0.01 * i)
        assert a.status is b.status is PlanStatus.OK
        np.testing.assert_allclose(a.x_pred, b.x_pred, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(a.u_pred, b.u_pred, atol=1e-7)
    mpc.reset()


def test_below_the_altitude_band_it_still_plans_a_climb():
    """Take-off: the vehicle starts under z_min; the soft band gives a usable climbing plan, not FAILED."""
    mpc = OtMpc(load_config())
    res = mpc.solve(_state(p_b=(-1.4, 0.0, 0.3), v_b=(0.0, 0.0, 0.2)), _static(mpc), 0.0)
    assert res.status is PlanStatus.OK
    assert res.u0[2] > 0.5 and res.x_pred[-1, 2] > res.x_pred[0, 2] + 0.2
    assert res.extras["altitude_slack_max_m"] > 0.0


def test_feature_direction_points_from_the_object_to_the_features_and_says_how_one_sided_they_are():
    from slot_companion.planning.ot_mpc import feature_direction

    rng = np.random.default_rng(0)
    obj = np.array([1.0, 1.0, 0.1])
    wall = np.column_stack([rng.uniform(-6, 6, 200), np.full(200, 5.0), rng.uniform(0, 3, 200)])  # a north wall
    u = feature_direction(wall, obj)
    assert u[1] > 0.7 and abs(u[0]) < 0.3 and np.linalg.norm(u) <= 1.0
    ang = rng.uniform(0, 2 * np.pi, 400)
    floor = np.column_stack([1.0 + 3 * np.cos(ang), 1.0 + 3 * np.sin(ang), np.zeros(400)])  # all around, level
    assert np.linalg.norm(feature_direction(floor, obj)) < 0.1
    assert feature_direction(np.zeros((0, 3)), obj) is None
    assert feature_direction([[1.2, 1.1, 0.2]], obj) is None  # within 0.5 m of the object: no direction


def _fly(mpc, x0, pt, u_f, steps):
    """Closed loop on the plan itself: each cycle starts at the previous plan's first step (dt later)."""
    x = x0
    for k in range(steps):
        res = mpc.solve(x, pt, k * mpc.dt_s, u_f)
        assert res.status is PlanStatus.OK, res.message
        x = res.x_pred[1]
    return x


def test_the_chase_moves_round_to_look_at_the_object_toward_the_features():
    """Features north of a static object, the naive chaser at rest north-north-east of it (looking south, at
    nothing): with the localizability term it moves round to the south side, inside the distance band; without it
    (w_features 0) it stays where it is. One RTI step per 0.1 s stage here (the daemon takes 10), so the damped
    step (``step_damping``) slows it: measured cos 0.89 at 20 s, 0.97 at 25 s, climbing to 1.5 m on the way
    (full steps: 0.99 at 15 s)."""
    u_f = np.array([0.0, 0.8, 0.1])
    x0 = _state(p_b=(0.4, 1.55, 0.8))  # 1.65 m from the object at (0, 0, 0)
    on = OtMpc(load_config(overrides=["ot_mpc.w_p=0"]))
    x = _fly(on, x0, _static(on), u_f, 250)
    e = -x[:3]  # vehicle -> object
    assert e[1] / np.linalg.norm(e[:2]) > 0.9  # looking north: cos of the angle from north > 0.9
    assert 1.45 < np.linalg.norm(x[:3]) < 1.85
    off = OtMpc(load_config(overrides=["ot_mpc.w_p=0", "ot_mpc.w_features=0"]))
    x = _fly(off, x0, _static(off), u_f, 250)
    np.testing.assert_allclose(x[:3], x0[:3], atol=0.05)


def test_a_bad_feature_direction_gives_failed(mpc):
    res = mpc.solve(_state(), _static(mpc), 0.0, np.array([np.nan, 0.0, 0.0]))
    assert res.status is PlanStatus.FAILED and "feature direction" in res.message
    res = mpc.solve(_state(), _static(mpc), 0.0, np.zeros(2))
    assert res.status is PlanStatus.FAILED
