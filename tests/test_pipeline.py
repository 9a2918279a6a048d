"""The control cycle (runtime.pipeline) and the supervisor: no state, hold, fallbacks, bounds, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, gimbal_rotation, quat_to_euler, quat_to_rot
from slot_companion.perception.frames import Frame, Intrinsics
from slot_companion.planning.result import PlanResult, PlanStatus
from slot_companion.planning.view_planner import ViewSequence
from slot_companion.runtime.pipeline import CycleInputs, Pipeline, VehicleState
from slot_companion.runtime.supervisor import Setpoint, Supervisor

CFG = load_config()
DT = 1.0 / CFG.runtime.control_rate_hz


@pytest.fixture(scope="module")
def pipe():
    p = Pipeline(CFG, planner_clock=lambda: 0.0)
    yield p
    p.reset()


def _state(t=0.0, pos=(0.0, 0.0, 1.5), yaw=0.0, tilt=0.0, **kw):
    return VehicleState(t, np.array(pos, float), np.array(kw.get("vel", (0.0, 0.0, 0.0)), float),
                        euler_to_quat(0.0, 0.0, yaw), np.zeros(3), np.array([tilt]), np.zeros(1))  # fmt: skip


def _check_bounds(sp: Setpoint, cfg=CFG):
    assert sp.source in ("sl_mpc", "pampc", "fallback_shifted", "fallback_hover")
    for a in (sp.q_wb, sp.body_rates_b_rad_s, sp.gimbal_angles_rad, sp.gimbal_rates_rad_s):
        assert np.all(np.isfinite(a))
    assert np.isfinite(sp.thrust_norm) and 0.0 <= sp.thrust_norm <= 1.0
    assert np.isclose(np.linalg.norm(sp.q_wb), 1.0)
    tilt = np.arccos(np.clip(quat_to_rot(sp.q_wb)[2, 2], -1.0, 1.0))
    assert tilt <= cfg.failsafe.max_tilt_rad + 1e-9
    assert np.all(np.abs(sp.body_rates_b_rad_s) <= np.array(cfg.sl_mpc.body_rate_max_rad_s) + 1e-12)
    j = cfg.gimbal.joints
    assert sp.gimbal_angles_rad.shape == (cfg.gimbal.n_g,)
    assert np.all(sp.gimbal_angles_rad >= [x.min_rad for x in j])
    assert np.all(sp.gimbal_angles_rad <= [x.max_rad for x in j])
    assert np.all(np.abs(sp.gimbal_rates_rad_s) <= [x.rate_max_rad_s for x in j])


def test_no_state_gives_no_setpoint(pipe):
    pipe.reset()
    out = pipe.step(CycleInputs(0.0, None, None))
    assert out.setpoint is None and out.status["mode"] == "no_state"
    assert out.status["object"]["seen"] is False


def test_a_hold_begun_at_speed_brakes_smoothly_and_stays_where_it_stopped(pipe):
    """The search's hold, begun at 1.5 m/s (and sinking 0.3 m/s): a reference the whole-body NMPC can follow, from
    the pose and velocity it began with, braking at HOLD_BRAKE_M_S2 to the stopping point, then still; never a
    step back to where it began (which it braked and came back to at full tilt: a CI run's altitude failsafe)."""
    from slot_companion.localization.state_source import NavState
    from slot_companion.runtime.pipeline import HOLD_BRAKE_M_S2

    pipe.reset()
    p0, v0 = np.array([1.0, 2.0, 1.2]), np.array([1.5, 0.0, -0.3])
    nav = NavState(0.0, p0, v0, euler_to_quat(0.0, 0.0, 0.0))
    dt, n = pipe.low_level.dt_s, pipe.low_level.N
    path, vel, _ = pipe._search(0.0, nav, 0.0, "search")
    np.testing.assert_allclose(path[0], p0)
    np.testing.assert_allclose(vel[0], v0)
    t_stop = np.linalg.norm(v0) / HOLD_BRAKE_M_S2
    stop = p0 + 0.5 * v0 * t_stop
    tau = np.arange(n + 1) * dt
    k = int(np.searchsorted(tau, 0.5 * t_stop))
    np.testing.assert_allclose(np.linalg.norm(vel[k]), np.linalg.norm(v0) - HOLD_BRAKE_M_S2 * tau[k], atol=1e-9)
    later, later_vel, _ = pipe._search(t_stop + 0.1, nav, 0.0, "search")  # the hold remembers where it began
    np.testing.assert_allclose(later, np.tile(stop, (n + 1, 1)), atol=1e-12)
    assert np.all(later_vel == 0.0)
    pipe.reset()


def test_state_without_frames_holds_position_and_searches(pipe):
    pipe.reset()
    for k in range(30):
        out = pipe.step(CycleInputs(k * DT, _state(k * DT), None))
        sp = out.setpoint
        _check_bounds(sp)
        assert sp.source == "sl_mpc" and out.status["mode"] == "search"
        assert out.status["low_level_plan"]["status"] == "ok"
    # a hold: nearly level, about hover thrust; the camera tilts down to look for the object on the ground
    assert np.arccos(quat_to_rot(sp.q_wb)[2, 2]) < 0.15
    assert abs(sp.thrust_norm - CFG.vehicle.hover_thrust) < 0.1
    assert sp.gimbal_angles_rad[0] > 0.0 and sp.gimbal_rates_rad_s[0] > 0.0
    assert out.status["supervisor"]["fallback_hover"] == 0


def test_lost_object_look_target_keeps_its_height_and_the_sweep_turns_against_its_motion(pipe):
    """Lost while circling the vehicle counter-clockwise: look at its extrapolation (at the height where it was
    seen, not the predictor's vertical drift), then nearly straight down, then sweep clockwise, to meet it
    instead of chasing it, from half the field of view ahead of the estimate (counter-clockwise of it)."""
    from slot_companion.localization.state_source import NavState
    from slot_companion.runtime.pipeline import LOST_LOOK_S, NADIR_LOOK_S, NADIR_OFFSET_M, SEARCH_SWEEP_RAD_S

    pipe.reset()
    pipe.filter.initialize(np.array([2.0, 0.0, 0.1]))
    pipe.predictor.initialized = True
    pipe.predictor._x = np.array([2.0, 0.0, -0.5, 0.0, 1.0, -0.3])  # at +x, moving +y (CCW about the origin), sinking
    nav = NavState(0.0, np.array([0.0, 0.0, 1.5]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    _, _, target = pipe._search(0.0, nav, 0.0, "lost")
    assert np.allclose(target[0], [2.0, 0.0, 0.1])
    _, _, target = pipe._search(LOST_LOOK_S + 0.5, nav, 0.0, "lost")  # the sweep begins with a look below
    lead = pipe.half_hfov_rad  # the sweep's start, ahead of the estimate (at azimuth 0) in its motion
    assert np.allclose(target[0], [NADIR_OFFSET_M * np.cos(lead), NADIR_OFFSET_M * np.sin(lead), 0.1])
    t = LOST_LOOK_S + NADIR_LOOK_S + 2.0
    _, _, target = pipe._search(t, nav, 0.0, "lost")
    az = np.arctan2(target[0, 1], target[0, 0])
    assert np.isclose(az, lead - SEARCH_SWEEP_RAD_S * 2.0, atol=1e-6), az  # clockwise, from ahead
    assert np.isclose(np.linalg.norm(target[0, :2]), pipe.d_mid_m)
    pipe.predictor._x[3:] = [0.0, -1.0, 0.0]  # clockwise instead: the sweep turns counter-clockwise
    pipe._hold = None
    pipe._search(0.0, nav, 0.0, "lost")
    _, _, target = pipe._search(t, nav, 0.0, "lost")
    assert np.isclose(np.arctan2(target[0, 1], target[0, 0]), SEARCH_SWEEP_RAD_S * 2.0 - lead, atol=1e-6)
    pipe.reset()


def test_the_altitude_floor_holds_on_the_autopilots_height_when_flying_on_vision(pipe, monkeypatch):
    """Flown on vision, the plan's floor (in the vision frame) is raised by how far the vision estimate is above
    the autopilot's own height, never lowered: on the lower of the two, the floor holds."""
    from slot_companion.localization.visual_odometry import VoEstimate

    floors = []
    real = pipe.low_level.solve
    monkeypatch.setattr(pipe.low_level, "solve", lambda *a, **kw: floors.append(kw["z_floor_m"]) or real(*a, **kw))
    monkeypatch.setattr(pipe, "cfg", CFG.model_copy(update={"runtime": CFG.runtime.model_copy(
        update={"state_source": "vision"})}))  # fmt: skip
    pipe.reset()
    for k, vision_z in enumerate((1.2, 0.9)):  # the autopilot at 1.0 m: vision 0.2 m above it, then 0.1 m below
        t = k * DT
        pipe._vo_est = VoEstimate(t, np.array([0.0, 0.0, vision_z]), np.eye(3), np.zeros(3), np.eye(6) * 1e-4, None,
                                  100, 100, False, 0, 0, 100, np.zeros((0, 3)), inertial=True)  # fmt: skip
        out = pipe.step(CycleInputs(t, _state(t, (0.0, 0.0, 1.0)), None))
        assert out.status["nav"]["source"] == "vision" and out.status["nav"]["valid"]
    assert np.allclose(floors, [CFG.sl_mpc.z_floor_m + 0.2, CFG.sl_mpc.z_floor_m]), floors
    pipe._vo_est = None
    pipe.reset()


def test_views_beyond_the_view_plans_end_look_at_the_object(pipe):
    """A view plan (N+1 views, SL-MPC's dt apart, requested at t0) shifted to t: its views while it lasts, the
    object's direction at the stages beyond its end, never its last view held."""
    pipe.reset()
    N, dt = pipe.low_level.N, pipe.low_level.dt_s
    path = np.tile([0.0, 0.0, 1.5], (N + 1, 1))
    obj = np.tile([1.5, 0.0, 0.1], (N + 1, 1))
    to_obj = (obj[0] - path[0]) / np.linalg.norm(obj[0] - path[0])
    planned = np.tile([0.0, 1.0, 0.0], (N + 1, 1))  # looking +y, away from the object
    pipe._views = (0.0, planned)
    views = pipe._planned_views(0.4, np.array([1.0, 0.0, 0.0]), path, obj, {})
    k = int(round(N - 0.4 / dt))  # the plan covers stages 0..k
    assert np.allclose(views[: k + 1], [0.0, 1.0, 0.0]) and np.allclose(views[k + 1:], to_obj), views
    views = pipe._planned_views(1.5, np.array([1.0, 0.0, 0.0]), path, obj, {})  # older than its horizon
    assert np.allclose(views, to_obj)
    pipe.reset()


def test_an_infeasible_view_plan_is_not_flown_the_camera_looks_at_the_object(pipe, monkeypatch):
    """A view plan cut short by its time budget without meeting (15) (on a slow machine every plan was: the
    camera followed its greedy completion away from an object orbited at ~100 deg/s) is dropped: the views look
    at the object from each cycle's path. A feasible plan is flown, and so is one that searched all its samples
    without a branch meeting (15) (few features: its views are the most informative found)."""
    pipe.reset()
    N = pipe.low_level.N
    path = np.tile([0.0, 0.0, 1.5], (N + 1, 1))
    obj = np.tile([1.5, 0.0, 0.1], (N + 1, 1))
    to_obj = (obj[0] - path[0]) / np.linalg.norm(obj[0] - path[0])
    away = np.tile([0.0, 1.0, 0.0], (N, 1))  # looking +y, away from the object
    for feasible, timed_out in ((False, True), (True, False), (False, False)):
        seq = ViewSequence(away, np.ones(N), feasible, 80, 10, 0.005, timed_out)
        monkeypatch.setattr(pipe.view_planner, "plan", lambda *a, seq=seq: seq)
        pipe._view_asked_t = None
        pipe._planned_views(0.0, np.array([1.0, 0.0, 0.0]), path, obj, {})  # asks for a plan
        assert pipe.plan_views() and pipe._view_info["feasible"] is feasible
        views = pipe._planned_views(0.0, np.array([1.0, 0.0, 0.0]), path, obj, {})
        expected = to_obj if timed_out else [0.0, 1.0, 0.0]
        assert np.allclose(views[1:], expected), (feasible, views)
    pipe.reset()


def _failed_like(res: PlanResult, nan: bool) -> PlanResult:
    if nan:  # "usable" but with a NaN setpoint: must not pass
        extras = dict(res.extras, q_wb_sp=np.full(4, np.nan))
        return dataclasses.replace(res, extras=extras)
    return PlanResult(PlanStatus.FAILED, res.u0, res.x_pred, res.u_pred, 0.0, 0, "injected failure")


@pytest.mark.parametrize("nan", [False, True], ids=["FAILED", "NaN setpoint"])
def test_solver_failure_falls_back_to_shifted_plan_then_hover(pipe, monkeypatch, nan):
    pipe.reset()
    for k in range(5):  # a few good cycles: there is a plan to shift
        pipe.step(CycleInputs(k * DT, _state(k * DT), None))
    real = pipe.low_level.solve
    monkeypatch.setattr(pipe.low_level, "solve", lambda *a, **kw: _failed_like(real(*a, **kw), nan))
    max_fail = CFG.failsafe.max_consecutive_solver_failures
    sources = []
    for k in range(5, 5 + max_fail + 3):
        out = pipe.step(CycleInputs(k * DT, _state(k * DT), None))
        _check_bounds(out.setpoint)
        sources.append(out.setpoint.source)
    assert sources[:max_fail] == ["fallback_shifted"] * max_fail
    assert sources[max_fail:] == ["fallback_hover"] * 3
    sup = out.status["supervisor"]
    assert sup["fallback_shifted"] == max_fail and sup["fallback_hover"] == 3
    assert sup["consecutive_failures"] == max_fail + 3 and sup["last_reason"]
    # the hover fallback: level, hover thrust, heading kept
    sp = out.setpoint
    assert np.isclose(quat_to_rot(sp.q_wb)[2, 2], 1.0) and sp.thrust_norm == CFG.vehicle.hover_thrust
    monkeypatch.setattr(pipe.low_level, "solve", real)
    t = (5 + max_fail + 3) * DT
    out = pipe.step(CycleInputs(t, _state(t), None))
    assert out.setpoint.source == "sl_mpc" and out.status["supervisor"]["consecutive_failures"] == 0


def _frame_of_object(t_s: float, pos, tilt: float, yaw: float = 0.0) -> Frame:
    from sitl.scenario import load_scenario

    cam = load_scenario("station").make_camera(np.random.default_rng(0))
    R_w_c = quat_to_rot(euler_to_quat(0.0, 0.0, yaw)) @ gimbal_rotation([tilt], ["tilt"])
    rgb, depth = cam.render(np.asarray(pos, float), R_w_c, t_s)
    return Frame(t_s, Intrinsics.from_config(CFG.camera), rgb, depth)


def test_a_frame_with_the_object_starts_tracking_and_ot_mpc_failure_shifts_the_path(pipe, monkeypatch):
    pipe.reset()
    pos, tilt = (-1.6, 0.0, 1.5), float(np.arctan2(1.4, 1.6))  # station: object at the origin, centre 0.1 m up
    out = pipe.step(CycleInputs(0.0, _state(0.0, pos, tilt=tilt), _frame_of_object(0.0, pos, tilt)))
    fr = out.status["frame"]
    assert fr["detected"] and fr["fused"] and out.status["mode"] == "track"
    obj = out.status["object"]
    assert np.linalg.norm(np.array(obj["p_w_m"]) - [0.0, 0.0, 0.1]) < 0.05
    assert obj["tr_p_m2"] < 3.0 * CFG.object_estimator.initial_var_m2
    assert out.status["ot_mpc"]["status"] == "ok" and out.status["view_planner"] == {}  # no views planned yet ...
    assert out.status["vo"] is not None and out.status["frame"]["t_s"] == 0.0
    _check_bounds(out.setpoint)
    assert pipe.view_request_pending and pipe.plan_views() and not pipe.view_request_pending  # ... its own slot
    out = pipe.step(CycleInputs(0.5 * DT, _state(0.5 * DT, pos, tilt=tilt), None))
    assert out.status["view_planned"] and out.status["view_planner"]["feasible"] in (True, False)
    assert not pipe.plan_views()  # the next request comes a view-planner period later
    # OT-MPC fails: the previous path shifted, then a position hold; the low level keeps flying
    real = pipe.ot_mpc.solve
    monkeypatch.setattr(pipe.ot_mpc, "solve",
                        lambda *a, **kw: dataclasses.replace(real(*a, **kw), status=PlanStatus.FAILED))  # fmt: skip
    fallbacks = []
    for k in range(1, CFG.failsafe.max_consecutive_solver_failures + 3):
        out = pipe.step(CycleInputs(k * DT, _state(k * DT, pos, tilt=tilt), None))
        fallbacks.append(out.status["ot_mpc"]["fallback"])
        _check_bounds(out.setpoint)
        assert out.setpoint.source == "sl_mpc"
    n = CFG.failsafe.max_consecutive_solver_failures
    assert fallbacks[:n] == ["shifted"] * n and fallbacks[n:] == ["hold"] * 2
    assert out.status["counts"]["ot_failures"] == n + 2


def test_shed_under_overload_ot_mpc_solves_every_nth_cycle_and_flies_its_path_shifted_between(pipe, monkeypatch):
    pipe.reset()
    pos, tilt = (-1.6, 0.0, 1.5), float(np.arctan2(1.4, 1.6))
    pipe.step(CycleInputs(0.0, _state(0.0, pos, tilt=tilt), _frame_of_object(0.0, pos, tilt)))
    solves = []
    real = pipe.ot_mpc.solve
    monkeypatch.setattr(pipe.ot_mpc, "solve", lambda *a, **kw: solves.append(a[2]) or real(*a, **kw))
    pipe.set_ot_mpc_every(3)
    try:
        statuses = []
        for k in range(1, 8):
            out = pipe.step(CycleInputs(k * DT, _state(k * DT, pos, tilt=tilt), None))
            statuses.append(out.status["ot_mpc"]["status"])
            _check_bounds(out.setpoint)
            assert out.setpoint.source == "sl_mpc"
        assert statuses == ["shed", "shed", "ok", "shed", "shed", "ok", "shed"], statuses
        assert solves == pytest.approx([3 * DT, 6 * DT])
        assert out.status["ot_mpc"]["age_s"] == pytest.approx(DT)  # the last path, shifted by its age
        # a path older than one OT-MPC stage is never flown shifted: a late cycle solves
        t_late = 7 * DT + CFG.ot_mpc.dt_s
        assert pipe.step(CycleInputs(t_late, _state(t_late, pos, tilt=tilt), None)).status["ot_mpc"]["status"] == "ok"
    finally:
        pipe.set_ot_mpc_every(1)
    out = pipe.step(CycleInputs(t_late + DT, _state(t_late + DT, pos, tilt=tilt), None))
    assert out.status["ot_mpc"]["status"] == "ok"  # every cycle again


def test_frame_without_depth_and_corrupt_values_are_handled(pipe):
    pipe.reset()
    f = _frame_of_object(0.0, (-1.6, 0.0, 1.5), 0.7)
    out = pipe.step(CycleInputs(0.0, _state(), Frame(0.0, f.intrinsics, f.rgb, None)))
    assert out.status["frame"]["detected"] is False and out.status["vo"] is None
    _check_bounds(out.setpoint)
    out = pipe.step(CycleInputs(float("nan"), _state(), None))  # a NaN clock: hover at the last heading
    assert out.status["mode"] == "invalid_time" and out.setpoint.source == "fallback_hover"
    out = pipe.step(CycleInputs(0.0, _state(), None))  # time going backwards is counted, not fatal
    out = pipe.step(CycleInputs(-1.0, _state(), None))
    assert out.status["counts"]["clock_backwards"] == 1
    _check_bounds(out.setpoint)


finite = st.floats(-50, 50, allow_nan=False)
weird = st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.floats(-1e6, 1e6))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pos=st.tuples(weird, weird, st.one_of(st.floats(0.2, 5.0), weird)),
    vel=st.tuples(weird, weird, weird),
    q=st.tuples(weird, weird, weird, weird),
    omega=st.tuples(weird, weird, weird),
    gimbal=st.tuples(weird, weird),
)
def test_setpoints_always_finite_and_in_bounds_for_weird_states(pipe, pos, vel, q, omega, gimbal):
    t = pipe._t_prev + DT if pipe._t_prev is not None else 0.0
    state = VehicleState(t, np.array(pos), np.array(vel), np.array(q), np.array(omega), np.array(gimbal[:1]),
                         np.array(gimbal[1:]))  # fmt: skip
    out = pipe.step(CycleInputs(t, state, None))
    good = all(np.all(np.isfinite(a)) for a in (pos, vel, q, omega, gimbal)) and 0.5 < np.linalg.norm(q) < 1.5
    if not good:
        assert out.status["mode"] == "invalid_state"
    if out.setpoint is None:
        assert pipe._last_good is None  # only before the first good state
    else:
        _check_bounds(out.setpoint)


def test_supervisor_sanitizes_every_field():
    sup = Supervisor(CFG)
    j = CFG.gimbal.joints[0]
    big_tilt = euler_to_quat(1.2, -0.3, 0.7)
    sp = sup.sanitize(Setpoint(0.0, 3.0 * big_tilt, np.array([9.0, -9.0, 9.0]), 1.7, np.array([j.max_rad + 1]),
                               np.array([-50.0]), "sl_mpc"))  # fmt: skip
    _check_bounds(sp)
    assert sup.counts.tilt_clipped == 1 and np.isclose(quat_to_euler(sp.q_wb)[2], quat_to_euler(big_tilt)[2], atol=0.3)
    assert sp.thrust_norm == 1.0 and sp.gimbal_angles_rad[0] == j.max_rad
    assert sp.gimbal_rates_rad_s[0] == -j.rate_max_rad_s
    upside_down = sup.sanitize(Setpoint(0.0, np.array([0.0, 1.0, 0.0, 0.0]), np.zeros(3), 0.5, np.zeros(1),
                                        np.zeros(1), "sl_mpc"), 0.4)  # fmt: skip
    _check_bounds(upside_down)
    for bad in (Setpoint(0.0, np.full(4, np.nan), np.zeros(3), 0.5, np.zeros(1), np.zeros(1), "sl_mpc"),
                Setpoint(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3), float("nan"), np.zeros(1), np.zeros(1), "pampc"),
                Setpoint(0.0, np.array([1.0, 0, 0, 0]), np.zeros(2), 0.5, np.zeros(1), np.zeros(1), "pampc"),
                Setpoint(0.0, np.zeros(4), np.zeros(3), 0.5, np.zeros(1), np.zeros(1), "pampc")):  # fmt: skip
        sp = sup.sanitize(bad, yaw_rad=0.5, gimbal_rad=np.array([0.3]))
        _check_bounds(sp)
        assert sp.source == "fallback_hover" and np.isclose(quat_to_euler(sp.q_wb)[2], 0.5)
        assert sp.gimbal_angles_rad[0] == 0.3
    assert sup.counts.rejected == 4
    # a failed plan with no previous plan goes straight to hover
    fail = PlanResult(PlanStatus.FAILED, np.zeros(5), np.zeros((11, 15)), np.zeros((10, 5)), 0.0, 0, "x")
    assert sup.from_plan(0.0, fail, "sl_mpc", 0.1, 0.0, np.zeros(1)).source == "fallback_hover"


def test_vision_state_lost_holds_on_the_autopilot_state_and_hovers_without_any():
    cfg = load_config([], ["runtime.state_source=vision"])
    p = Pipeline(cfg, planner_clock=lambda: 0.0)
    out = p.step(CycleInputs(0.0, _state(0.0), None))  # no VO estimate yet: vision invalid, autopilot fresh
    assert out.status["mode"] == "nav_invalid" and out.status["nav"]["fallback"] == "autopilot_hold"
    assert out.setpoint.source == "sl_mpc" and "ot_mpc" not in out.status
    _check_bounds(out.setpoint, cfg)
    stale = cfg.failsafe.state_timeout_s + 0.1  # the autopilot's state is old too: nothing to fly on
    out = p.step(CycleInputs(stale, _state(0.0), None))
    assert out.status["mode"] == "nav_invalid" and out.setpoint.source == "fallback_hover"
    _check_bounds(out.setpoint, cfg)


def test_ot_mpc_is_given_the_direction_of_the_feature_map_from_the_object(pipe, monkeypatch):
    pipe.reset()
    pos, tilt = (-1.6, 0.0, 1.5), float(np.arctan2(1.4, 1.6))
    pipe.step(CycleInputs(0.0, _state(0.0, pos, tilt=tilt), _frame_of_object(0.0, pos, tilt)))
    pipe._features_w_m = np.column_stack([np.linspace(-5, 5, 50), np.full(50, 5.0), np.ones(50)])  # a north wall
    seen = []
    real = pipe.ot_mpc.solve
    monkeypatch.setattr(pipe.ot_mpc, "solve", lambda x0, pt, t, u_f=None: seen.append(u_f) or real(x0, pt, t, u_f))
    out = pipe.step(CycleInputs(DT, _state(DT, pos, tilt=tilt), None))
    assert out.status["ot_mpc"]["status"] == "ok" and len(seen) == 1
    assert seen[0] is not None and seen[0][1] > 0.7 and abs(seen[0][0]) < 0.2
