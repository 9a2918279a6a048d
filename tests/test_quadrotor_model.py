"""The CasADi whole-body model (1), (2), (16), (17) against the SITL flight model and the geometry helpers."""

import casadi as ca
import numpy as np
import pytest

from sitl.airframe import load_airframe
from sitl.dynamics import RigidBodyParams, rigid_body_step
from sitl.gimbal import Gimbal
from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, quat_to_rot, view_vector
from slot_companion.planning.quadrotor_model import QuadrotorModel

DT_S = 0.01
STEPS = 100  # 1 s


def _model(n_g: int = 1) -> QuadrotorModel:
    over = [] if n_g == 1 else [
        "gimbal.joints=[{axis: tilt, min_rad: -0.35, max_rad: 1.57, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0},"
        " {axis: pan, min_rad: -1.0, max_rad: 1.0, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0}]"
    ]  # fmt: skip
    cfg = load_config([], over)
    return QuadrotorModel(cfg.vehicle, cfg.gimbal)


def _inputs(t_s: float, model: QuadrotorModel) -> np.ndarray:
    """A manoeuvre: thrust and moments varying in time (held over each 10 ms step)."""
    u = np.zeros(model.nu)
    u[0] = model.mass_kg * model.gravity_m_s2 * (1.05 + 0.1 * np.sin(3.0 * t_s))
    u[1:4] = [0.02 * np.sin(2.0 * t_s), -0.015 * np.cos(1.5 * t_s), 0.01]
    return u


def _fly_both(params: RigidBodyParams, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Both models from x0 for 1 s. Also returns, integrated along our trajectory, the velocity
    (m/s) and body-rate (rad/s) changes that the SITL's drag terms would add to first order."""
    model = _model()
    D, C, J = np.diag(params.drag_n_s_m), np.diag(params.angular_drag_n_m_s_rad), np.diag(params.inertia_diag_kg_m2)
    x_ours, x_sitl = x0.copy(), x0[:13].copy()
    drag_dv, drag_dw = np.zeros(3), np.zeros(3)
    for i in range(STEPS):
        u = _inputs(i * DT_S, model)
        R = quat_to_rot(x_ours[3:7])
        drag_dv += R @ D @ R.T @ x_ours[7:10] / params.mass_kg * DT_S
        drag_dw += np.linalg.solve(J, C @ x_ours[10:13]) * DT_S
        x_ours = model.step(x_ours, u, DT_S)
        x_sitl = rigid_body_step(x_sitl, u[0], u[1:4], DT_S, params)
    return x_ours, x_sitl, drag_dv, drag_dw


def _start_state() -> np.ndarray:
    model = _model()
    x0 = model.hover_state(np.array([1.0, -2.0, 1.5]), yaw_rad=0.4)
    x0[3:7] = euler_to_quat(0.1, -0.05, 0.4)
    x0[7:10] = [2.0, -1.0, 0.3]
    x0[10:13] = [0.2, -0.1, 0.3]
    return x0


def test_airframe_matches_the_companion_vehicle_parameters():
    cfg = load_config()
    af = load_airframe()
    assert af.mass_kg == cfg.vehicle.mass_kg and af.inertia_diag_kg_m2 == cfg.vehicle.inertia_diag_kg_m2
    assert abs(af.hover_thrust - cfg.vehicle.hover_thrust) < 1e-3


def test_model_matches_sitl_rigid_body_without_drag():
    """Same state and inputs, 1 s: eq. (1) in both; relative error <= 1e-3 (in fact ~1e-12)."""
    params = RigidBodyParams.from_airframe(load_airframe(), with_drag=False)
    x_ours, x_sitl, _, _ = _fly_both(params, _start_state())
    rel = np.linalg.norm(x_ours[:13] - x_sitl) / np.linalg.norm(x_sitl)
    assert rel <= 1e-3
    assert np.max(np.abs(x_ours[:13] - x_sitl)) < 1e-9


def test_sitl_drag_is_the_documented_difference():
    """The airframe adds what (1) and our model omit: linear body drag D = (0.15, 0.15, 0.25) N s/m
    and rotational damping C = (2, 2, 3) mN m s/rad. With the full airframe the states after 1 s
    differ far beyond 1e-3 (~0.4 m/s, ~0.1 rad/s in this manoeuvre at ~2 m/s and ~1 rad/s); the
    NMPC's feedback absorbs that. Each gap is the drag's impulse along the trajectory, to first order
    (the drag also slows the motion it acts on, hence the tolerance)."""
    af = load_airframe()
    full = RigidBodyParams.from_airframe(af, with_drag=True)
    x_ours, x_sitl, _, _ = _fly_both(full, _start_state())
    assert np.linalg.norm(x_ours[:13] - x_sitl) / np.linalg.norm(x_sitl) > 1e-2
    linear = RigidBodyParams(af.mass_kg, af.inertia_diag_kg_m2, af.gravity_m_s2, af.drag_n_s_m, (0.0, 0.0, 0.0))
    x_ours, x_sitl, drag_dv, _ = _fly_both(linear, _start_state())
    dv = x_ours[7:10] - x_sitl[7:10]
    assert np.linalg.norm(dv) > 0.1 and np.linalg.norm(dv - drag_dv) < 0.15 * np.linalg.norm(drag_dv)
    assert np.allclose(x_ours[3:7], x_sitl[3:7], atol=1e-9)  # linear drag does not touch the attitude
    # rotational damping, about one principal axis (no gyroscopic coupling): exp(-c / J t) in SITL
    angular = RigidBodyParams(af.mass_kg, af.inertia_diag_kg_m2, af.gravity_m_s2, (0.0, 0.0, 0.0),
                              af.angular_drag_n_m_s_rad)  # fmt: skip
    model = _model()
    x_ours = model.hover_state(np.zeros(3))
    x_ours[10] = 1.0
    x_sitl = x_ours[:13].copy()
    for _ in range(STEPS):
        x_ours = model.step(x_ours, model.hover_input(), DT_S)
        x_sitl = rigid_body_step(x_sitl, model.hover_input()[0], np.zeros(3), DT_S, angular)
    assert np.isclose(x_ours[10], 1.0)
    decay = np.exp(-af.angular_drag_n_m_s_rad[0] / af.inertia_diag_kg_m2[0] * STEPS * DT_S)
    assert np.isclose(x_sitl[10], decay, rtol=1e-6) and decay < 0.9


def test_quaternion_stays_unit_and_hover_is_an_equilibrium():
    model = _model()
    x = model.hover_state(np.array([0.0, 0.0, 2.0]), yaw_rad=1.0, gimbal_rad=np.array([0.4]))
    for _ in range(50):
        x = model.step(x, model.hover_input(), 0.1)
    assert abs(np.linalg.norm(x[3:7]) - 1.0) < 1e-12
    assert np.allclose(x[:3], [0.0, 0.0, 2.0], atol=1e-9)
    assert np.allclose(x[7:13], 0.0, atol=1e-9) and np.isclose(x[13], 0.4)


@pytest.mark.parametrize("n_g", [1, 2])
def test_view_vector_and_euler_match_geometry(n_g):
    model = _model(n_g)
    rng = np.random.default_rng(3)
    axes = ("tilt", "pan")[:n_g]
    for _ in range(5):
        x = np.zeros(model.nx)
        eul = rng.uniform([-0.5, -0.5, -np.pi], [0.5, 0.5, np.pi])
        x[3:7] = euler_to_quat(*eul)
        theta = rng.uniform(-0.3, 1.0, n_g)
        x[13 : 13 + n_g] = theta
        c_ref = view_vector(quat_to_rot(x[3:7]), theta, axes)
        assert np.allclose(model.view_vector(x), c_ref, atol=1e-12)
        assert np.allclose(np.asarray(model.euler(x)).ravel(), eul, atol=1e-9)


def test_positive_tilt_looks_down():
    model = _model()
    x = model.hover_state(np.zeros(3), 0.0, np.array([0.5]))
    c = model.view_vector(x)
    assert c[2] < 0 and np.isclose(np.arcsin(-c[2]), 0.5)


def test_tilt_margins_are_the_euler_bounds():
    model = _model()
    xs = ca.SX.sym("x", model.nx)
    margins = ca.Function("m", [xs], [model.tilt_margins(xs, 0.6)])
    rng = np.random.default_rng(1)
    for _ in range(200):
        roll, pitch = rng.uniform(-1.0, 1.0, 2)
        x = np.zeros(model.nx)
        x[3:7] = euler_to_quat(roll, pitch, rng.uniform(-3, 3))
        inside = abs(roll) <= 0.6 and abs(pitch) <= 0.6
        assert bool(np.all(np.asarray(margins(x)) <= 0.0)) == inside


def test_gimbal_double_integrator_vs_sitl_servo():
    """The model's gimbal is the double integrator of (16)-(17) (input: joint acceleration); the SITL
    gimbal is a rate-limited second-order servo (omega_n 25 rad/s, zeta 0.9) fed with angle or rate
    targets, as a real gimbal manager is. Fed the model's rate trajectory as rate targets at 100 Hz,
    the servo follows it with the lag of its rate loop, 1 / (2 zeta omega_n) ~ 22 ms, so the angles
    differ by at most ~ rate x lag (< 0.03 rad at the 1 rad/s reached here) and agree at rest."""
    model = _model()
    af = load_airframe()
    gimbal = Gimbal(af.gimbal, [0.0])
    x = model.hover_state(np.zeros(3), 0.0, np.array([0.0]))
    max_err = 0.0
    for i in range(150):
        t = i * DT_S
        u = model.hover_input()
        u[4] = 4.0 if t < 0.25 else (-4.0 if t < 0.5 else 0.0)  # rad/s^2: up to 1 rad/s, then stop
        x = model.step(x, u, DT_S)
        gimbal.set_rate_target([x[14]])
        for _ in range(5):
            gimbal.step(DT_S / 5)
        max_err = max(max_err, abs(gimbal.theta_rad[0] - x[13]))
    assert 0.001 < max_err < 0.03
    assert abs(gimbal.theta_rad[0] - x[13]) < 0.03 and abs(x[14]) < 1e-9
