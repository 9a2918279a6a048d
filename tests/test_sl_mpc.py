"""SL-MPC (20): build, solve, bad input, bounds of the outputs, and closed loop on the SITL physics."""

import numpy as np
import pytest

from sitl.airframe import load_airframe
from sitl.vehicle import SimVehicle
from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, quat_to_euler, quat_to_rot
from slot_companion.planning.pampc import Pampc
from slot_companion.planning.result import PlanStatus
from slot_companion.planning.sl_mpc import SlMpc, attitude_from_thrust_axis

TWO_AXIS = (
    "gimbal.joints=[{axis: tilt, min_rad: -0.35, max_rad: 1.57, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0},"
    " {axis: pan, min_rad: -1.0, max_rad: 1.0, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0}]"
)


def _view(az, el):
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@pytest.fixture(scope="module")
def mpc1():
    return SlMpc(load_config())


def _check_outputs(mpc, res):
    cfg = mpc.cfg
    e = res.extras
    b = mpc.ocp.bounds
    assert np.all(np.isfinite(res.u0)) and np.all(np.isfinite(res.x_pred)) and np.all(np.isfinite(res.u_pred))
    lo, hi = mpc.ocp.u_bounds
    assert np.all(res.u0 >= lo - 1e-9) and np.all(res.u0 <= hi + 1e-9)
    assert 0.0 <= e["thrust_sp_normalized"] <= 1.0
    assert np.isclose(np.linalg.norm(e["q_wb_sp"]), 1.0)
    roll, pitch, _ = quat_to_euler(e["q_wb_sp"])
    assert abs(roll) <= cfg.sl_mpc.max_tilt_rad + 1e-9 and abs(pitch) <= cfg.sl_mpc.max_tilt_rad + 1e-9
    assert np.all(np.abs(e["body_rate_sp_flu_rad_s"]) <= b.body_rate_rad_s + 1e-12)
    th = e["gimbal_angle_sp_rad"]
    assert np.all(th >= b.gimbal_angle_rad[0]) and np.all(th <= b.gimbal_angle_rad[1])
    assert np.all(np.abs(e["gimbal_rate_sp_rad_s"]) <= b.gimbal_rate_rad_s + 1e-12)
    assert isinstance(e["setpoint_clipped"], bool)


@pytest.mark.parametrize("over", [[], [TWO_AXIS]], ids=["n_g=1", "n_g=2"])
def test_build_and_one_solve(over):
    cfg = load_config([], over)
    mpc = SlMpc(cfg)
    n_g = cfg.gimbal.n_g
    assert mpc.model.nx == 13 + 2 * n_g and mpc.model.nu == 4 + n_g
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.full(n_g, 0.3))
    res = mpc.solve(0.0, x, np.tile([0.5, 0.2, 1.5], (mpc.N + 1, 1)), np.tile(_view(0.3, -0.5), (mpc.N, 1)))
    assert res.status is PlanStatus.OK and res.iterations == 1
    assert res.x_pred.shape == (mpc.N + 1, mpc.model.nx) and res.u_pred.shape == (mpc.N, mpc.model.nu)
    _check_outputs(mpc, res)
    # the first step moves toward the reference: thrust tilts the vehicle toward +x, +y
    assert res.x_pred[-1, 0] > 0.0 and res.x_pred[-1, 1] > 0.0


@pytest.mark.parametrize("cls", [SlMpc, Pampc], ids=["sl_mpc", "pampc"])
def test_compiled_and_uncompiled_plans_agree(cls):
    """The default (compiled where a C compiler is found) plans what the CasADi function itself plans."""
    mpc, ref = cls(load_config()), cls(load_config(overrides=["sl_mpc.codegen=false"]))
    assert mpc.ocp.codegen_used == mpc.ocp.codegen_message.startswith("compiled") and not ref.ocp.codegen_used
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.full(1, 0.3))
    path, target = np.tile([0.5, 0.2, 1.5], (mpc.N + 1, 1)), (_view(0.3, -0.5) if cls is SlMpc else [2.0, 0.5, 0.1])
    for i in range(3):
        args = (np.tile(target, (mpc.N, 1)),) if cls is SlMpc else (np.asarray(target),)
        a, b = mpc.solve(0.01 * i, x, path, *args), ref.solve(0.01 * i, x, path, *args)
        assert a.status is b.status is PlanStatus.OK
        np.testing.assert_allclose(a.u_pred, b.u_pred, rtol=1e-7, atol=1e-7)


def test_nan_state_and_bad_reference_fail_cleanly(mpc1):
    x = mpc1.model.hover_state(np.zeros(3))
    x[7] = np.nan
    path, views = np.zeros((mpc1.N + 1, 3)), np.tile(_view(0, -0.4), (mpc1.N, 1))
    res = mpc1.solve(0.0, x, path, views)
    assert res.status is PlanStatus.FAILED and "non-finite" in res.message and not res.usable
    assert np.all(np.isfinite(res.u0))  # never NaN, even when FAILED
    res = mpc1.solve(0.0, mpc1.model.hover_state(np.zeros(3)), path, np.zeros((mpc1.N, 3)))
    assert res.status is PlanStatus.FAILED and "view" in res.message
    res = mpc1.solve(0.0, np.zeros(5), path, views)
    assert res.status is PlanStatus.FAILED
    bad_path = path.copy()
    bad_path[3, 1] = np.inf
    assert mpc1.solve(0.0, mpc1.model.hover_state(np.zeros(3)), bad_path, views).status is PlanStatus.FAILED
    # and it recovers on the next good input
    assert mpc1.solve(0.01, mpc1.model.hover_state(np.zeros(3)), path, views).status is PlanStatus.OK


def _start_beyond_the_bounds(mpc, case: str) -> np.ndarray:
    """A hover state 1 m up that the bounded inputs cannot bring inside its bounds by the next stage: ``gimbal``
    at 1.55 rad moving down at 2 rad/s against its 1.57 rad stop; ``yaw_rate`` tilted, yawing at 3.3 rad/s against
    2 rad/s (as the autopilot flew in a CI run)."""
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.0]), 0.0, np.array([1.55 if case == "gimbal" else 0.7]))
    if case == "gimbal":
        x[14] = 2.0
    else:
        x[3:7] = euler_to_quat(-0.32, 0.57, -0.8)
        x[10:13] = [0.3, 0.5, -3.3]
    return x


def test_an_elastic_step_beyond_its_slack_bound_fails_and_drops_the_warm_start():
    """The yaw-rate start below needs an elastic step of slack sum 1.24 (measured): inside the default bound
    (2.5) it is flown; under a bound of 1.0 it is a FAILED plan (the supervisor's fallbacks fly) and the next solve
    starts cold. In `fly` flights on a busy machine successive elastic steps of 3.3-10.8 alternated full and
    minimum thrust; one flew the vehicle to 3.3 m/s and 3.27 m."""
    cfg = load_config([], ["sl_mpc.max_elastic_violation=1.0"])
    mpc = SlMpc(cfg)
    x = _start_beyond_the_bounds(mpc, "yaw_rate")
    path, views = np.tile([0.0, 0.0, 1.0], (mpc.N + 1, 1)), np.tile(_view(-1.5, -0.6), (mpc.N, 1))
    mpc.solve(0.0, mpc.model.hover_state(np.array([0.0, 0.0, 1.0]), 0.0, np.array([0.7])), path, views)
    assert mpc.ocp._U is not None  # warm
    res = mpc.solve(0.01, x, path, views)
    assert res.status is PlanStatus.FAILED and not res.usable and "slack sum 1.24 > 1" in res.message, res.message
    assert mpc.ocp._U is None and np.all(np.isfinite(res.u0))  # cold next time, and never NaN
    assert SlMpc(load_config()).solve(0.0, x, path, views).status is PlanStatus.NOT_CONVERGED  # 1.24 <= 2.5


@pytest.mark.parametrize("case", ["gimbal", "yaw_rate"])
def test_a_start_beyond_the_bounds_is_planned_back_not_failed(mpc1, case):
    """A measured state the bounded inputs cannot bring inside its bounds by the next stage (the gimbal at
    1.55 rad moving down at 2 rad/s against its 1.57 rad stop; a yaw rate of 3.3 rad/s against 2 rad/s, as the
    autopilot flew in a CI run, where SL-MPC failed 10 cycles in a row and the mission ended in the failsafe): the
    QP step is solved again elastic: the plan violates the bound only as long as the bounded inputs must (measured:
    gimbal 0.13, 0.18, 0.13 rad over at stages 1-3, yaw rate 0.85, 0.39 rad/s at stages 1-2), then stays inside."""
    mpc1.reset()
    b = mpc1.ocp.bounds
    x = _start_beyond_the_bounds(mpc1, case)
    path, views = np.tile([0.0, 0.0, 1.0], (mpc1.N + 1, 1)), np.tile(_view(-1.5, -0.6), (mpc1.N, 1))
    res = mpc1.solve(0.0, x, path, views)
    assert res.status is PlanStatus.NOT_CONVERGED and res.usable and "elastic: optimal" in res.message, res.message
    assert res.extras["elastic_violation"] > 0.0
    _check_outputs(mpc1, res)
    if case == "gimbal":
        excess = res.x_pred[:, 13] - b.gimbal_angle_rad[1][0]
    else:
        excess = np.abs(res.x_pred[:, 12]) - b.body_rate_rad_s[2]
    inside = np.flatnonzero(excess[1:] <= 1e-6) + 1
    assert len(inside) and np.all(excess[inside[0]:] <= 1e-6), excess  # back inside, and stays inside
    assert inside[0] <= 4 and np.max(excess[1:]) < (0.2 if case == "gimbal" else 0.9), excess
    # (the L1 penalty trades violations between rows: roll rate 3.04-3.37 rad/s for 0.3 s in the yaw case) and
    # from stage 4 (0.4 s) on every rate and gimbal bound holds again
    assert np.all(np.abs(res.x_pred[4:, 10:13]) <= b.body_rate_rad_s + 1e-6)
    assert np.all(res.x_pred[4:, 13] <= b.gimbal_angle_rad[1][0] + 1e-6)
    assert np.all(np.abs(res.x_pred[4:, 14]) <= b.gimbal_rate_rad_s[0] + 1e-6)


def test_outputs_stay_finite_and_in_bounds_from_hard_states(mpc1):
    """Far references, tilted and spinning starts: outputs are clipped into the bounds and flagged."""
    rng = np.random.default_rng(0)
    clipped = 0
    for _ in range(25):
        mpc1.reset()
        x = mpc1.model.hover_state(np.zeros(3), 0.0, np.array([rng.uniform(-0.3, 1.5)]))
        x[3:7] = euler_to_quat(*rng.uniform([-0.55, -0.55, -3.0], [0.55, 0.55, 3.0]))
        x[7:10] = rng.uniform(-3.0, 3.0, 3)
        x[10:13] = rng.uniform(-2.5, 2.5, 3)
        x[14] = rng.uniform(-1.5, 1.5)
        path = np.tile(rng.uniform(-10.0, 10.0, 3), (mpc1.N + 1, 1))
        views = np.tile(_view(rng.uniform(-3, 3), rng.uniform(-1.5, 0.3)), (mpc1.N, 1))
        res = mpc1.solve(0.0, x, path, views)
        if res.status is PlanStatus.FAILED:
            assert np.all(np.isfinite(res.u0)) and res.message
            continue
        _check_outputs(mpc1, res)
        clipped += res.extras["setpoint_clipped"]
    assert clipped > 0  # some of these needed clipping, and said so


FLOOR_M = load_config().sl_mpc.z_floor_m


def _sink_plan(over, z0_m, vz_m_s):
    """Converged plan from (0, 0, z0) moving at vz, toward a path 0.15 m under the default floor that steps 3 m
    sideways (a fast tilt)."""
    mpc = SlMpc(load_config([], ["sl_mpc.mode=converge", *over]))
    x = mpc.model.hover_state(np.array([0.0, 0.0, z0_m]), 0.0, np.array([0.4]))
    x[9] = vz_m_s
    path = np.tile([3.0, 0.0, FLOOR_M - 0.15], (mpc.N + 1, 1))
    return mpc, mpc.solve(0.0, x, path, np.tile(_view(0.0, -0.5), (mpc.N, 1)))


def test_the_plan_keeps_above_the_altitude_floor_and_from_below_does_not_sink():
    """The path 0.15 m under sl_mpc.z_floor_m (0.75 m), the vehicle 0.15 m above it sinking at 1 m/s: the plan
    keeps z >= z_floor, and from stage 2 on (its bound recovering from x_0's value) the barrier
    v_z >= -a (z - z_floor); measured: lowest 0.07 m above the floor. Without the floor the same plan goes 0.14 m
    under it. From 0.35 m under the floor, sinking at 0.2 m/s, the plan climbs."""
    mpc, res = _sink_plan([], FLOOR_M + 0.15, -1.0)
    s = mpc.cfg.sl_mpc
    z, vz = res.x_pred[:, 2], res.x_pred[:, 9]
    assert res.status is PlanStatus.OK, res.message
    assert np.min(z[1:]) >= s.z_floor_m - 1e-6, z
    assert np.min(vz[2:] + s.floor_rate_1_s * (z[2:] - s.z_floor_m)) >= -1e-6, (z, vz)
    _, free = _sink_plan(["failsafe.min_altitude_m=0.0", "sl_mpc.z_floor_m=0.0"], FLOOR_M + 0.15, -1.0)
    assert free.status is PlanStatus.OK and np.min(free.x_pred[1:, 2]) < s.z_floor_m - 0.1, free.x_pred[:, 2]
    mpc, res = _sink_plan([], FLOOR_M - 0.35, -0.2)
    assert res.status is PlanStatus.OK and np.all(np.diff(res.x_pred[:4, 2]) > 0.0), res.x_pred[:, 2]


def test_converge_mode_converges_and_rti_approaches_it():
    cfg_c = load_config([], ["sl_mpc.mode=converge"])
    conv = SlMpc(cfg_c)
    rti = SlMpc(load_config())
    x = conv.model.hover_state(np.array([0.0, 0.0, 1.5]), 0.2, np.array([0.3]))
    path = np.tile([1.0, 0.0, 1.5], (conv.N + 1, 1))
    views = np.tile(_view(0.5, -0.5), (conv.N, 1))
    rc = conv.solve(0.0, x, path, views)
    assert rc.status is PlanStatus.OK and rc.iterations > 1
    for _ in range(15):  # RTI iterations from the same state: the warm start converges to the same plan
        rr = rti.solve(0.0, x, path, views)
    assert np.allclose(rr.u_pred, rc.u_pred, atol=1e-3 * np.max(np.abs(rc.u_pred)))


def _sim_state(veh):
    return np.concatenate([veh.rigid_body_state, veh.gimbal_angles_rad, veh.gimbal_rates_rad_s])


@pytest.mark.slow
@pytest.mark.parametrize("setpoint", ["attitude", "body_rate"])
def test_closed_loop_on_sitl_physics_follows_a_2m_step_and_holds_the_view(setpoint):
    """SimVehicle (rotor lag, drag, PX4-like attitude loop, gimbal servo) flown by SL-MPC in RTI
    mode at 100 Hz with attitude (type_mask 7) or body-rate (128) + thrust setpoints and gimbal
    angle targets. The reference path steps 2 m at t = 1 s; the planned view needs a 46 deg yaw
    turn and 0.5 rad of tilt."""
    cfg = load_config()
    mpc = SlMpc(cfg)
    veh = SimVehicle(load_airframe(), rng=np.random.default_rng(0), start_pos_w_m=(0.0, 0.0, 1.5), in_air=True,
                     gimbal_angles_rad=[0.3])  # fmt: skip
    view = _view(0.8, -0.5)
    views = np.tile(view, (mpc.N, 1))
    start, goal = np.array([0.0, 0.0, 1.5]), np.array([2.0, 0.0, 1.5])
    dt, t_step = 1.0 / cfg.runtime.control_rate_hz, 1.0
    errs, angles, times = [], [], []
    for i in range(int(6.0 / dt)):
        t = i * dt
        ref = goal if t >= t_step else start
        res = mpc.solve(t, _sim_state(veh), np.tile(ref, (mpc.N + 1, 1)), views)
        assert res.status is PlanStatus.OK
        e = res.extras
        if setpoint == "attitude":
            assert veh.set_attitude_target(e["q_wb_sp"], e["thrust_sp_normalized"])
        else:
            assert veh.set_rate_target(e["body_rate_sp_flu_rad_s"], e["thrust_sp_normalized"])
        veh.set_gimbal_angles(e["gimbal_angle_sp_rad"])
        if i == 0:
            assert veh.set_mode("OFFBOARD").name == "ACCEPTED"
        veh.step(dt)
        times.append(t + dt)
        errs.append(np.linalg.norm(veh.pos_w_m - ref))
        angles.append(np.degrees(np.arccos(np.clip(veh.R_w_c[:, 0] @ view, -1.0, 1.0))))
    times, errs, angles = map(np.asarray, (times, errs, angles))
    assert veh.mode == "OFFBOARD"
    assert np.max(errs[times >= t_step + 3.0]) < 0.1
    assert np.max(angles[times >= 5.0]) < 5.0


def test_attitude_from_thrust_axis_keeps_the_axis_and_the_heading():
    rng = np.random.default_rng(2)
    for _ in range(20):
        z = rng.normal(size=3)
        z[2] = abs(z[2]) + 1.0
        z /= np.linalg.norm(z)
        yaw = rng.uniform(-np.pi, np.pi)
        q, clipped = attitude_from_thrust_axis(z, yaw, 1.2)
        R = quat_to_rot(q)
        x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # heading as PX4 defines it: y_b is normal to x_c
        assert not clipped and np.allclose(R[:, 2], z) and abs(R[:, 1] @ x_c) < 1e-12 and R[:, 0] @ x_c > 0
    q, clipped = attitude_from_thrust_axis(np.array([1.0, 0.0, 0.2]), 0.3, 0.6)
    assert clipped and np.isclose(np.arccos(quat_to_rot(q)[2, 2]), 0.6)


def test_attitude_from_an_inverted_thrust_axis_is_clipped_not_nan():
    """Axis straight down: once a 0/0 (NaN quaternion, ValueError out of solve); now clipped toward the heading."""
    q, clipped = attitude_from_thrust_axis(np.array([0.0, 0.0, -1.0]), 0.3, 0.6)
    R = quat_to_rot(q)
    assert clipped and np.all(np.isfinite(q)) and np.isclose(np.linalg.norm(q), 1.0)
    assert np.isclose(np.arccos(R[2, 2]), 0.6) and np.isclose(quat_to_euler(q)[2], 0.3)


@pytest.mark.slow
def test_view_planner_and_sl_mpc_turn_toward_features_keeping_the_object_in_view():
    """Hover on a fixed path point; the object is ahead, the textured patch to its left. With the view
    planner (10 Hz) feeding SL-MPC (100 Hz) on the SITL physics, the view information grows while
    the object stays inside the visibility cone (14)."""
    from slot_companion.planning.view_planner import ViewPlanner

    cfg = load_config()
    mpc, planner = SlMpc(cfg), ViewPlanner(cfg)
    veh = SimVehicle(load_airframe(), rng=np.random.default_rng(3), start_pos_w_m=(0.0, 0.0, 1.5), in_air=True,
                     gimbal_angles_rad=[0.7])  # fmt: skip
    rng = np.random.default_rng(1)
    obj = np.array([1.5, 0.0, 0.0])
    feats = np.array([1.5, 1.8, 0.0]) + rng.normal(0.0, 0.4, (150, 3)) * [1.0, 1.0, 0.0]
    path = np.tile([0.0, 0.0, 1.5], (mpc.N + 1, 1))
    dt = 1.0 / cfg.runtime.control_rate_hz
    every = int(round(cfg.runtime.control_rate_hz / cfg.runtime.view_planner_rate_hz))
    tr0 = planner.info.trace(veh.R_w_c[:, 0], veh.pos_w_m, feats, obj)[0]
    off_axis = []
    for i in range(int(4.0 / dt)):
        if i % every == 0:
            views = planner.plan(veh.R_w_c[:, 0], path[1:], feats, obj).views_w
        res = mpc.solve(i * dt, _sim_state(veh), path, views)
        assert res.status is PlanStatus.OK
        veh.set_attitude_target(res.extras["q_wb_sp"], res.extras["thrust_sp_normalized"])
        veh.set_gimbal_angles(res.extras["gimbal_angle_sp_rad"])
        if i == 0:
            assert veh.set_mode("OFFBOARD").name == "ACCEPTED"
        veh.step(dt)
        rel = obj - veh.pos_w_m
        off_axis.append(np.arccos(veh.R_w_c[:, 0] @ rel / np.linalg.norm(rel)))
    tr1 = planner.info.trace(veh.R_w_c[:, 0], veh.pos_w_m, feats, obj)[0]
    assert tr1 > 1.5 * tr0 and tr1 > cfg.view_planner.trace_min
    assert max(off_axis) < cfg.camera.fov_rad


def test_warm_start_shift_longer_than_two_steps_holds_the_last_input():
    """A late solve (control ticks skipped under load) shifts the plan past its end without an error."""
    cfg = load_config()
    mpc = SlMpc(cfg)
    mpc.ocp._U = np.arange(mpc.N, dtype=float)[:, None] * np.ones((1, mpc.model.nu))
    for elapsed_s in (0.0, 0.25, 0.55, mpc.N * mpc.dt_s - 1e-6):
        U, warm = mpc.ocp._input_guess(elapsed_s)
        assert warm and U.shape == (mpc.N, mpc.model.nu) and np.all(np.isfinite(U))
        shift = elapsed_s / mpc.dt_s
        np.testing.assert_allclose(U[:, 0], np.minimum(np.arange(mpc.N) + shift, mpc.N - 1), atol=1e-9)


def test_views_for_k_1_to_n_on_a_longer_ot_mpc_horizon_are_aligned_with_the_path():
    """OT-MPC's N (15) differs from SL-MPC's (10): views c_1..c_15 from the view planner must still be read
    as k = 1..15 (their first row repeated for k = 0), not as k = 0..14 (once they were shifted one stage)."""
    cfg = load_config([], ["ot_mpc.horizon_steps=15"])
    mpc = SlMpc(cfg)
    n_ot = cfg.ot_mpc.horizon_steps
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.array([0.3]))
    path = np.column_stack([np.linspace(0.0, 1.5, n_ot + 1), np.zeros(n_ot + 1), np.full(n_ot + 1, 1.5)])
    views = np.array([_view(0.1 * k, -0.5) for k in range(n_ot + 1)])  # c_0..c_15
    res_short = mpc.solve(0.0, x, path, views[1:])  # c_1..c_15
    mpc.reset()
    res_full = mpc.solve(0.0, x, path, np.vstack([views[1:2], views[1:]]))
    assert res_short.status is PlanStatus.OK and res_full.status is PlanStatus.OK
    np.testing.assert_allclose(res_short.u_pred, res_full.u_pred, atol=1e-12)
