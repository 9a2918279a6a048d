"""Visual-inertial odometry: an error-state EKF on the IMU, updated by keyframe-relative RGB-D poses.

Method (loosely coupled, with stochastic cloning):

- **Propagation** at the IMU rate (>= 200 Hz): gyro (rad/s) and specific force (m/s^2), body
  FLU, integrated on the nominal state (p_w, v_w, R_wb, gyro bias b_g, accel bias b_a) with the
  trapezoid of consecutive samples; the 15-dim error state [dp (m), dv (m/s), dtheta (rad, world
  frame, R = exp(dtheta) R_hat), db_g (rad/s), db_a (m/s^2)] with the IMU's white-noise
  densities and bias random walks. World ENU, gravity -g e3.
- **Clone**: at every keyframe of the front end (:class:`RgbdFrontEnd`) the camera pose
  (p_c = p_b, eq. (2); R_w_c = R_wb R_b_c with the gimbal rotation given with the frame) is
  copied into the state with its covariance and cross-covariances (6 more error states).
- **Update**: every tracked frame measures the current camera pose in the keyframe camera frame
  (PnP with the keyframe's depth, the object's boxes excluded) with the PnP least-squares
  covariance, scaled by ``vision_cov_scale`` and floored; a chi-square gate rejects outliers. A refused
  measurement adds its position residual's outer product (world frame) to the position covariance: the
  estimate or the measurement is wrong, and the filter cannot tell which, so its reported error covers both.
  The relative pose observes velocity, tilt (through gravity) and the biases; the global
  position and yaw stay unobservable and drift with the keyframe chain, as they must.
- **Initialization**: from the first still ``init_still_s`` of IMU samples (gyro and accel
  spread below thresholds): roll / pitch from the mean specific force, gyro bias from the mean
  gyro; position and yaw are the ones given (the takeoff point and heading define the frame).
  :meth:`VisualInertialOdometry.initialize` sets the state explicitly instead.
- **Lost / recovery**: lost = the last frame gave no accepted measurement (or no frame for
  ``frame_timeout_s``); the filter keeps propagating on the IMU and its covariance grows. The
  next frame with corners becomes a keyframe cloned at the propagated state: tracking resumes
  from there without a jump (nothing is reset in the estimate), and ``reset_counter`` counts
  these re-anchors (ODOMETRY.reset_counter: the vision frame moved against the world).

Bad input: a non-finite or out-of-order IMU sample is rejected (``imu`` returns False and
``n_rejected_imu`` counts it); a frame without depth raises ValueError; a frame older than the
state by more than ``frame_max_lag_s`` is ignored; a measurement whose innovation matrix is not
finite / invertible is skipped. The core is pure: time comes with the inputs.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import cv2
import numpy as np

from ..geometry import is_rotation, quat_to_rot, rot_to_quat, rot_z, skew
from ..perception.features import Box
from ..perception.frames import Frame
from .rgbd_frontend import FrontEndResult, RgbdFrontEnd, VoParams

N_ERR = 15  # [p, v, theta, b_g, b_a]
N_AUG = 21  # + keyframe camera clone [p_k, theta_k]
_P, _V, _TH, _BG, _BA, _CP, _CTH = (slice(3 * i, 3 * i + 3) for i in range(7))
_POSE = np.r_[0:3, 6:9]


def _exp(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def _log(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, float))[0].reshape(3)


@dataclass(frozen=True)
class VioParams:
    """Parameters of :class:`VisualInertialOdometry`: the ``vio`` config group (units, sources and
    reasons in default.yaml), ``gravity_m_s2`` from ``vehicle``, the front end's ``vo`` from
    ``perception`` / ``camera``. No defaults here: build it with :meth:`from_config`.

    IMU noise: continuous-time white-noise densities and bias random walks, body FLU.
    """

    gyro_noise_density_rad_s_rthz: float  # rad/s/sqrt(Hz)
    gyro_bias_walk_rad_s2_rthz: float  # rad/s^2/sqrt(Hz)
    accel_noise_density_m_s2_rthz: float  # m/s^2/sqrt(Hz)
    accel_bias_walk_m_s3_rthz: float  # m/s^3/sqrt(Hz)
    gravity_m_s2: float  # m/s^2
    init_still_s: float  # s of still IMU used to initialize
    init_still_gyro_std_rad_s: float  # max per-axis gyro std over the still window (rad/s)
    init_still_accel_std_m_s2: float  # max per-axis accel std over the still window (m/s^2)
    init_pos_std_m: float  # the start point defines the frame
    init_vel_std_m_s: float
    init_yaw_std_rad: float  # the start heading defines the frame
    init_accel_bias_std_m_s2: float  # unobservable while still: becomes tilt uncertainty
    init_gyro_bias_std_rad_s: float
    keyframe_max_travel_m: float  # new keyframe after this travel (m): bounds the KLT drift per keyframe
    vision_cov_scale: float  # PnP covariance multiplier: landmark depth + KLT errors the PnP model omits
    vision_pos_std_floor_m: float
    vision_pos_std_per_m: float  # KLT drift: relative-position std per m travelled from the keyframe
    vision_rot_std_floor_rad: float
    vision_rot_std_per_m: float  # rad per m travelled from the keyframe
    gate_chi2: float  # 6-dof innovation gate
    frame_max_lag_s: float  # a frame older than the state by more is ignored (s)
    frame_timeout_s: float  # no frame for this long = lost (s)
    max_imu_dt_s: float  # a longer IMU gap is bridged with the last sample held, and flagged (s)
    gap_accel_std_m_s2: float  # the held sample's acceleration error over such a gap (1 sigma, m/s^2)
    gap_gyro_std_rad_s: float  # and its rate error (1 sigma, rad/s)
    vo: VoParams  # the RGB-D front end's

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "vo" and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"vio.{f.name} must be finite and >= 0, got {v!r}")
        if self.init_still_s <= 0 or self.gravity_m_s2 <= 0 or self.vision_cov_scale <= 0:
            raise ValueError("vio.init_still_s, gravity_m_s2 and vision_cov_scale must be > 0")

    @classmethod
    def from_config(cls, cfg) -> VioParams:
        """From a full :class:`slot_companion.config.Config`: ``vio``, ``vehicle.gravity_m_s2``, the VO front end."""
        kw = {f.name: getattr(cfg.vio, f.name) for f in fields(cls) if f.name not in ("gravity_m_s2", "vo")}
        return cls(**kw, gravity_m_s2=cfg.vehicle.gravity_m_s2, vo=VoParams.from_config(cfg))


@dataclass(frozen=True)
class VioEstimate:
    """One estimate at ``t_s`` (s).

    ``p_w_m`` body (= camera, eq. (2)) position, world ENU; ``v_w_m_s`` world velocity; ``q_wb``
    body FLU to world (w, x, y, z); ``gyro_bias_rad_s`` / ``accel_bias_m_s2`` body FLU;
    ``cov_15`` error-state covariance [p (m), v (m/s), theta (rad, world), b_g, b_a];
    ``lost`` no accepted vision measurement at the last frame (IMU only); ``reset_counter``
    re-anchors after a loss; ``n_inliers`` PnP inliers of the last frame; ``keyframe_id``;
    ``quality_pct`` 0..100 (0 when lost); ``landmarks_w_m`` inlier landmarks of the last
    frame in the world (m); ``coast_s`` s the IMU alone has carried the estimate since the last accepted
    vision measurement (or the initialization; 0 when not lost).
    """

    t_s: float
    p_w_m: np.ndarray
    v_w_m_s: np.ndarray
    q_wb: np.ndarray
    gyro_bias_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    cov_15: np.ndarray
    lost: bool
    reset_counter: int
    n_inliers: int
    keyframe_id: int
    quality_pct: int
    landmarks_w_m: np.ndarray = field(repr=False)
    coast_s: float = 0.0

    @property
    def R_w_b(self) -> np.ndarray:
        return quat_to_rot(self.q_wb)

    @property
    def cov_pose_6(self) -> np.ndarray:
        """6x6 covariance of [position (m), world rotation (rad)], the order of ``VoEstimate.cov_6``."""
        return self.cov_15[np.ix_(_POSE, _POSE)]

    @property
    def cov_v(self) -> np.ndarray:
        return self.cov_15[_V, _V]


class VisualInertialOdometry:
    """ESKF visual-inertial odometry. Feed :meth:`imu` samples and :meth:`frame` frames in time order."""

    def __init__(self, params: VioParams, p0_w_m=(0.0, 0.0, 0.0), yaw0_rad: float = 0.0) -> None:
        """``p0_w_m`` / ``yaw0_rad``: position (m, world ENU) and heading (rad) the still initialization takes."""
        self.params = params
        self.front = RgbdFrontEnd(self.params.vo, self.params.keyframe_max_travel_m)
        prm = self.params
        self._q_psd = np.repeat([0.0, prm.accel_noise_density_m_s2_rthz, prm.gyro_noise_density_rad_s_rthz,
                                 prm.gyro_bias_walk_rad_s2_rthz, prm.accel_bias_walk_m_s3_rthz], 3) ** 2  # fmt: skip
        self._p0 = np.asarray(p0_w_m, float).reshape(3).copy()
        self._yaw0 = float(yaw0_rad)
        self._still: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self.initialized = False
        self.reset_counter = 0
        self.n_rejected_imu = 0
        self.n_rejected_frames = 0
        self.n_gated = 0
        self.n_imu_gaps = 0
        self._t = -math.inf
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._lost = True
        self._anchored = False  # a keyframe clone exists
        self._n_anchors = 0  # keyframes cloned since initialization
        self._t_frame = -math.inf
        self._t_fix = -math.inf  # time of the last accepted vision measurement, or of the initialization (s)
        self._t_imu = -math.inf  # time of the last IMU sample fed (s)
        self._n_inl = 0
        self._landmarks_w = np.zeros((0, 3))

    @classmethod
    def from_config(cls, cfg, p0_w_m=(0.0, 0.0, 0.0), yaw0_rad: float = 0.0) -> VisualInertialOdometry:
        return cls(VioParams.from_config(cfg), p0_w_m, yaw0_rad)

    # ------------------------------------------------------------------------------ state
    def initialize(
        self, t_s: float, p_w_m, q_wb, v_w_m_s=(0.0, 0.0, 0.0), gyro_bias_rad_s=(0.0, 0.0, 0.0),
        accel_bias_m_s2=(0.0, 0.0, 0.0), cov_15: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        """Set the state explicitly (e.g. in the air); ``cov_15`` defaults to the ``init_*`` stds."""
        prm = self.params
        self._t = self._t_imu = self._t_fix = float(t_s)
        self._p = np.asarray(p_w_m, float).reshape(3).copy()
        self._v = np.asarray(v_w_m_s, float).reshape(3).copy()
        self._R = quat_to_rot(np.asarray(q_wb, float))
        self._bg = np.asarray(gyro_bias_rad_s, float).reshape(3).copy()
        self._ba = np.asarray(accel_bias_m_s2, float).reshape(3).copy()
        if cov_15 is None:
            tilt = max(prm.init_accel_bias_std_m_s2 / prm.gravity_m_s2, 1e-4)
            d = np.r_[[prm.init_pos_std_m] * 3, [prm.init_vel_std_m_s] * 3, tilt, tilt, prm.init_yaw_std_rad,
                      [prm.init_gyro_bias_std_rad_s] * 3, [prm.init_accel_bias_std_m_s2] * 3]  # fmt: skip
            cov_15 = np.diag(d**2)
        cov_15 = np.asarray(cov_15, float)
        if cov_15.shape != (N_ERR, N_ERR) or not np.all(np.isfinite(cov_15)):
            raise ValueError("cov_15 must be a finite 15x15 matrix")
        self._P = np.zeros((N_AUG, N_AUG))
        self._P[:N_ERR, :N_ERR] = cov_15
        self._clone_now(np.eye(3))
        self._anchored = False
        self._n_anchors = 0
        self.front.reset()
        self.initialized = True
        self._lost = True

    @property
    def lost(self) -> bool:
        return self._lost or self._t - self._t_frame > self.params.frame_timeout_s

    def estimate(self) -> VioEstimate | None:
        """The current estimate (at the newest input's time), or None before initialization."""
        if not self.initialized:
            return None
        P = 0.5 * (self._P[:N_ERR, :N_ERR] + self._P[:N_ERR, :N_ERR].T)
        lost = self.lost
        q = 0 if lost else int(100.0 * min(1.0, self._n_inl / (2.0 * self.params.vo.keyframe_min_tracked)))
        return VioEstimate(
            t_s=self._t, p_w_m=self._p.copy(), v_w_m_s=self._v.copy(), q_wb=rot_to_quat(self._R),
            gyro_bias_rad_s=self._bg.copy(), accel_bias_m_s2=self._ba.copy(), cov_15=P, lost=lost,
            reset_counter=self.reset_counter, n_inliers=0 if lost else self._n_inl,
            keyframe_id=self.front.keyframe_id, quality_pct=q, landmarks_w_m=self._landmarks_w,
            coast_s=max(0.0, self._t - self._t_fix) if lost else 0.0,
        )  # fmt: skip

    # ------------------------------------------------------------------------------ IMU
    def imu(self, t_s: float, gyro_b_rad_s, accel_b_m_s2) -> bool:
        """One IMU sample at ``t_s`` (s): gyro (rad/s) and specific force (m/s^2), body FLU.

        Returns False (and counts it) for a non-finite or out-of-order sample, which is dropped.
        """
        g = np.asarray(gyro_b_rad_s, float).reshape(-1)
        a = np.asarray(accel_b_m_s2, float).reshape(-1)
        if g.shape != (3,) or a.shape != (3,):
            raise ValueError(f"IMU gyro and accel must have 3 components, got {g.shape} and {a.shape}")
        t = float(t_s)
        if not (math.isfinite(t) and np.all(np.isfinite(g)) and np.all(np.isfinite(a))) or t < self._t:
            self.n_rejected_imu += 1
            return False
        if not self.initialized:
            self._t = t
            self._init_from_still(t, g, a)
            return True
        if self._last is None:
            self._last = (g, a)
        dt = t - self._t
        if dt > self.params.max_imu_dt_s:
            self.n_imu_gaps += 1
            self._propagate(self._last[0], self._last[1], dt - self.params.max_imu_dt_s, held=True)
            dt = t - self._t
        self._propagate(0.5 * (g + self._last[0]), 0.5 * (a + self._last[1]), dt)
        self._last = (g, a)
        self._t_imu = t
        return True

    def _init_from_still(self, t: float, g: np.ndarray, a: np.ndarray) -> None:
        prm = self.params
        self._still.append((t, g, a))
        if t - self._still[0][0] < prm.init_still_s:
            return
        G = np.array([s[1] for s in self._still])
        A = np.array([s[2] for s in self._still])
        still = G.std(axis=0).max() <= prm.init_still_gyro_std_rad_s
        still = still and A.std(axis=0).max() <= prm.init_still_accel_std_m_s2
        f = A.mean(axis=0)
        if not still or abs(np.linalg.norm(f) - prm.gravity_m_s2) > 0.5:
            self._still.popleft()
            return
        # R_wb^T e3 = f / |f| (specific force at rest is +g up); heading = yaw0
        z_b = f / np.linalg.norm(f)
        y_tmp = np.cross(z_b, [1.0, 0.0, 0.0])
        if np.linalg.norm(y_tmp) < 1e-6:
            y_tmp = np.cross(z_b, [0.0, 1.0, 0.0])
        y_tmp /= np.linalg.norm(y_tmp)
        x_tmp = np.cross(y_tmp, z_b)
        R_bw = np.stack([x_tmp, y_tmp, z_b], axis=1)  # columns: world axes in the body
        R_wb = R_bw.T
        fwd = R_wb[:, 0]
        yaw_now = math.atan2(fwd[1], fwd[0])
        R_wb = rot_z(self._yaw0 - yaw_now) @ R_wb
        bg_std = max(prm.gyro_noise_density_rad_s_rthz / math.sqrt(max(t - self._still[0][0], 1e-3)),
                     prm.gyro_bias_walk_rad_s2_rthz * math.sqrt(prm.init_still_s), 1e-5)  # fmt: skip
        tilt = max(prm.init_accel_bias_std_m_s2 / prm.gravity_m_s2, 1e-4)
        d = np.r_[[prm.init_pos_std_m] * 3, [prm.init_vel_std_m_s] * 3, tilt, tilt, prm.init_yaw_std_rad,
                  [bg_std] * 3, [prm.init_accel_bias_std_m_s2] * 3]  # fmt: skip
        self.initialize(t, self._p0, rot_to_quat(R_wb), gyro_bias_rad_s=G.mean(axis=0), cov_15=np.diag(d**2))
        self._last = (G[-1], A[-1])
        self._still.clear()

    def _propagate(self, w_m: np.ndarray, f_m: np.ndarray, dt: float, held: bool = False) -> None:
        """Propagate by ``dt`` (s) on the body rate ``w_m`` and specific force ``f_m``. ``held``: a sample held
        across an IMU gap, whose error (``gap_*_std``, constant over the gap) enters the covariance, so that
        vision, not the stale sample, decides the state after a dropout."""
        if dt <= 0:
            return
        prm = self.params
        w = w_m - self._bg
        f = f_m - self._ba
        R = self._R
        a_w = R @ f + np.array([0.0, 0.0, -prm.gravity_m_s2])
        R_new = R @ _exp(w * dt)
        self._p = self._p + self._v * dt + 0.5 * a_w * dt * dt
        self._v = self._v + a_w * dt
        Rf = skew(R @ f)
        F = np.eye(N_ERR)
        F[_P, _V] = np.eye(3) * dt
        F[_P, _TH] = -0.5 * Rf * dt * dt
        F[_P, _BA] = -0.5 * R * dt * dt
        F[_V, _TH] = -Rf * dt
        F[_V, _BA] = -R * dt
        F[_TH, _BG] = -R * dt
        P = self._P
        Pee = F @ P[:N_ERR, :N_ERR] @ F.T
        Pec = F @ P[:N_ERR, N_ERR:]
        Pee[np.diag_indices(N_ERR)] += self._q_psd * dt
        if held:  # a constant unknown acceleration and rate over the gap
            sa2, I3 = prm.gap_accel_std_m_s2**2 * np.eye(3), np.eye(3)
            Pee[_P, _P] += 0.25 * dt**4 * sa2
            Pee[_P, _V] += 0.5 * dt**3 * sa2
            Pee[_V, _P] += 0.5 * dt**3 * sa2
            Pee[_V, _V] += dt**2 * sa2
            Pee[_TH, _TH] += (prm.gap_gyro_std_rad_s * dt) ** 2 * I3
        P[:N_ERR, :N_ERR] = Pee
        P[:N_ERR, N_ERR:] = Pec
        P[N_ERR:, :N_ERR] = Pec.T
        U, _, Vt = np.linalg.svd(R_new)
        self._R = U @ Vt
        self._t += dt

    # ------------------------------------------------------------------------------ frames
    def frame(self, frame: Frame, R_b_c: np.ndarray, exclude_boxes: Sequence[Box] = ()) -> VioEstimate | None:
        """One RGB-D frame taken at ``frame.t_s`` with the camera at ``R_b_c`` (paper camera to body FLU,
        the gimbal rotation at the frame time). ``exclude_boxes``: image regions of moving objects.

        Feed the IMU up to the frame time first; the state is propagated to ``frame.t_s`` with the
        last IMU sample held. Returns the estimate after the frame (None before initialization).
        """
        if frame.depth_mm is None:
            raise ValueError("visual-inertial odometry needs depth (an RGB-D frame)")
        R_b_c = np.asarray(R_b_c, float)
        if R_b_c.shape != (3, 3) or not np.all(np.isfinite(R_b_c)) or not is_rotation(R_b_c, 1e-3):
            raise ValueError("R_b_c must be a finite 3x3 rotation matrix (camera to body)")
        if not self.initialized:
            return None
        if frame.t_s < self._t - self.params.frame_max_lag_s or not math.isfinite(frame.t_s):
            self.n_rejected_frames += 1
            return self.estimate()
        if frame.t_s > self._t and self._last is not None:  # the last sample held; beyond max_imu_dt_s, a gap
            split = min(frame.t_s, max(self._t, self._t_imu + self.params.max_imu_dt_s))
            before, gap = split - self._t, frame.t_s - split
            self._propagate(self._last[0], self._last[1], before)
            self._propagate(self._last[0], self._last[1], gap, held=True)
        self._t_frame = max(frame.t_s, self._t_frame)
        res = self.front.step(frame, exclude_boxes)
        accepted = res.tracked and self._anchored and self._update(res, R_b_c)
        if res.tracked and not accepted:  # gated / inconsistent: start over from a new keyframe
            self.front.reset()
            res = self.front.step(frame, exclude_boxes)
        if res.new_keyframe:
            if not accepted and self._n_anchors > 0:
                self.reset_counter += 1  # re-anchored after a loss
            self._clone_now(R_b_c)
            self._anchored = True
            self._n_anchors += 1
        if not self.front.has_keyframe:
            self._anchored = False
        self._lost = not accepted
        if accepted:
            self._t_fix = max(self._t_fix, frame.t_s)
        self._n_inl = res.n_inliers if accepted else 0
        R_wc = self._R @ R_b_c
        self._landmarks_w = res.landmarks_c_m @ R_wc.T + self._p if accepted else np.zeros((0, 3))
        return self.estimate()

    def _clone_now(self, R_b_c: np.ndarray) -> None:
        """Copy the current camera pose (and its covariance) into the keyframe clone."""
        self._kp = self._p.copy()
        self._kR = self._R @ R_b_c
        P = self._P
        P[N_ERR:, :] = 0.0
        P[:, N_ERR:] = 0.0
        P[N_ERR:, :N_ERR] = P[_POSE, :N_ERR]
        P[:N_ERR, N_ERR:] = P[:N_ERR, _POSE]
        P[N_ERR:, N_ERR:] = P[np.ix_(_POSE, _POSE)]

    def _update(self, res: FrontEndResult, R_b_c: np.ndarray) -> bool:
        """EKF update with the keyframe-relative camera pose; False if skipped (gate, numerics)."""
        prm = self.params
        RkT = self._kR.T
        d = self._p - self._kp
        R_c = self._R @ R_b_c
        r = np.empty(6)
        r[:3] = res.p_k_c_m - RkT @ d
        r[3:] = _log(res.R_k_c @ (RkT @ R_c).T)
        H = np.zeros((6, N_AUG))
        H[0:3, _P] = RkT
        H[0:3, _CP] = -RkT
        H[0:3, _CTH] = RkT @ skew(d)
        H[3:6, _TH] = RkT
        H[3:6, _CTH] = -RkT
        Rn = prm.vision_cov_scale * res.cov_6
        travel = float(np.linalg.norm(res.p_k_c_m))
        Rn[np.diag_indices(3)] += prm.vision_pos_std_floor_m**2 + (prm.vision_pos_std_per_m * travel) ** 2
        Rn[3:, 3:][np.diag_indices(3)] += prm.vision_rot_std_floor_rad**2 + (prm.vision_rot_std_per_m * travel) ** 2
        P = self._P
        PHt = P @ H.T
        S = H @ PHt + Rn
        if not np.all(np.isfinite(S)):
            return False
        try:
            S_inv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False
        m2 = float(r @ S_inv @ r)
        if not math.isfinite(m2) or m2 > prm.gate_chi2:
            self.n_gated += 1
            if math.isfinite(m2):  # the estimate may be as far off as the refused measurement puts it
                e_w = self._kR @ r[:3]  # world m: the camera's measured minus estimated position
                P[_P, _P] += np.outer(e_w, e_w)
            return False
        K = PHt @ S_inv
        dx = K @ r
        IKH = np.eye(N_AUG) - K @ H
        P_new = IKH @ P @ IKH.T + K @ Rn @ K.T
        if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(P_new))):
            return False
        self._P = 0.5 * (P_new + P_new.T)
        self._p = self._p + dx[_P]
        self._v = self._v + dx[_V]
        self._R = _exp(dx[_TH]) @ self._R
        self._bg = self._bg + dx[_BG]
        self._ba = self._ba + dx[_BA]
        self._kp = self._kp + dx[_CP]
        self._kR = _exp(dx[_CTH]) @ self._kR
        return True
