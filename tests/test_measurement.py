"""Measurement model (5a), (6) and FIM (3): eigenstructure of V and rotation invariance of M."""

import numpy as np

from slot_companion.estimation.measurement import covariance_from_relative, fim_world, measurement_cam
from slot_companion.geometry import euler_to_rot

E_RHO, E_BETA = 0.04, 4.0e-4


def _fim_via_h(p_t, p_c, R_w_c):
    """M = H^T V^-1 H with H = R_W^C (5b) and V (6) in the camera frame."""
    z = measurement_cam(p_t, p_c, R_w_c)
    V = covariance_from_relative(z, E_RHO, E_BETA)
    H = R_w_c.T
    return H.T @ np.linalg.inv(V) @ H


def test_fim_is_rotation_invariant_in_the_world_frame():
    rng = np.random.default_rng(3)
    for _ in range(20):
        p_c = rng.uniform(-3, 3, 3)
        p_t = p_c + rng.uniform(-2, 2, 3)
        ref = _fim_via_h(p_t, p_c, np.eye(3))
        for _ in range(5):
            R = euler_to_rot(*rng.uniform(-np.pi, np.pi, 3))
            np.testing.assert_allclose(_fim_via_h(p_t, p_c, R), ref, rtol=1e-9)
        np.testing.assert_allclose(fim_world(p_c, p_t, E_RHO, E_BETA), ref, rtol=1e-9)
        # same relative position elsewhere in the world: same M
        shift = rng.uniform(-5, 5, 3)
        np.testing.assert_allclose(_fim_via_h(p_t + shift, p_c + shift, np.eye(3)), ref, rtol=1e-9)


def test_eigenvalues_of_v_follow_eq_6():
    rng = np.random.default_rng(4)
    for _ in range(20):
        rel = rng.uniform(-3, 3, 3)
        r = np.linalg.norm(rel)
        V = covariance_from_relative(rel, E_RHO, E_BETA)
        lam, vec = np.linalg.eigh(V)
        # range eigenvalue rho^-2 e_rho = r^2 e_rho along the bearing; bearing eigenvalues rho^-1 e_beta = r e_beta
        expected = sorted([r**2 * E_RHO, r * E_BETA, r * E_BETA])
        np.testing.assert_allclose(lam, expected, rtol=1e-9)
        i_range = int(np.argmax(np.abs(lam - r * E_BETA)))
        assert abs(abs(vec[:, i_range] @ rel / r) - 1.0) < 1e-9
