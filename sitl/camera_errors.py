"""Camera error model of the SITL: depth error, image blur, pixel noise, frame latency, attitude-estimate error.

Entry points::

    errors = CameraErrors.l515()                  # the documented L515-like model, every source on
    errors = CameraErrors.off()                   # exact frames (depth rounded to whole mm), no delay
    errors = CameraErrors.legacy(spec)            # the model before issue 11 (CameraSpec noise only)
    delay = FrameDelay(errors.latency, rng)       # capture -> delivery queue
    delay.push(t_capture_s, rgb, depth_mm); delay.pop_due(t_now_s) -> [DeliveredFrame, ...]
    att = AttitudeErrorProcess(errors.attitude, rng); att.step(dt_s) -> rotation vector (world, rad)

Every source is a pure model plus the ``numpy.random.Generator`` it is given (never the global RNG);
``None`` for a source means off, and an off source draws nothing, so the other sources' samples do
not change when one is switched off.

Sources (the numbers and where they come from are in ``docs/sitl.md``):

- :class:`DepthError`: per pixel ``z_meas = z (1 + bias_per_m) + (std0_m + std_per_m z + std_per_m2 z^2) n``,
  n ~ N(0, 1) independent per pixel and frame, z the depth along the optical axis (m); then rounded
  to whole mm and invalid outside the camera's depth range.
- :class:`BlurError`: Gaussian defocus (std ``defocus_sigma_px``) and motion blur: the image
  averaged over the exposure ``exposure_s`` while the camera turns at its angular rate (pure
  rotation, exact homographies ``K exp(-[w] tau) K^-1``, averaged over 2^k samples by repeated
  doubling (k warps, not 2^k); translation blur is negligible at these ranges and speeds and is
  not modelled).
- pixel noise: additive Gaussian, std ``pixel_noise_std_dn`` (0..255 scale) per channel, saturated.
- :class:`LatencyError`: a frame captured at t is delivered at t + L, L uniform in
  ``[mean_s - jitter_s, mean_s + jitter_s]``, never before the previous frame (in order); its
  timestamp stays the capture time.
- :class:`AttitudeError`: the autopilot's attitude estimate is ``R_est = Exp(d) R_true`` with d a
  world-frame rotation vector (ENU: x, y = tilt, z = heading), each component a first-order
  Gauss-Markov process of stationary std (``tilt_std_rad``, ``tilt_std_rad``, ``yaw_std_rad``) and
  correlation time ``tau_s``, started from its stationary distribution.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np


def _check(ok: bool, key: str, value, rule: str) -> None:
    if not ok:
        raise ValueError(f"{key} must be {rule}, got {value!r}")


def _nonneg(obj, *keys: str) -> None:
    for k in keys:
        v = getattr(obj, k)
        _check(isinstance(v, int | float) and math.isfinite(v) and v >= 0, k, v, "a finite number >= 0")


@dataclass(frozen=True)
class DepthError:
    """Depth error growing with depth z: std ``std0_m + std_per_m z + std_per_m2 z^2``, bias ``bias_per_m z`` (m)."""

    std0_m: float = 0.0023  # m
    std_per_m: float = 0.0  # m of std per m of depth
    std_per_m2: float = 0.00016  # m of std per m^2 of depth
    bias_per_m: float = 0.0015  # m of bias per m of depth (> 0: reads long)

    def __post_init__(self) -> None:
        _nonneg(self, "std0_m", "std_per_m", "std_per_m2")
        _check(math.isfinite(self.bias_per_m) and abs(self.bias_per_m) < 0.1, "bias_per_m", self.bias_per_m,
               "finite, |bias_per_m| < 0.1")  # fmt: skip

    def std_m(self, z_m):
        """Std of the depth error at depth z_m (m)."""
        z = np.asarray(z_m, dtype=float)
        return self.std0_m + self.std_per_m * z + self.std_per_m2 * z * z

    def bias_m(self, z_m):
        """Mean depth error at depth z_m (m)."""
        return self.bias_per_m * np.asarray(z_m, dtype=float)


@dataclass(frozen=True)
class BlurError:
    """Gaussian defocus std (px, 0 = none) and the exposure time (s) over which rotation smears the image."""

    defocus_sigma_px: float = 0.5
    exposure_s: float = 0.008
    max_samples: int = 16  # motion blur: at most this many samples over the exposure (a power of two, >= 2)

    def __post_init__(self) -> None:
        _nonneg(self, "defocus_sigma_px", "exposure_s")
        _check(self.defocus_sigma_px <= 10, "defocus_sigma_px", self.defocus_sigma_px, "<= 10 px")
        _check(self.exposure_s <= 0.1, "exposure_s", self.exposure_s, "<= 0.1 s")
        ok = isinstance(self.max_samples, int) and 2 <= self.max_samples <= 64
        _check(ok and self.max_samples & (self.max_samples - 1) == 0, "max_samples", self.max_samples,
               "a power of two in [2, 64]")  # fmt: skip


@dataclass(frozen=True)
class LatencyError:
    """Capture-to-delivery latency: uniform in [mean_s - jitter_s, mean_s + jitter_s] (s)."""

    mean_s: float = 0.030
    jitter_s: float = 0.005

    def __post_init__(self) -> None:
        _nonneg(self, "mean_s", "jitter_s")
        _check(self.jitter_s <= self.mean_s, "jitter_s", self.jitter_s, "<= mean_s")
        _check(self.mean_s <= 1.0, "mean_s", self.mean_s, "<= 1 s")


@dataclass(frozen=True)
class AttitudeError:
    """Error of the autopilot's attitude estimate: Gauss-Markov tilt / heading std (rad), correlation time (s)."""

    tilt_std_rad: float = math.radians(0.5)
    yaw_std_rad: float = math.radians(1.0)
    tau_s: float = 20.0

    def __post_init__(self) -> None:
        _nonneg(self, "tilt_std_rad", "yaw_std_rad")
        _check(self.tilt_std_rad <= 0.2 and self.yaw_std_rad <= 0.5, "tilt_std_rad / yaw_std_rad",
               (self.tilt_std_rad, self.yaw_std_rad), "<= 0.2 / 0.5 rad")  # fmt: skip
        _check(math.isfinite(self.tau_s) and self.tau_s > 0, "tau_s", self.tau_s, "> 0 s")

    @property
    def std_w_rad(self) -> np.ndarray:
        """Stationary std of the world-frame error rotation vector (x, y tilt; z heading), rad."""
        return np.array([self.tilt_std_rad, self.tilt_std_rad, self.yaw_std_rad])


@dataclass(frozen=True)
class CameraErrors:
    """Which error sources the SITL camera (and the attitude it reports) has; None = that source off."""

    depth: DepthError | None = None
    pixel_noise_std_dn: float = 0.0
    blur: BlurError | None = None
    latency: LatencyError | None = None
    attitude: AttitudeError | None = None

    def __post_init__(self) -> None:
        _nonneg(self, "pixel_noise_std_dn")
        _check(self.pixel_noise_std_dn <= 50, "pixel_noise_std_dn", self.pixel_noise_std_dn, "<= 50 DN")

    @classmethod
    def l515(cls) -> CameraErrors:
        """The documented L515-like model, every source on (the lab scenarios' default)."""
        return cls(DepthError(), 2.0, BlurError(), LatencyError(), AttitudeError())

    @classmethod
    def off(cls) -> CameraErrors:
        """No error at all: exact depth (rounded to mm), clean RGB, no delay, the true attitude reported."""
        return cls()

    @classmethod
    def legacy(cls, spec) -> CameraErrors:
        """The model of scenarios without ``camera_errors``: ``CameraSpec``'s RGB noise and linear depth noise."""
        return cls(DepthError(spec.depth_noise_std0_m, spec.depth_noise_std_per_m, 0.0, 0.0), spec.rgb_noise_std)


# -------------------------------------------------------------------------------- motion blur (pure)


def so3_exp(w) -> np.ndarray:
    """Rotation matrix of the rotation vector w (rad), Rodrigues' formula."""
    w = np.asarray(w, dtype=float)
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + W
    return np.eye(3) + math.sin(th) / th * W + (1.0 - math.cos(th)) / th**2 * (W @ W)


def so3_log(R) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix (angles below pi)."""
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return v if th < 1e-9 else v * (th / math.sin(th))


def motion_blur_plan(
    K: np.ndarray, omega_cv_rad_s, exposure_s: float, width_px: int, height_px: int,
    max_samples: int = 16, max_spacing_px: float = 1.5,
) -> tuple[int, np.ndarray, np.ndarray]:  # fmt: skip
    """How to smear an image over the exposure by the camera's rotation: ``(n, H_first, H_step)``.

    The blurred image is the mean over n = 2^k samples of the image at times ``tau_j`` evenly spread
    over [-T/2, T/2] (T = ``exposure_s``), each the mid-exposure image warped by the exact rotation
    homography ``H(tau) = K exp(-[w] tau) K^-1`` (``omega_cv_rad_s``: the angular velocity in the
    OpenCV camera frame, rad/s): ``H_first = H(tau_0)``, ``H_step = H(tau_1 - tau_0)``, so sample j is
    ``H_step^j H_first``. n is the smallest power of two that puts neighbouring samples at most
    ``max_spacing_px`` apart anywhere in the image (capped at ``max_samples``); n = 0 when the
    smear is under 0.5 px (no blur).
    """
    w = np.asarray(omega_cv_rad_s, dtype=float)
    eye = np.eye(3)
    if exposure_s <= 0 or not np.all(np.isfinite(w)):
        return 0, eye, eye
    Kinv = np.linalg.inv(K)
    half = 0.5 * exposure_s
    pts = np.array([[0, 0, 1], [width_px - 1, 0, 1], [0, height_px - 1, 1], [width_px - 1, height_px - 1, 1],
                    [(width_px - 1) / 2, (height_px - 1) / 2, 1]], float).T  # fmt: skip
    H_a, H_b = K @ so3_exp(w * half) @ Kinv, K @ so3_exp(-w * half) @ Kinv
    qa, qb = H_a @ pts, H_b @ pts
    disp = float(np.max(np.linalg.norm(qa[:2] / qa[2] - qb[:2] / qb[2], axis=0)))  # px over the exposure
    if not math.isfinite(disp) or disp < 0.5:
        return 0, eye, eye
    n = 2
    while n < max_samples and disp / (n - 1) > max_spacing_px:
        n *= 2
    step = exposure_s / (n - 1)
    return n, H_a, K @ so3_exp(-w * step) @ Kinv


def apply_blur(rgb: np.ndarray, K: np.ndarray, omega_cv_rad_s, blur: BlurError) -> np.ndarray:
    """The image (uint8 (H, W) or (H, W, 3)) through the optics: motion blur over the exposure from the camera's
    angular velocity ``omega_cv_rad_s`` (rad/s, OpenCV camera frame), then Gaussian defocus.

    Motion blur is the mean of the n = 2^k samples ``H_step^j H_first`` of :func:`motion_blur_plan`,
    by doubling: the mean of samples 0 and 1, then each pass averages the image with itself warped
    by ``H_step^m`` (m = 2, 4, ...), so k + 1 warps give the mean of all n (borders replicated).
    """
    H, W = rgb.shape[:2]
    n, H_first, H_step = motion_blur_plan(K, omega_cv_rad_s, blur.exposure_s, W, H, blur.max_samples)

    def warp(img, M):
        return cv2.warpPerspective(img, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    if n >= 2:
        out = cv2.addWeighted(warp(rgb, H_first), 0.5, warp(rgb, H_step @ H_first), 0.5, 0.0)
        M, m = H_step @ H_step, 2
        while m < n:
            out = cv2.addWeighted(out, 0.5, warp(out, M), 0.5, 0.0)
            M, m = M @ M, 2 * m
        rgb = out
    if blur.defocus_sigma_px > 0:
        rgb = cv2.GaussianBlur(rgb, (0, 0), blur.defocus_sigma_px, borderType=cv2.BORDER_REPLICATE)
    return rgb


# -------------------------------------------------------------------------------- frame latency


@dataclass(frozen=True)
class DeliveredFrame:
    """A frame as the companion receives it: captured at ``t_capture_s`` (its timestamp), delivered at
    ``t_delivery_s`` (s, simulated clock)."""

    t_capture_s: float
    t_delivery_s: float
    rgb: np.ndarray
    depth_mm: np.ndarray


class FrameDelay:
    """FIFO of captured frames, each delivered after its latency (None = at once). Times in s, sim clock."""

    def __init__(self, latency: LatencyError | None, rng: np.random.Generator | None = None) -> None:
        self.latency = latency
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._queue: deque[DeliveredFrame] = deque()
        self._last_delivery_s = -math.inf

    def draw_latency_s(self) -> float:
        """One latency sample (s); 0 when off (draws nothing then)."""
        lat = self.latency
        if lat is None:
            return 0.0
        if lat.jitter_s == 0:
            return lat.mean_s
        return float(lat.mean_s + self.rng.uniform(-lat.jitter_s, lat.jitter_s))

    def push(self, t_capture_s: float, rgb: np.ndarray, depth_mm: np.ndarray) -> float:
        """Queue a frame captured at ``t_capture_s``; returns its delivery time (>= the previous one's)."""
        t_del = max(float(t_capture_s) + self.draw_latency_s(), self._last_delivery_s)
        self._last_delivery_s = t_del
        self._queue.append(DeliveredFrame(float(t_capture_s), t_del, rgb, depth_mm))
        return t_del

    def pop_due(self, t_now_s: float) -> list[DeliveredFrame]:
        """The queued frames whose delivery time has come (<= t_now_s, 1 ns tolerance), oldest first."""
        out = []
        while self._queue and self._queue[0].t_delivery_s <= t_now_s + 1e-9:
            out.append(self._queue.popleft())
        return out

    @property
    def pending(self) -> int:
        return len(self._queue)

    def clear(self) -> None:
        self._queue.clear()


# -------------------------------------------------------------------------------- attitude-estimate error


class AttitudeErrorProcess:
    """First-order Gauss-Markov rotation-vector error (world frame, rad), stepped exactly over any dt.

    ``d_k+1 = phi d_k + std sqrt(1 - phi^2) n_k``, ``phi = exp(-dt / tau)``, ``d_0 ~ N(0, std^2)``
    (stationary from the start). ``shape`` adds leading batch dimensions (for tests: many chains).
    """

    def __init__(self, spec: AttitudeError, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> None:
        self.spec = spec
        self.rng = rng
        self._std = spec.std_w_rad
        self.d_w_rad = self._std * rng.standard_normal((*shape, 3))

    def step(self, dt_s: float) -> np.ndarray:
        """Advance by dt_s (s) and return the error rotation vector (world, rad)."""
        if dt_s <= 0:
            return self.d_w_rad
        phi = math.exp(-dt_s / self.spec.tau_s)
        n = self.rng.standard_normal(self.d_w_rad.shape)
        self.d_w_rad = phi * self.d_w_rad + self._std * math.sqrt(1.0 - phi * phi) * n
        return self.d_w_rad

    def R_err_w(self) -> np.ndarray:
        """The error rotation Exp(d) (world frame): R_est = R_err_w @ R_true."""
        return so3_exp(self.d_w_rad)
