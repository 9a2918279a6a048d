"""``eval calibrate``: measure the detector's range-bearing noise (e_rho, e_beta of (6)) on SITL views.

Views: the scenario's object seen from random camera poses of the flight envelope (range 1-4 m,
camera 0.8-2.5 m above the ground, the object anywhere in the image) rendered by the scenario's
camera with its error model (depth error, blur at a random tracking rate, pixel noise). Each view
is measured by the companion's detector, given the camera attitude the autopilot would report:
the true one perturbed by a draw of the scenario's attitude error (its stationary distribution).

Error of a view, in the estimated camera frame (what the filter (7) sees): ``e = z - R_est^T (p_T -
p_C)``; with ``b`` the unit bearing of the true relative position and ``r`` its range, the model
V = r^2 e_rho b b^T + r e_beta (I - b b^T) has the maximum-likelihood fit

    e_rho = mean((b . e)^2 / r^2),   e_beta = mean(|e - (b . e) b|^2 / (2 r)).

Fit on the even-numbered views, checked on the odd ones: the mean NEES e^T V^-1 e of the check
views against the chi-square band of 3 dof, and per 1 m range bin. Pure apart from the renderer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..geometry import rot_y, rot_z
from ..perception.frames import Frame, Intrinsics
from ..perception.object_detector import ObjectPerception

#: rad/s, per-axis std of the camera's angular rate during a view (motion blur): a tracking turn
TRACKING_RATE_STD_RAD_S = 0.3


@dataclass(frozen=True)
class Calibration:
    """Fitted e_rho, e_beta and the hold-out check."""

    scenario: str
    e_rho: float
    e_beta: float
    n_fit: int
    n_check: int
    misses: int
    nees_mean: float
    nees_band: tuple[float, float]
    nees_by_range: dict  # "1-2 m" -> mean NEES
    detector_only: dict  # the same fit without the attitude error: {"e_rho", "e_beta"}

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "e_rho": self.e_rho, "e_beta": self.e_beta, "n_fit": self.n_fit,
                "n_check": self.n_check, "misses": self.misses, "nees_mean": round(self.nees_mean, 3),
                "nees_band_95": [round(x, 3) for x in self.nees_band], "nees_by_range": self.nees_by_range,
                "detector_only": self.detector_only}  # fmt: skip

    def overlay_yaml(self, command: str) -> str:
        """The YAML overlay with these values and how they were made."""
        lo, hi = self.nees_band
        return (
            f"# Range-bearing noise of the SITL camera + detector, measured by `{command}`\n"
            f"# on {self.n_fit} views (fit) of scenario {self.scenario}; hold-out NEES {self.nees_mean:.2f} over "
            f"{self.n_check} views\n# (95 % band {lo:.2f}-{hi:.2f}). It includes the autopilot's attitude error, as "
            f"the filter sees it;\n# the detector alone: e_rho {self.detector_only['e_rho']:.3g}, e_beta "
            f"{self.detector_only['e_beta']:.3g}.\n"
            "sensor_model:\n"
            f"  e_rho: {self.e_rho:.4g}                 # range variance = r^2 e_rho [measured: see above]\n"
            f"  e_beta: {self.e_beta:.4g}                # lateral variance = r e_beta (m^2 at r m) [measured]\n"
        )


def flight_envelope_views(n: int, rng: np.random.Generator) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """n camera poses (range_m, unit vector object -> camera, R_w_c): object at 1-4 m, anywhere in the
    image, camera 0.8-2.5 m above the ground."""
    out = []
    while len(out) < n:
        r, alt = rng.uniform(1.0, 4.0), rng.uniform(0.8, 2.5)
        if alt - 0.1 >= r:
            continue
        el, az = math.asin((alt - 0.1) / r), rng.uniform(-math.pi, math.pi)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        du, dv = rng.uniform(-0.45, 0.45), rng.uniform(-0.32, 0.32)  # object off the optical axis
        out.append((r, d, rot_z(az + math.pi) @ rot_y(el) @ rot_z(du) @ rot_y(dv)))
    return out


def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + math.sin(th) / th * W + (1.0 - math.cos(th)) / th**2 * (W @ W)


def measure_views(config: Config, scenario, seeds: int = 3, views_per_seed: int = 300):
    """[(z_true_est (3,), z (3,), z_true (3,), r_m)] over the views, and the number of misses.

    ``z_true_est``: the true relative position in the estimated camera frame; ``z_true``: in the true one.
    """
    from sitl.scenario import Scenario, load_scenario  # evaluation only

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    perc = ObjectPerception.from_config(config)
    cs = sc.camera
    intr = Intrinsics(cs.fx_px, cs.fy_px, cs.cx_px, cs.cy_px, cs.width_px, cs.height_px)
    att = sc.errors.attitude
    p_t = sc.robot.position_w_m(0.0)
    rows, misses = [], 0
    for seed in range(seeds):
        cam = sc.make_camera(np.random.default_rng([sc.seed, 100 + seed]))
        rng = np.random.default_rng([seed, 7])
        for r, d, R in flight_envelope_views(views_per_seed, rng):
            p_c = p_t + r * d
            omega = rng.normal(0.0, TRACKING_RATE_STD_RAD_S, 3)
            rgb, depth = cam.render(p_c, R, 0.0, omega)
            d_att = np.zeros(3) if att is None else rng.normal(0.0, 1.0, 3) * np.array(
                [att.tilt_std_rad, att.tilt_std_rad, att.yaw_std_rad])  # fmt: skip
            R_est = _so3_exp(d_att) @ R
            perc.detector.reset()  # independent views
            m = perc.measure(Frame(0.0, intr, rgb, depth), R_est)
            if m is None:
                misses += 1
                continue
            rows.append((R_est.T @ (p_t - p_c), np.asarray(m.z_c_m, float), R.T @ (p_t - p_c), r))
    return rows, misses


def fit(rows, truth_index: int = 0) -> tuple[float, float]:
    """ML (e_rho, e_beta) of V (6) from [(z_true_est, z, z_true, r)] (``truth_index`` 2: detector only)."""
    er, eb = [], []
    for row in rows:
        zt, z = row[truth_index], row[1]
        r = float(np.linalg.norm(zt))
        b = zt / r
        e = z - zt
        along = float(b @ e)
        er.append(along**2 / r**2)
        eb.append(float(np.sum((e - along * b) ** 2)) / (2.0 * r))
    return float(np.mean(er)), float(np.mean(eb))


def nees(rows, e_rho: float, e_beta: float) -> np.ndarray:
    """NEES e^T V^-1 e of each view with V (6) at its true range."""
    from ..estimation.measurement import covariance_from_relative

    out = []
    for zt, z, _, _ in rows:
        V = covariance_from_relative(zt, e_rho, e_beta)
        e = z - zt
        out.append(float(e @ np.linalg.solve(V, e)))
    return np.asarray(out)


def chi2_mean_band(dof: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Two-sided 95 % band of the mean of n chi-square(dof) values (Wilson-Hilferty)."""
    k = dof * n
    lo = k * (1 - 2 / (9 * k) - z * math.sqrt(2 / (9 * k))) ** 3
    hi = k * (1 - 2 / (9 * k) + z * math.sqrt(2 / (9 * k))) ** 3
    return lo / n, hi / n


def calibrate(config: Config, scenario, seeds: int = 3, views_per_seed: int = 300) -> Calibration:
    """Fit e_rho, e_beta on half of ``seeds`` x ``views_per_seed`` views; check NEES on the other half."""
    from sitl.scenario import Scenario, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    rows, misses = measure_views(config, sc, seeds, views_per_seed)
    if len(rows) < 20:
        raise ValueError(f"only {len(rows)} detections in {seeds * views_per_seed} views: cannot calibrate")
    fit_rows, check_rows = rows[0::2], rows[1::2]
    e_rho, e_beta = fit(fit_rows)
    det_rho, det_beta = fit(fit_rows, truth_index=2)
    n = nees(check_rows, e_rho, e_beta)
    rng_m = np.array([row[3] for row in check_rows])
    by_range = {}
    for r0 in (1.0, 2.0, 3.0):
        sel = (rng_m >= r0) & (rng_m < r0 + 1.0)
        by_range[f"{r0:.0f}-{r0 + 1:.0f} m"] = round(float(n[sel].mean()), 3) if sel.any() else None
    return Calibration(sc.name, float(f"{e_rho:.4g}"), float(f"{e_beta:.4g}"), len(fit_rows), len(check_rows),
                       misses, float(n.mean()), chi2_mean_band(3, len(check_rows)), by_range,
                       {"e_rho": float(f"{det_rho:.4g}"), "e_beta": float(f"{det_beta:.4g}")})  # fmt: skip
