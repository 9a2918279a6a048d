"""Trajectory metrics for self-localization (Table II): ATE and RPE, with Umeyama alignment.

ATE (absolute trajectory error): RMSE of the position error after aligning the estimate to the
ground truth with the SE(3) (or Sim(3)) transform that minimises it (Umeyama 1991), as in the
TUM RGB-D benchmark. RPE (relative pose error): RMSE of the translation error of the relative
motion over a fixed time interval, which needs no alignment. Positions (N, 3) in m, rotations
(N, 3, 3) body/camera-to-world, times (N,) in s; estimate and ground truth sampled at the same
times.
"""

from __future__ import annotations

import numpy as np


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |dst_i - (s R src_i + t)|^2 over rotations R (det +1), t and s.

    ``with_scale=False`` fixes s = 1 (SE(3) alignment, right for metric RGB-D odometry).
    """
    src = np.asarray(src, float).reshape(-1, 3)
    dst = np.asarray(dst, float).reshape(-1, 3)
    if src.shape != dst.shape or len(src) < 3:
        raise ValueError(f"need two (N>=3, 3) point sets of equal shape, got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("point sets must be finite")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (xs**2).sum(axis=1).mean()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def position_errors(est_p_m: np.ndarray, gt_p_m: np.ndarray, align: bool = True) -> np.ndarray:
    """Per-sample position error norms (m), after SE(3) alignment of the estimate if ``align``."""
    est = np.asarray(est_p_m, float).reshape(-1, 3)
    gt = np.asarray(gt_p_m, float).reshape(-1, 3)
    if align:
        R, t, _ = umeyama_alignment(est, gt)
        est = est @ R.T + t
    return np.linalg.norm(est - gt, axis=1)


def ate_rmse(est_p_m: np.ndarray, gt_p_m: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error (m): RMSE of positions after SE(3) alignment."""
    e = position_errors(est_p_m, gt_p_m, align)
    return float(np.sqrt(np.mean(e**2)))


def rpe_rmse(
    t_s: np.ndarray,
    est_p_m: np.ndarray,
    gt_p_m: np.ndarray,
    delta_s: float = 1.0,
    est_R: np.ndarray | None = None,
    gt_R: np.ndarray | None = None,
) -> float:
    """Relative pose error (m): RMSE of the translation error of motions over ``delta_s``.

    With rotations, the relative motion is expressed in the frame at the start of each interval
    (E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), TUM benchmark); without, it is the world displacement.
    Pairs (i, j) are each sample i with the first sample j at least ``delta_s`` later.
    """
    t = np.asarray(t_s, float).reshape(-1)
    est = np.asarray(est_p_m, float).reshape(-1, 3)
    gt = np.asarray(gt_p_m, float).reshape(-1, 3)
    if not (len(t) == len(est) == len(gt)):
        raise ValueError("times, estimate and ground truth must have the same length")
    j = np.searchsorted(t, t + delta_s - 1e-9)
    i = np.nonzero(j < len(t))[0]
    if len(i) == 0:
        raise ValueError(f"trajectory shorter than delta_s = {delta_s} s")
    j = j[i]
    d_est = est[j] - est[i]
    d_gt = gt[j] - gt[i]
    if est_R is not None and gt_R is not None:
        eR = np.asarray(est_R, float)
        gR = np.asarray(gt_R, float)
        d_est = np.einsum("nji,nj->ni", eR[i], d_est)  # R_i^T d
        d_gt = np.einsum("nji,nj->ni", gR[i], d_gt)
        # E = dQ^-1 dP: translation part = R_gt_rel^T (t_est_rel - t_gt_rel)
        R_gt_rel = np.einsum("nji,njk->nik", gR[i], gR[j])
        err = np.einsum("nji,nj->ni", R_gt_rel, d_est - d_gt)
    else:
        err = d_est - d_gt
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
