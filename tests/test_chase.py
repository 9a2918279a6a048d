"""Closed-loop point-mass chase (the issue's Show): OT-MPC vs naive chasing, static / line / ellipse.

Both controllers fly the same point mass, the same distance band and the same seeded measurement
noise; the real information filter and predictor feed them. RTI mode, 20 s per run at 50 Hz control.
"""

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.evaluation.chase import MOTIONS, object_position_w_m, run_chase

DURATION_S, RATE_HZ, SETTLE_S = 20.0, 50.0, 2.0


@pytest.mark.parametrize("motion", MOTIONS)
def test_ot_mpc_beats_naive_chasing_at_a_similar_distance(motion):
    cfg = load_config()
    assert cfg.ot_mpc.mode == "rti"
    naive_cfg = load_config(overrides=["ot_mpc.w_p=0"])
    ot = run_chase(cfg, motion, DURATION_S, np.random.default_rng(1), control_rate_hz=RATE_HZ, settle_s=SETTLE_S)
    naive = run_chase(naive_cfg, motion, DURATION_S, np.random.default_rng(1), control_rate_hz=RATE_HZ,
                      settle_s=SETTLE_S)
    for r in (ot, naive):
        assert r.n_failed == 0
        assert np.all(np.isfinite(r.p_b_w_m)) and np.all(np.isfinite(r.tr_p_m2[r.t_s >= SETTLE_S]))
    # the planner keeps the band about the object it sees (the predictor's estimate)
    d_est = ot.distance_est_m[ot.t_s >= SETTLE_S]
    # (the predictor's estimate jumps with the range noise faster than the vehicle can follow: 0.2 m slack)
    assert d_est.min() > cfg.ot_mpc.d_min_m - 0.2 and d_est.max() < cfg.ot_mpc.d_max_m + 0.2
    # (in the band +-5 cm: measured 0.899-0.974 over seeds 1-3 and the three motions, 2026-12-21)
    assert np.mean((d_est > cfg.ot_mpc.d_min_m - 0.05) & (d_est < cfg.ot_mpc.d_max_m + 0.05)) > 0.85
    # the true distance differs from it by the estimation error (tr P ~ 0.02 m^2, std ~0.1 m per axis)
    lo, hi = ot.distance_range_m
    assert lo > cfg.ot_mpc.d_min_m - 0.35 and hi < cfg.ot_mpc.d_max_m + 0.35
    # a clearly lower mean tr(P) than the naive chaser in the same band (which sits wherever the
    # estimate's jitter pushes it inside the band, 1.6-1.8 m) ...
    assert ot.mean_tr_p_m2 < 0.7 * naive.mean_tr_p_m2, (ot.mean_tr_p_m2, naive.mean_tr_p_m2)
    # ... and than a naive chaser held near OT-MPC's distance (band [d_min, d_min + 0.1 m]): the gain is the
    # viewing geometry, not the distance. The bearing error grows with the distance (variance ~ d^2), so the close
    # chaser's tr(P) is scaled to OT-MPC's mean distance; the two distances differ by the estimate's jitter in the
    # band (measured 0.005-0.132 m over seeds 1-3 and the three motions, 2026-12-21; OT-MPC the farther in 6 of 9)
    close_cfg = load_config(overrides=["ot_mpc.w_p=0", f"ot_mpc.d_max_m={cfg.ot_mpc.d_min_m + 0.1}"])
    close = run_chase(close_cfg, motion, DURATION_S, np.random.default_rng(1), control_rate_hz=RATE_HZ,
                      settle_s=SETTLE_S)
    assert abs(close.mean_distance_m - ot.mean_distance_m) < 0.2, (close.mean_distance_m, ot.mean_distance_m)
    close_at_ot_distance = close.mean_tr_p_m2 * (ot.mean_distance_m / close.mean_distance_m) ** 2
    assert ot.mean_tr_p_m2 < 0.7 * close_at_ot_distance, (ot.mean_tr_p_m2, close.mean_tr_p_m2, close_at_ot_distance)


def test_object_motions_are_continuous_ground_paths():
    for motion in MOTIONS:
        p = np.array([object_position_w_m(motion, t) for t in np.arange(0.0, 30.0, 0.01)])
        assert np.all(p[:, 2] == 0.0)
        assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) < 0.01 * 0.31  # <= 0.31 m/s
    with pytest.raises(ValueError):
        object_position_w_m("zigzag", 0.0)
