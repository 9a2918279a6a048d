"""How much can any chase lower the object filter's tr(P)? The filter (7) alone, on exact geometry.

A camera circles a static object (0.1 m high) at distance d, 0.7 m above it (OT-MPC's altitude floor), at angular
rate omega, measuring at the camera rate with the sensor model's V (6); tr(P) does not depend on the measured
values, only on where they were taken, so no noise is drawn. Compared with a still camera at naive chasing's
1.75 m (Table I), as mean tr(P) over 10-40 s. Run with the SITL flights' sensor (calibrated) and with the packaged
nominal one (range much coarser than bearing, like the paper's planners assume):

    .venv/bin/python docs/results/orbit_bound.py
"""

from __future__ import annotations

import math

import numpy as np

from slot_companion.config import load_config, sitl_config_files
from slot_companion.estimation.information_filter import ObjectInformationFilter
from slot_companion.estimation.measurement import covariance_from_relative
from slot_companion.geometry.frames import look_at_w_c

HEIGHT_M = 0.7  # camera above the object (m)
OMEGAS = (0.0, 0.25, 0.5, 1.0, 1.33, 2.0, 4.0)  # rad/s


def mean_trace(cfg, d_m: float, omega_rad_s: float, t_end_s: float = 40.0, t_from_s: float = 10.0) -> float:
    """Mean tr(P) (m^2) over [t_from_s, t_end_s] of a camera circling at ``d_m`` and ``omega_rad_s``."""
    oe, sm = cfg.object_estimator, cfg.sensor_model
    f = ObjectInformationFilter(oe)
    p_t = np.array([0.0, 0.0, 0.1])
    r_h, dt = math.sqrt(d_m**2 - HEIGHT_M**2), 1.0 / cfg.camera.rate_hz
    traces = []
    for k in range(int(t_end_s / dt)):
        t = k * dt
        if k:
            f.predict(dt)
        p_c = p_t + np.array([r_h * math.cos(omega_rad_s * t), r_h * math.sin(omega_rad_s * t), HEIGHT_M])
        R = look_at_w_c(p_c, p_t)
        z = R.T @ (p_t - p_c)
        f.update(z, covariance_from_relative(z, sm.e_rho, sm.e_beta), R, p_c)
        if t >= t_from_s:
            traces.append(float(np.trace(f.cov_w_m2)))
    return float(np.mean(traces))


def main() -> None:
    for name, files in (("SITL (calibrated)", sitl_config_files()), ("nominal (packaged)", [])):
        cfg = load_config(files)
        sm, oe = cfg.sensor_model, cfg.object_estimator
        base = mean_trace(cfg, 1.75, 0.0)
        print(
            f"\n{name}: e_rho {sm.e_rho:.3g}, e_beta {sm.e_beta:.3g}, Q {oe.process_noise_m2_s:g} m^2/s, "
            f"tau {oe.noise_correlation_s:g} s; still camera at 1.75 m: tr(P) {base:.3g} m^2"
        )
        print("| omega rad/s | speed m/s | tr(P) m^2 at d 1.5 m | / still at 1.75 m |")
        print("|---|---|---|---|")
        for w in OMEGAS:
            m = mean_trace(cfg, 1.5, w)
            speed = w * math.sqrt(1.5**2 - HEIGHT_M**2)
            print(f"| {w:g} | {speed:.2f} | {m:.3g} | {m / base:.2f} |")


if __name__ == "__main__":
    main()
