"""SITL flight model: airframe file, rigid body (1), rotors with motor lag, ground contact, gimbal (2), IMU."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.airframe import AirframeError, GimbalJointSpec, airframe_from_dict, load_airframe
from sitl.dynamics import QuadrotorDynamics, RigidBodyParams, rigid_body_step
from sitl.gimbal import Gimbal, camera_rotation_body
from sitl.imu import Imu
from sitl.rotations import euler_zyx, matrix_to_quat, quat_to_rot

AF = load_airframe()


def _hover_omega(af=AF):
    return math.sqrt(af.weight_n / af.n_rotors / af.kf_n_s2_rad2)


def test_airframe_matches_companion_vehicle_config():
    from slot_companion.config import load_config

    v = load_config().vehicle
    assert AF.mass_kg == v.mass_kg
    assert AF.inertia_diag_kg_m2 == tuple(v.inertia_diag_kg_m2)
    assert AF.gravity_m_s2 == v.gravity_m_s2
    assert AF.hover_thrust == pytest.approx(v.hover_thrust, rel=1e-3)
    assert AF.max_thrust_n == pytest.approx(v.max_thrust_n, rel=1e-3)
    assert AF.controller.physics_rate_hz >= 500


def test_airframe_file_has_a_unit_comment_on_every_value_line():
    import sitl.airframe as mod

    for line in mod.DEFAULT_AIRFRAME.read_text().splitlines():
        s = line.strip()
        if s and not s.startswith("#") and ":" in s and not s.endswith(":") and not s.startswith("- {axis"):
            assert "#" in s, f"no unit comment: {line!r}"


def test_airframe_rejects_bad_files(tmp_path):
    import yaml

    d = yaml.safe_load(load_airframe.__globals__["DEFAULT_AIRFRAME"].read_text())
    for mutate, words in [
        (lambda d: d.update(mass_kg=-1.0), "mass_kg"),
        (lambda d: d.update(bogus=1), "unknown"),
        (lambda d: d["controller"].update(physics_rate_hz=200.0), "500"),
        (lambda d: d.update(mass_kg=True), "mass_kg"),
        (lambda d: d["gimbal"]["joints"][0].update(axis="roll"), "axis"),
        (lambda d: d.update(kf_n_s2_rad2=1e-7), "hover thrust"),
    ]:
        bad = yaml.safe_load(yaml.safe_dump(d))
        mutate(bad)
        with pytest.raises(AirframeError, match=words):
            airframe_from_dict(bad)
    p = tmp_path / "x.yaml"
    p.write_text("mass_kg: [1\n")
    with pytest.raises(AirframeError, match="YAML"):
        load_airframe(p)
    with pytest.raises(AirframeError, match="cannot read"):
        load_airframe(tmp_path / "missing.yaml")


def test_hover_needs_thrust_m_g_rigid_body():
    p = RigidBodyParams.from_airframe(AF)
    x = np.zeros(13)
    x[2], x[3] = 1.5, 1.0
    for _ in range(2000):  # 4 s at 500 Hz
        x = rigid_body_step(x, AF.weight_n, np.zeros(3), 0.002, p)
    assert np.allclose(x[:3], [0, 0, 1.5], atol=1e-9) and np.allclose(x[7:], 0, atol=1e-9)
    x2 = rigid_body_step(x, 1.02 * AF.weight_n, np.zeros(3), 0.002, p)
    assert x2[9] > 0  # more thrust climbs


def test_hover_needs_thrust_m_g_with_rotors():
    dyn = QuadrotorDynamics(AF)
    w = _hover_omega()
    x = dyn.initial_state((1.0, 2.0, 1.5), 0.3, w)
    f, m = dyn.wrench(x)
    assert f == pytest.approx(AF.weight_n) and np.allclose(m, 0, atol=1e-12)
    assert f / AF.max_thrust_n == pytest.approx(AF.hover_thrust)
    for _ in range(1500):
        x = dyn.step(x, np.full(4, w), 0.002)
    assert np.allclose(x[:3], [1.0, 2.0, 1.5], atol=1e-8)


def test_rigid_body_free_fall_and_constant_rate_match_closed_form():
    p = RigidBodyParams(1.3, (0.0125, 0.0125, 0.022), 9.81)
    x = np.zeros(13)
    x[2], x[3] = 10.0, 1.0
    x[12] = 0.7  # yaw rate: torque-free spin about a principal axis
    for _ in range(500):
        x = rigid_body_step(x, 0.0, np.zeros(3), 0.002, p)
    assert x[2] == pytest.approx(10.0 - 0.5 * 9.81 * 1.0**2, abs=1e-9)
    assert x[9] == pytest.approx(-9.81, abs=1e-9)
    assert np.allclose(x[3:7], [math.cos(0.35), 0, 0, math.sin(0.35)], atol=1e-9)
    # body-x moment: omega_x = M t / Jx
    y = np.zeros(13)
    y[3] = 1.0
    for _ in range(50):
        y = rigid_body_step(y, 0.0, np.array([0.01, 0, 0]), 0.002, p)
    assert y[10] == pytest.approx(0.01 * 0.1 / 0.0125, rel=1e-9)
    assert np.linalg.norm(y[3:7]) == pytest.approx(1.0, abs=1e-12)


def test_rigid_body_step_thrust_along_body_z_and_gyroscopic_term():
    p = RigidBodyParams(1.0, (0.01, 0.02, 0.03), 9.81)
    x = np.zeros(13)
    R = euler_zyx(0.2, 0.0, 0.0)
    x[3:7] = matrix_to_quat(R)
    x[10:13] = [1.0, 2.0, 0.0]
    dt = 1e-4
    x1 = rigid_body_step(x, 9.81, np.zeros(3), dt, p)
    a = (x1[7:10] - x[7:10]) / dt
    assert np.allclose(a, 9.81 * R[:, 2] - [0, 0, 9.81], atol=1e-3)
    wdot_z = (x1[12] - x[12]) / dt
    assert wdot_z == pytest.approx(-(0.02 - 0.01) * 1.0 * 2.0 / 0.03, rel=1e-3)  # -(Jy - Jx) wx wy / Jz


def test_rigid_body_step_rejects_wrong_state_size():
    with pytest.raises(ValueError, match="13"):
        rigid_body_step(np.zeros(12), 0.0, np.zeros(3), 0.01, RigidBodyParams(1.0, (1, 1, 1)))


def test_motor_lag_is_first_order_with_the_airframe_time_constant():
    dyn = QuadrotorDynamics(AF)
    x = dyn.initial_state((0, 0, 5.0), 0.0, 300.0)
    cmd = np.full(4, 900.0)
    n = round(AF.motor_tau_s / 0.0005)
    for _ in range(n):
        x = dyn.step(x, cmd, 0.0005)
    frac = (x[13] - 300.0) / 600.0
    assert frac == pytest.approx(1 - math.exp(-n * 0.0005 / AF.motor_tau_s), abs=1e-9)
    assert frac == pytest.approx(0.632, abs=0.01)
    x = dyn.step(x, np.full(4, 5000.0), 0.002)  # beyond the speed limit
    for _ in range(500):
        x = dyn.step(x, np.full(4, 5000.0), 0.002)
    assert np.all(x[13:] <= AF.omega_max_rad_s)


def test_rotor_differential_produces_the_expected_moments():
    dyn = QuadrotorDynamics(AF)
    x = dyn.initial_state((0, 0, 5.0), 0.0, 0.0)
    # rotors 2 (rear left) and 3 (front left) faster: positive roll moment (left side up)
    x[13:] = [500, 600, 600, 500]
    _, m = dyn.wrench(x)
    assert m[0] > 0 and abs(m[1]) < 1e-12
    # ccw rotors (1, 2) faster -> yaw reaction clockwise (negative about +z)
    x[13:] = [600, 600, 500, 500]
    _, m = dyn.wrench(x)
    assert m[2] < 0 and abs(m[0]) < 1e-12 and abs(m[1]) < 1e-12


@settings(max_examples=40, deadline=None)
@given(
    z=st.floats(0.0, 5.0),
    vz=st.floats(-20.0, 5.0),
    vx=st.floats(-5.0, 5.0),
    roll=st.floats(-1.0, 1.0),
    omega=st.floats(0.0, AF.omega_max_rad_s),
)
def test_ground_contact_never_falls_through(z, vz, vx, roll, omega):
    dyn = QuadrotorDynamics(AF)
    x = dyn.initial_state((0, 0, z), 0.0, omega)
    x[3:7] = matrix_to_quat(euler_zyx(roll, 0.0, 0.4))
    x[7], x[9] = vx, vz
    for _ in range(1000):
        x = dyn.step(x, np.zeros(4), 0.004)  # motors off: falls
        assert x[2] >= AF.ground_clearance_m - 1e-12
    assert x[2] == pytest.approx(AF.ground_clearance_m) and np.allclose(x[7:13], 0.0)
    R = quat_to_rot(x[3:7])
    assert R[2, 2] == pytest.approx(1.0)  # rests level, yaw kept
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(0.4, abs=1e-9)


def test_ground_contact_lets_the_vehicle_lift_off():
    dyn = QuadrotorDynamics(AF)
    x = dyn.initial_state((0, 0, 0), 0.0, 0.0)
    for _ in range(500):
        x = dyn.step(x, np.full(4, 1.15 * _hover_omega()), 0.002)
    assert x[2] > AF.ground_clearance_m + 0.1 and x[9] > 0


# ------------------------------------------------------------------ gimbal
def _gimbal(n_g=1):
    spec = AF.gimbal
    if n_g == 2:
        pan = GimbalJointSpec("pan", -1.0, 1.0, 3.0, 20.0)
        spec = dataclasses.replace(spec, joints=(pan, *spec.joints))
    return Gimbal(spec)


def test_gimbal_camera_pose_is_eq_2_and_matches_the_companion():
    from slot_companion.geometry import gimbal_rotation

    for n_g, th in [(1, [0.5]), (2, [0.3, 0.7])]:
        g = _gimbal(n_g)
        g.theta_rad = np.array(th)
        assert np.allclose(g.R_b_c(), gimbal_rotation(th, g.axes))
        R_w_b = euler_zyx(0.1, -0.2, 1.0)
        assert np.allclose(g.R_w_c(R_w_b), R_w_b @ gimbal_rotation(th, g.axes))
    # positive tilt looks down, positive pan looks left
    assert camera_rotation_body([0.5], ["tilt"])[:, 0][2] < 0
    assert camera_rotation_body([0.5], ["pan"])[:, 0][1] > 0


def test_gimbal_angle_step_response_limits_and_settling():
    g = _gimbal()
    j = AF.gimbal.joints[0]
    g.set_angle_target([0.8])
    dt, t, log = 0.004, 0.0, []
    while t < 2.0:
        g.step(dt)
        t += dt
        log.append((t, g.theta_rad[0], g.rate_rad_s[0]))
        assert abs(g.rate_rad_s[0]) <= j.rate_max_rad_s + 1e-12
    arr = np.array(log)
    acc = np.diff(arr[:, 2]) / dt
    assert np.max(np.abs(acc)) <= j.accel_max_rad_s2 + 1e-9
    assert arr[:, 1].max() <= 0.8 + 1e-3  # no overshoot (braking-aware)
    settle = arr[np.argmax(np.abs(arr[:, 1] - 0.8) < 0.01 * 0.8), 0]
    assert settle < 1.0  # 0.8 rad at 10 rad/s^2, 2 rad/s: the bang-bang bound is ~0.57 s
    # targets beyond the limits are clipped
    g.set_angle_target([3.0])
    for _ in range(1000):
        g.step(dt)
    assert g.theta_rad[0] == pytest.approx(j.max_rad, abs=1e-3)


def test_gimbal_small_step_is_second_order():
    g = _gimbal()
    g.set_angle_target([0.01])
    for _ in range(round(0.2 / 0.001)):
        g.step(0.001)
    wn, z = AF.gimbal.natural_freq_rad_s, AF.gimbal.damping_ratio
    assert g.theta_rad[0] == pytest.approx(0.01, rel=0.02)  # > 5 time constants of 1/(z wn)
    g2 = _gimbal()
    g2.set_angle_target([0.01])
    g2.step(0.001)
    assert g2.rate_rad_s[0] == pytest.approx(wn**2 * 0.01 * 0.001, rel=0.05)  # initial acceleration wn^2 e
    assert z > 0


def test_gimbal_rate_target_and_nan_targets():
    g = _gimbal(2)
    g.set_rate_target([0.5, math.nan])
    for _ in range(250):
        g.step(0.004)
    assert g.rate_rad_s[0] == pytest.approx(0.5, abs=1e-3) and g.theta_rad[0] == pytest.approx(0.5 - 0.02, abs=0.03)
    assert g.theta_rad[1] == 0.0
    g.set_rate_target([50.0, 0.0])
    for _ in range(2000):
        g.step(0.004)
    assert g.theta_rad[0] == pytest.approx(1.0) and g.rate_rad_s[0] == 0.0  # stops at the limit


# ------------------------------------------------------------------ IMU
def test_imu_is_seeded_and_reads_gravity_and_rates():
    a = Imu(AF.imu, np.random.default_rng(4))
    b = Imu(AF.imu, np.random.default_rng(4))
    R = euler_zyx(0.0, 0.3, 0.0)
    sa = [a.sample(0.004 * k, R, np.zeros(3), np.array([0.1, 0, 0])) for k in range(1, 2001)]
    sb = [b.sample(0.004 * k, R, np.zeros(3), np.array([0.1, 0, 0])) for k in range(1, 2001)]
    assert all(np.array_equal(x.accel_m_s2, y.accel_m_s2) for x, y in zip(sa, sb))
    acc = np.array([s.accel_m_s2 for s in sa])
    gyr = np.array([s.gyro_rad_s for s in sa])
    assert np.allclose(acc.mean(0), R.T @ [0, 0, 9.81], atol=0.02)
    assert np.allclose(gyr.mean(0), [0.1, 0, 0], atol=0.005)
    expected = AF.imu.accel_noise_density_m_s2_rthz * math.sqrt(AF.imu.rate_hz)
    assert np.std(np.diff(acc[:, 0])) / math.sqrt(2) == pytest.approx(expected, rel=0.1)


def test_vehicle_dynamics_with_steady_rotors_equals_rigid_body_step():
    dyn = QuadrotorDynamics(AF)
    x = dyn.initial_state((0, 0, 5.0), 0.2, 0.0)
    x[13:] = [700.0, 720.0, 690.0, 710.0]  # steady rotors: commands equal speeds, no lag transient
    x[7:10] = [1.0, -0.5, 0.2]
    f, m = dyn.wrench(x)
    y = x[:13].copy()
    params = RigidBodyParams.from_airframe(AF)
    for _ in range(250):
        x = dyn.step(x, x[13:].copy(), 0.002)
        y = rigid_body_step(y, f, m, 0.002, params)
    assert np.allclose(x[:13], y, atol=1e-12)
    assert RigidBodyParams.from_airframe(AF, with_drag=False).drag_n_s_m == (0.0, 0.0, 0.0)
