"""External constant-velocity Kalman predictor of the object (sec. III-C): p_T,k* over the horizon.

State [p_T, v_T] in the world frame (m, m/s) with white-acceleration noise of PSD
``predictor_accel_noise_m2_s3`` per axis. It fuses the same camera measurements as the
information filter (world-frame point p_C + R_w_c z with covariance R_w_c V R_w_c^T, inflated for
correlated frames as there), gated by the same chi-square threshold, and hands the OT-MPC the
predicted positions p_T,k* = p_T + k dt v_T.
Clocked by the caller: ``predict(dt_s)``, ``update(...)``, ``horizon(n_steps, dt_s)``.
"""

from __future__ import annotations

import numpy as np

from ..config.schema import ObjectEstimatorConfig
from .information_filter import ClockedEstimator, ObjectInformationFilter, information_weight, measurement_to_world


class ConstantVelocityPredictor(ClockedEstimator):
    """Constant-velocity Kalman filter on [p_T (m), v_T (m/s)] in the world frame."""

    def __init__(self, config: ObjectEstimatorConfig) -> None:
        self.accel_psd = config.predictor_accel_noise_m2_s3
        self.initial_vel_var = config.predictor_initial_vel_var_m2_s2
        self.noise_correlation_s = config.noise_correlation_s
        self.gate_chi2 = config.gate_chi2
        self.lost_timeout_s = config.lost_timeout_s
        self._x = np.zeros(6)
        self._P = np.eye(6)
        self.initialized = False
        self.time_since_update_s = 0.0

    @property
    def position_w_m(self) -> np.ndarray:
        return self._x[:3].copy()

    @property
    def velocity_w_m_s(self) -> np.ndarray:
        return self._x[3:].copy()

    @property
    def cov(self) -> np.ndarray:
        """6x6 covariance of [p (m), v (m/s)]."""
        return self._P.copy()

    def predict(self, dt_s: float) -> None:
        """Propagate the state and covariance by ``dt_s`` (s)."""
        if not self._advance(dt_s):
            return
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt_s
        q = self.accel_psd
        Qd = np.block(
            [
                [np.eye(3) * q * dt_s**3 / 3.0, np.eye(3) * q * dt_s**2 / 2.0],
                [np.eye(3) * q * dt_s**2 / 2.0, np.eye(3) * q * dt_s],
            ]
        )
        self._x = F @ self._x
        P = F @ self._P @ F.T + Qd
        self._P = 0.5 * (P + P.T)

    def update(self, z_cam: np.ndarray, V_cam: np.ndarray, R_w_c: np.ndarray, p_c_w: np.ndarray) -> bool:
        """Fuse one camera measurement (same arguments as the information filter); False if gated out."""
        p_meas, V_w = measurement_to_world(z_cam, V_cam, R_w_c, p_c_w)
        if self.lost:
            self._x = np.concatenate([p_meas, np.zeros(3)])
            self._P = np.zeros((6, 6))
            self._P[:3, :3] = V_w
            self._P[3:, 3:] = np.eye(3) * self.initial_vel_var
            self.initialized = True
            self.time_since_update_s = 0.0
            return True
        y = p_meas - self._x[:3]
        if float(y @ np.linalg.solve(self._P[:3, :3] + V_w, y)) > self.gate_chi2:
            return False
        w = information_weight(self.time_since_update_s, self.noise_correlation_s)  # correlated frames
        if w <= 0.0:  # no time since the last fused frame: no new information (as S += 0 M in the filter)
            return True
        V_w = V_w / w
        S = self._P[:3, :3] + V_w
        K = np.linalg.solve(S, self._P[:3, :]).T  # P H^T S^-1 with H = [I 0]
        self._x = self._x + K @ y
        IKH = np.eye(6)
        IKH[:, :3] -= K
        P = IKH @ self._P @ IKH.T + K @ V_w @ K.T  # Joseph form
        self._P = 0.5 * (P + P.T)
        self.time_since_update_s = 0.0
        return True

    def horizon(self, n_steps: int, dt_s: float) -> np.ndarray:
        """Predicted positions p_T,k* = p_T + k dt v_T for k = 0..n_steps, shape (n_steps + 1, 3) (m)."""
        if not self.initialized:
            raise RuntimeError("predictor not initialised: no measurement fused yet")
        k = np.arange(n_steps + 1)[:, None] * dt_s
        return self._x[:3] + k * self._x[3:]


def predict_object(filt: ObjectInformationFilter, predictor: ConstantVelocityPredictor, dt_s: float) -> None:
    """Advance both object estimators by ``dt_s`` (s): the filter's mean moves with the predictor's velocity
    (a known input to (7); none while the predictor is lost), so its process noise covers only that velocity's
    error, not the object's whole motion."""
    moving = predictor.initialized and not predictor.lost
    filt.predict(dt_s, predictor.velocity_w_m_s if moving else None)
    predictor.predict(dt_s)
