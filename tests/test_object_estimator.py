"""Object information filter (7) and constant-velocity Kalman predictor: consistency, accuracy, bad input."""

import math

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.estimation.information_filter import (
    EstimatorInputError,
    ObjectInformationFilter,
    information_weight,
)
from slot_companion.estimation.measurement import sample_measurement
from slot_companion.estimation.predictor import ConstantVelocityPredictor, predict_object
from slot_companion.geometry import look_at_w_c

WHITE = ["object_estimator.noise_correlation_s=0"]


def _chi2_band(dof: int, z: float = 1.959964) -> tuple[float, float]:
    """Two-sided 95 % band of a chi-square variable (Wilson-Hilferty; accurate for dof >= 30)."""
    a = 2.0 / (9.0 * dof)
    return tuple(dof * (1.0 - a + s * z * math.sqrt(a)) ** 3 for s in (-1.0, 1.0))


def test_closed_form_predict_solves_the_riccati_equation_of_7():
    cfg = load_config(overrides=WHITE).object_estimator
    f = ObjectInformationFilter(cfg)
    S0 = np.array([[400.0, 50.0, 0.0], [50.0, 900.0, 30.0], [0.0, 30.0, 100.0]])
    f.initialize(np.array([1.0, 2.0, 0.0]), np.linalg.inv(S0))
    f.predict(0.3)
    S, h, q = S0.copy(), 1e-4, cfg.process_noise_m2_s  # RK4 of S' = -S Q S (A = 0, M = 0)
    rhs = lambda S: -q * S @ S  # noqa: E731
    for _ in range(3000):
        k1 = rhs(S)
        k2 = rhs(S + h / 2 * k1)
        k3 = rhs(S + h / 2 * k2)
        k4 = rhs(S + h * k3)
        S = S + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(f.info_matrix, S, rtol=1e-8)
    np.testing.assert_allclose(f.position_w_m, [1.0, 2.0, 0.0], atol=1e-12)  # mean unchanged without z


def test_monte_carlo_nees_is_inside_its_chi_square_band():
    """Object on a random walk with the filter's Q, measured at 30 Hz with noise drawn from V (6)."""
    cfg = load_config(overrides=WHITE)
    oe, sm = cfg.object_estimator, cfg.sensor_model
    rng = np.random.default_rng(7)
    runs, dt, steps = 150, 1.0 / 30.0, 60
    nees = []
    for _ in range(runs):
        f = ObjectInformationFilter(oe)
        p_t = np.zeros(3)
        for k in range(steps):
            if k:
                f.predict(dt)
                p_t = p_t + rng.normal(0.0, math.sqrt(oe.process_noise_m2_s * dt), 3)
            ang = 0.8 * k * dt  # the camera circles the object at 1.6 m
            p_c = p_t + np.array([1.2 * math.cos(ang), 1.2 * math.sin(ang), 1.0])
            R = look_at_w_c(p_c, p_t)
            z, V = sample_measurement(p_t, p_c, R, sm.e_rho, sm.e_beta, rng)
            f.update(z, V, R, p_c)
        e = f.position_w_m - p_t
        nees.append(e @ np.linalg.solve(f.cov_w_m2, e))
    lo, hi = _chi2_band(3 * runs)
    assert lo <= sum(nees) <= hi, (sum(nees) / runs, lo / runs, hi / runs)


def _moving_object_nees(with_velocity: bool, runs: int = 60, steps: int = 150) -> float:
    """Mean NEES of the filter after 5 s on an object driving 0.25 m/s (plus the filter's random walk), a camera
    circling it at 1.6 m and 30 Hz, measurements drawn from V (6); the filter moved by ``predict_object``
    (the predictor's velocity as its known input) or alone (a static model)."""
    cfg = load_config(overrides=WHITE)
    oe, sm = cfg.object_estimator, cfg.sensor_model
    rng = np.random.default_rng(11)
    dt, v = 1.0 / 30.0, np.array([0.25, 0.0, 0.0])
    nees = []
    for _ in range(runs):
        f, pred = ObjectInformationFilter(oe), ConstantVelocityPredictor(oe)
        p_t = np.zeros(3)
        for k in range(steps):
            if k:
                if with_velocity:
                    predict_object(f, pred, dt)
                else:
                    f.predict(dt)
                    pred.predict(dt)
                p_t = p_t + v * dt + rng.normal(0.0, math.sqrt(oe.process_noise_m2_s * dt), 3)
            ang = 0.8 * k * dt
            p_c = p_t + np.array([1.2 * math.cos(ang), 1.2 * math.sin(ang), 1.0])
            R = look_at_w_c(p_c, p_t)
            z, V = sample_measurement(p_t, p_c, R, sm.e_rho, sm.e_beta, rng)
            f.update(z, V, R, p_c)
            pred.update(z, V, R, p_c)
        e = f.position_w_m - p_t
        nees.append(e @ np.linalg.solve(f.cov_w_m2, e))
    return float(np.mean(nees))


def test_the_filter_moves_with_the_predictors_velocity_and_stays_consistent_on_a_moving_object():
    """With the predictor's velocity as its input the filter's NEES on a driving object stays in the band of the
    tables (3 is ideal): measured 5.4-6.3 over 4 seeds of 60 runs with white 30 Hz frames, the most confident
    case, a little over 3 from the velocity's own error; bound 8. As a static model its Q (0.001 m^2/s) cannot
    cover 0.25 m/s: measured 36-41, bound 20."""
    assert 1.5 <= _moving_object_nees(True) <= 8.0
    assert _moving_object_nees(False) > 20.0


def test_gate_rejects_an_outlier_and_correlated_frames_carry_less_information():
    cfg = load_config()  # noise_correlation_s > 0
    f = ObjectInformationFilter(cfg.object_estimator)
    p_c, p_t = np.array([-1.0, 0.0, 1.5]), np.zeros(3)
    R = look_at_w_c(p_c, p_t)
    z0 = R.T @ (p_t - p_c)
    from slot_companion.estimation.measurement import covariance_from_relative

    V = covariance_from_relative(z0, cfg.sensor_model.e_rho, cfg.sensor_model.e_beta)
    assert f.update(z0, V, R, p_c)
    S1 = f.info_matrix
    f.predict(1.0 / 30.0)
    S_pred = f.info_matrix
    assert f.update(z0, V, R, p_c)
    w = information_weight(1.0 / 30.0, cfg.object_estimator.noise_correlation_s)
    assert 0.0 < w < 0.1
    np.testing.assert_allclose(f.info_matrix - S_pred, w * S1, rtol=1e-9)
    assert not f.update(z0 + np.array([3.0, 2.0, 0.0]), V, R, p_c)  # 3 m off: gated out
    assert f.rejected == 1 and f.accepted == 2


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_is_rejected_without_corrupting_the_state(bad):
    cfg = load_config().object_estimator
    p_c = np.array([-1.0, 0.0, 1.5])
    R = look_at_w_c(p_c, np.zeros(3))
    z, V = R.T @ -p_c, np.eye(3) * 0.01
    for est in (ObjectInformationFilter(cfg), ConstantVelocityPredictor(cfg)):
        est.update(z, V, R, p_c)
        before = est.position_w_m
        for args in ((z + bad, V, R, p_c), (z, V + bad, R, p_c), (z, V, R + bad, p_c), (z, V, R, p_c + bad)):
            with pytest.raises(EstimatorInputError):
                est.update(*args)
        with pytest.raises(EstimatorInputError):
            est.predict(bad)
        with pytest.raises(EstimatorInputError):
            est.update(z, -V, R, p_c)  # not positive definite
        np.testing.assert_array_equal(est.position_w_m, before)
        assert np.all(np.isfinite(est.position_w_m))


def test_predictor_tracks_a_constant_velocity_object():
    # a sharper range sensor than the default (range std 5 % instead of 20 %) so that the velocity is observable
    cfg = load_config(overrides=[*WHITE, "sensor_model.e_rho=0.0025"])
    oe, sm = cfg.object_estimator, cfg.sensor_model
    rng = np.random.default_rng(11)
    pred = ConstantVelocityPredictor(oe)
    v_t, dt = np.array([0.2, -0.1, 0.0]), 1.0 / 30.0
    errs, verrs = [], []
    for k in range(300):  # 10 s
        t = k * dt
        if k:
            pred.predict(dt)
        p_t = np.array([1.0, 0.5, 0.0]) + v_t * t
        p_c = p_t + np.array([-1.0, 0.3, 1.2])
        R = look_at_w_c(p_c, p_t)
        z, V = sample_measurement(p_t, p_c, R, sm.e_rho, sm.e_beta, rng)
        pred.update(z, V, R, p_c)
        if t > 5.0:
            horizon = pred.horizon(10, 0.1)
            truth = p_t + np.arange(11)[:, None] * 0.1 * v_t
            errs.append(np.linalg.norm(horizon - truth, axis=1))
            verrs.append(np.linalg.norm(pred.velocity_w_m_s - v_t))
    errs = np.array(errs)
    assert horizon.shape == (11, 3)
    assert horizon.shape == (11, 3)
    assert np.mean(verrs) < 0.15  # m/s (the filter's own velocity std is ~0.1 m/s here)
    assert errs[:, 0].mean() < 0.06 and errs[:, -1].mean() < 0.18  # now and 1 s ahead (m)
    # the velocity model beats holding the current position 1 s ahead (error |v| * 1 s = 0.22 m)
    assert errs[:, -1].mean() < 0.75 * np.linalg.norm(v_t) * 1.0


def test_second_measurement_at_the_same_instant_adds_no_information_and_no_nan():
    """With correlated frames, a measurement 0 s after the last fused one carries w = 0: state unchanged, finite."""
    cfg = load_config().object_estimator
    assert cfg.noise_correlation_s > 0.0
    p_c = np.array([-1.0, 0.0, 1.5])
    R = look_at_w_c(p_c, np.zeros(3))
    z, V = R.T @ -p_c, np.eye(3) * 0.01
    for est in (ObjectInformationFilter(cfg), ConstantVelocityPredictor(cfg)):
        assert est.update(z, V, R, p_c)
        est.predict(0.1)
        assert est.update(z + 0.01, V, R, p_c)
        before = est.position_w_m
        assert est.update(z + 0.02, V, R, p_c)  # no predict in between: dt = 0
        np.testing.assert_array_equal(est.position_w_m, before)
        assert np.all(np.isfinite(est.position_w_m))
