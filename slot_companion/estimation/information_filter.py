"""Time-continuous information filter (7) on the object position, A = 0 as inside the OT-MPC.

Model: p_T' = v + w, w ~ N(0, Q) with Q = q I (``process_noise_m2_s``, m^2/s) and v (m/s) a known input:
the constant-velocity predictor's velocity (:func:`~.predictor.predict_object`; 0 while it has none), so that
Q covers the error of that velocity, not the object's whole motion. (7) reads S' = -S Q S + M and
xi' = -S Q xi + S v + H^T V^-1 z. Between measurements (M = 0) the solution is closed-form: P = S^-1 grows
as P + Q dt and the mean x = S^-1 xi moves by v dt. The input leaves S alone, so the OT-MPC's S (A = 0)
is this filter's. A camera measurement
(5a) z (camera frame C, m) with covariance V (6) updates S += H^T V^-1 H, xi += H^T V^-1 (z + H p_C)
with H = R_W^C, i.e. an information-form fusion of the world-frame point p_C + R_w_c z with
covariance R_w_c V R_w_c^T.

Measurement errors of a camera are correlated over time (the same viewpoint gives the same bias),
so consecutive frames are not independent: with correlation time tau (``noise_correlation_s``) a
measurement taken dt after the previous accepted one carries the information w M with
w = min(1, dt / (2 tau)) (:func:`information_weight`), i.e. (7) with the information rate capped at
M / (2 tau), the paper's (24b) S += M dt with V read as a density. tau = 0 treats frames as white.

The filter is clocked by its caller: ``predict(dt_s)`` advances it, ``update(...)`` fuses one
measurement. Measurements whose innovation fails the chi-square gate are rejected (counted in
``rejected``); after ``lost_timeout_s`` without an accepted measurement the next one re-initialises.
Non-finite or malformed input raises :class:`EstimatorInputError` and leaves the state unchanged.
"""

from __future__ import annotations

import numpy as np

from ..config.schema import ObjectEstimatorConfig


class EstimatorInputError(ValueError):
    """A measurement, covariance, pose or time step was non-finite or malformed."""


def _checked(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise EstimatorInputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EstimatorInputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def measurement_to_world(
    z_cam: np.ndarray, V_cam: np.ndarray, R_w_c: np.ndarray, p_c_w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Camera measurement (z in C, m; V in C, m^2) -> (object position in W (m), its covariance in W (m^2)).

    ``R_w_c`` maps camera-frame vectors into the world; ``p_c_w`` is the camera position (m).
    Raises :class:`EstimatorInputError` for non-finite input or a V that is not symmetric positive definite.
    """
    z = _checked("z_cam", z_cam, (3,))
    V = _checked("V_cam", V_cam, (3, 3))
    R = _checked("R_w_c", R_w_c, (3, 3))
    p_c = _checked("p_c_w", p_c_w, (3,))
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise EstimatorInputError("R_w_c must be a rotation matrix")
    V = 0.5 * (V + V.T)
    if np.linalg.eigvalsh(V)[0] <= 0.0:
        raise EstimatorInputError("V_cam must be positive definite")
    return p_c + R @ z, R @ V @ R.T


def information_weight(dt_since_previous_s: float, noise_correlation_s: float) -> float:
    """Share w in (0, 1] of a measurement's information M it carries dt after the previous one (white if tau = 0)."""
    if noise_correlation_s <= 0.0:
        return 1.0
    return float(min(1.0, dt_since_previous_s / (2.0 * noise_correlation_s)))


def information_rate_hz(measurement_rate_hz: float, noise_correlation_s: float) -> float:
    """Effective independent measurements per second: the rate at which M accrues in (7) (1/s)."""
    if noise_correlation_s <= 0.0:
        return measurement_rate_hz
    return float(min(measurement_rate_hz, 1.0 / (2.0 * noise_correlation_s)))


class ClockedEstimator:
    """Shared clock of the object estimators: time since the last accepted measurement, and loss."""

    lost_timeout_s: float
    initialized: bool = False
    time_since_update_s: float = 0.0

    @property
    def lost(self) -> bool:
        """No accepted measurement for longer than ``lost_timeout_s`` (or never initialised)."""
        return not self.initialized or self.time_since_update_s > self.lost_timeout_s

    def _advance(self, dt_s: float) -> bool:
        """Advance the clock by ``dt_s`` (s); True when there is a state to propagate."""
        if not np.isfinite(dt_s) or dt_s < 0.0:
            raise EstimatorInputError(f"dt_s must be finite and >= 0, got {dt_s}")
        self.time_since_update_s += dt_s
        return self.initialized and dt_s > 0.0


class ObjectInformationFilter(ClockedEstimator):
    """Information filter (7) on the object position p_T in the world frame (m).

    State: information matrix S = P^-1 (m^-2) and information vector xi = S p_T (m^-1).
    Uninitialised until the first accepted measurement (or :meth:`initialize`).
    """

    def __init__(self, config: ObjectEstimatorConfig) -> None:
        self.q_m2_s = config.process_noise_m2_s
        self.initial_var_m2 = config.initial_var_m2
        self.noise_correlation_s = config.noise_correlation_s
        self.gate_chi2 = config.gate_chi2
        self.lost_timeout_s = config.lost_timeout_s
        self._S = np.zeros((3, 3))
        self._xi = np.zeros(3)
        self.initialized = False
        self.time_since_update_s = 0.0
        self.accepted = 0
        self.rejected = 0

    # ------------------------------------------------------------------ state
    @property
    def info_matrix(self) -> np.ndarray:
        """S = P^-1 (m^-2), world frame."""
        return self._S.copy()

    @property
    def info_vector(self) -> np.ndarray:
        """xi = S p_T (m^-1), world frame."""
        return self._xi.copy()

    @property
    def cov_w_m2(self) -> np.ndarray:
        """P = S^-1 (m^2), world frame."""
        self._require_initialized()
        return np.linalg.inv(self._S)

    @property
    def position_w_m(self) -> np.ndarray:
        """Estimated object position p_T = S^-1 xi (m), world frame."""
        self._require_initialized()
        return np.linalg.solve(self._S, self._xi)

    def _require_initialized(self) -> None:
        if not self.initialized:
            raise RuntimeError("object filter not initialised: no measurement fused yet")

    def initialize(self, p_w_m: np.ndarray, cov_w_m2: np.ndarray | None = None) -> None:
        """Start from a position (m) with covariance (m^2; default ``initial_var_m2`` I)."""
        p = _checked("p_w_m", p_w_m, (3,))
        P = np.eye(3) * self.initial_var_m2 if cov_w_m2 is None else _checked("cov_w_m2", cov_w_m2, (3, 3))
        S = np.linalg.inv(0.5 * (P + P.T))
        self._S, self._xi = S, S @ p
        self.initialized = True
        self.time_since_update_s = 0.0

    # ------------------------------------------------------------------ (7)
    def predict(self, dt_s: float, vel_w_m_s: np.ndarray | None = None) -> None:
        """Integrate (7) without measurements over ``dt_s`` (s): exactly P <- P + Q dt; the mean moves by
        ``vel_w_m_s`` dt (m/s, world; the predictor's velocity as a known input), or stays put without one."""
        if not self._advance(dt_s):
            return
        p = self.position_w_m
        if vel_w_m_s is not None:
            p = p + _checked("vel_w_m_s", vel_w_m_s, (3,)) * dt_s
        P = np.linalg.inv(self._S) + np.eye(3) * (self.q_m2_s * dt_s)
        S = np.linalg.inv(P)
        self._S = 0.5 * (S + S.T)
        self._xi = self._S @ p

    def innovation_nis(self, p_meas_w: np.ndarray, cov_meas_w: np.ndarray) -> float:
        """Normalised innovation squared of a world-frame position measurement (chi-square, 3 dof)."""
        y = p_meas_w - self.position_w_m
        return float(y @ np.linalg.solve(self.cov_w_m2 + cov_meas_w, y))

    def update(self, z_cam: np.ndarray, V_cam: np.ndarray, R_w_c: np.ndarray, p_c_w: np.ndarray) -> bool:
        """Fuse one measurement (5a): z, V in the camera frame C; camera-to-world ``R_w_c``; camera at ``p_c_w``.

        Returns True when fused, False when the chi-square gate rejected it. Raises
        :class:`EstimatorInputError` (state untouched) for non-finite or malformed input.
        """
        p_meas, V_w = measurement_to_world(z_cam, V_cam, R_w_c, p_c_w)
        M = np.linalg.inv(V_w)
        M = 0.5 * (M + M.T)
        if not self.lost:
            M = M * information_weight(self.time_since_update_s, self.noise_correlation_s)
        if self.lost:
            # (Re-)initialise from the measurement alone: S = M, xi = M p_meas.
            self._S, self._xi = M, M @ p_meas
            self.initialized = True
        elif self.innovation_nis(p_meas, V_w) > self.gate_chi2:
            self.rejected += 1
            return False
        else:
            self._S = self._S + M
            self._xi = self._xi + M @ p_meas
        self.time_since_update_s = 0.0
        self.accepted += 1
        return True
