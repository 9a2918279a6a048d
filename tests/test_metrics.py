"""ATE / RPE with Umeyama alignment (Table II metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from slot_companion.evaluation.metrics import ate_rmse, position_errors, rpe_rmse, umeyama_alignment
from slot_companion.geometry import euler_to_rot


def _traj(n: int = 200):
    t = np.linspace(0.0, 20.0, n)
    p = np.stack([np.cos(0.3 * t), np.sin(0.5 * t), 1.5 + 0.1 * t], axis=1)
    R = np.stack([euler_to_rot(0.0, 0.0, 0.3 * ti) for ti in t])
    return t, p, R


def test_umeyama_recovers_a_rigid_transform_and_ate_ignores_it():
    _, p, _ = _traj()
    R0, t0 = euler_to_rot(0.2, -0.1, 1.0), np.array([3.0, -2.0, 0.5])
    q = p @ R0.T + t0
    R, t, s = umeyama_alignment(p, q)
    assert np.allclose(R, R0) and np.allclose(t, t0) and s == 1.0
    assert ate_rmse(p, q) < 1e-9
    assert ate_rmse(p, q, align=False) > 1.0
    _, _, s2 = umeyama_alignment(p, 2.0 * q, with_scale=True)
    assert s2 == pytest.approx(2.0)


def test_ate_of_known_noise():
    rng = np.random.default_rng(0)
    _, p, _ = _traj(2000)
    noisy = p + rng.normal(0.0, 0.01, p.shape)
    assert ate_rmse(noisy, p) == pytest.approx(0.01 * np.sqrt(3), rel=0.05)
    assert position_errors(noisy, p).shape == (2000,)


def test_rpe_of_a_constant_drift():
    t, p, R = _traj()
    drift = p + np.outer(t, [0.01, 0.0, 0.0])  # 1 cm/s along x
    assert rpe_rmse(t, drift, p, delta_s=1.0) == pytest.approx(0.01, rel=0.02)
    assert rpe_rmse(t, drift, p, 1.0, R, R) == pytest.approx(0.01, rel=0.02)  # norm is frame-independent
    assert rpe_rmse(t, p, p, 1.0, R, R) < 1e-12
    with pytest.raises(ValueError, match="shorter"):
        rpe_rmse(t, p, p, delta_s=100.0)
    with pytest.raises(ValueError):
        umeyama_alignment(p[:2], p[:2])
