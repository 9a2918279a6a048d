"""Camera as a range-bearing sensor: measurement (5a), noise covariance (6), FIM (3).

The measurement is the object's position in the paper camera frame, z = R_W^C (p_T - p_C) + v,
so H = dz/dp_T = R_W^C (5b). V has eigenvalue r^2 e_rho along the bearing b (r = 1/rho, the
range in m) and r e_beta across it, i.e. V = r^2 e_rho b b^T + r e_beta (I - b b^T), which is (6)
written without the intermediate angles. Expressed in the world frame, V and the FIM
M = H^T V^-1 H depend only on p_T - p_C: the rotation invariance of sec. II-A.

All functions broadcast over leading dimensions: points (..., 3) -> matrices (..., 3, 3).
"""

from __future__ import annotations

import numpy as np

#: ranges below this (m) are clamped, so that V and M stay finite for coincident points.
MIN_RANGE_M = 1e-3


def _range_and_bearing(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rel = np.asarray(rel, dtype=float)
    r = np.maximum(np.linalg.norm(rel, axis=-1), MIN_RANGE_M)
    return r, rel / r[..., None]


def covariance_from_relative(rel: np.ndarray, e_rho: float, e_beta: float) -> np.ndarray:
    """V (m^2) of a measurement of the relative position ``rel`` (m), in the frame ``rel`` is in."""
    r, b = _range_and_bearing(rel)
    bbT = b[..., :, None] * b[..., None, :]
    r2 = r[..., None, None]
    return r2**2 * e_rho * bbT + r2 * e_beta * (np.eye(3) - bbT)


def fim_from_relative(rel: np.ndarray, e_rho: float, e_beta: float) -> np.ndarray:
    """M = V^-1 (m^-2) for relative position ``rel`` (m), in the frame ``rel`` is in."""
    r, b = _range_and_bearing(rel)
    bbT = b[..., :, None] * b[..., None, :]
    r2 = r[..., None, None]
    return bbT / (r2**2 * e_rho) + (np.eye(3) - bbT) / (r2 * e_beta)


def fim_world(p_c_w: np.ndarray, p_t_w: np.ndarray, e_rho: float, e_beta: float) -> np.ndarray:
    """FIM M(p_C, p_T) (3) in the world frame (m^-2); independent of the camera's attitude."""
    return fim_from_relative(np.asarray(p_t_w, float) - np.asarray(p_c_w, float), e_rho, e_beta)


def fim_trace(p_c_w: np.ndarray, p_t_w: np.ndarray, e_rho: float, e_beta: float) -> np.ndarray:
    """tr M = 1 / (r^2 e_rho) + 2 / (r e_beta) (m^-2), shape (...)."""
    rel = np.asarray(p_t_w, float) - np.asarray(p_c_w, float)
    r = np.maximum(np.linalg.norm(rel, axis=-1), MIN_RANGE_M)
    return 1.0 / (r**2 * e_rho) + 2.0 / (r * e_beta)


def measurement_cam(p_t_w: np.ndarray, p_c_w: np.ndarray, R_w_c: np.ndarray) -> np.ndarray:
    """Noise-free z = R_W^C (p_T - p_C) (5a): the object in the paper camera frame (m).

    ``R_w_c`` maps camera-frame vectors into the world (camera-to-world), so R_W^C = R_w_c^T.
    """
    return np.asarray(R_w_c, float).T @ (np.asarray(p_t_w, float) - np.asarray(p_c_w, float))


def sample_measurement(
    p_t_w: np.ndarray,
    p_c_w: np.ndarray,
    R_w_c: np.ndarray,
    e_rho: float,
    e_beta: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw z ~ N(R_W^C (p_T - p_C), V) (camera frame); returns (z, V)."""
    z0 = measurement_cam(p_t_w, p_c_w, R_w_c)
    V = covariance_from_relative(z0, e_rho, e_beta)
    return rng.multivariate_normal(z0, V), V
