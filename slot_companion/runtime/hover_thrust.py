"""Online hover-thrust estimator, as PX4's ``mc_hover_thrust_estimator``: a one-state Kalman filter.

The thrust map of the setpoints is linear through the hover thrust h (normalized thrust that holds the
vehicle's weight): a collective thrust command T (0..1) accelerates the vehicle upward by

    a_z = g (T cos(tilt) / h - 1)        (m/s^2, world z up)

so the vertical acceleration measured while T is commanded tells h. The filter is seeded by the
autopilot's MPC_THR_HOVER, random-walks at ``process_std_per_s``, and updates only in the air (above
``min_height_m``) and while |a_z| < ``max_accel_m_s2``; the estimate is clamped to seed (1 +- band).
Acceleration and thrust are low-passed with the same time constant so that they stay aligned.
Pure: clocked by its caller (``t_s`` in s on any monotonic clock).

:class:`FlownThrust` says which thrust the estimator may credit: the one the autopilot flew over a velocity
sample's interval, from the setpoints sent then, not the last one sent when the sample is read (a busy
companion reads samples late), and none while a hold leaves the thrust to the autopilot's own controller.
"""

from __future__ import annotations

import bisect
import math

LOWPASS_TAU_S = 0.1  # s, shared low-pass of the acceleration and the commanded vertical thrust
MAX_DT_S = 0.2  # s, a longer gap restarts the low-pass (no derivative across it)


class HoverThrustEstimator:
    def __init__(self, seed: float, cfg, gravity_m_s2: float) -> None:
        """``seed``: normalized hover thrust (0..1); ``cfg``: the ``hover_thrust`` config group."""
        if not 0.0 < seed < 1.0:
            raise ValueError(f"hover thrust seed must be in (0, 1), got {seed}")
        self.cfg, self.g = cfg, float(gravity_m_s2)
        self.reseed(seed)

    def reseed(self, seed: float) -> None:
        """Start again from ``seed`` (e.g. after an autopilot reboot re-read MPC_THR_HOVER)."""
        self.seed = float(seed)
        self.lo, self.hi = seed * (1.0 - self.cfg.band), min(seed * (1.0 + self.cfg.band), 1.0)
        self.h = float(seed)
        self.var = self.cfg.initial_std**2
        self.updates = 0
        self._prev: tuple[float, float] | None = None  # (t_s, vz_m_s)
        self._a: float | None = None  # low-passed a_z
        self._tz: float | None = None  # low-passed T cos(tilt)
        self._t_update: float | None = None

    @property
    def std(self) -> float:
        return math.sqrt(self.var)

    @property
    def last_sample_t_s(self) -> float | None:
        """Time of the last velocity sample given to :meth:`update` (s), or None."""
        return None if self._prev is None else self._prev[0]

    def to_autopilot(self, thrust_norm: float, model_hover_thrust: float) -> float:
        """A thrust computed with the model's hover thrust, re-mapped through the estimate (clipped to 0..1)."""
        return min(max(thrust_norm * self.h / model_hover_thrust, 0.0), 1.0)

    def update(self, t_s: float, vz_m_s: float, thrust_z_norm: float | None, height_m: float | None,
               in_air: bool) -> None:  # fmt: skip
        """One vertical-velocity sample (m/s, world z up) at ``t_s`` with the vertical thrust T cos(tilt)
        commanded then (None when the companion is not commanding thrust) and the height above home (m)."""
        if not (math.isfinite(t_s) and math.isfinite(vz_m_s)):
            return
        prev, self._prev = self._prev, (t_s, vz_m_s)
        if prev is None or not 0.0 < t_s - prev[0] <= MAX_DT_S or thrust_z_norm is None or not math.isfinite(
                thrust_z_norm):  # fmt: skip
            self._a = self._tz = None
            return
        dt = t_s - prev[0]
        a_raw = (vz_m_s - prev[1]) / dt
        alpha = dt / (LOWPASS_TAU_S + dt)
        self._a = a_raw if self._a is None else self._a + alpha * (a_raw - self._a)
        self._tz = thrust_z_norm if self._tz is None else self._tz + alpha * (thrust_z_norm - self._tz)
        if not in_air or height_m is None or height_m < self.cfg.min_height_m:
            return  # frozen on the ground and in ground effect
        if self._t_update is not None:
            self.var += self.cfg.process_std_per_s**2 * max(0.0, t_s - self._t_update)
        self._t_update = t_s
        if abs(self._a) > self.cfg.max_accel_m_s2 or self._tz <= 0.0:
            return  # frozen during large accelerations
        pred = self.g * (self._tz / self.h - 1.0)
        H = -self.g * self._tz / self.h**2
        S = H * self.var * H + self.cfg.accel_noise_std_m_s2**2
        K = self.var * H / S
        self.h = min(max(self.h + K * (self._a - pred), self.lo), self.hi)
        self.var = max((1.0 - K * H) * self.var, 1e-10)
        self.updates += 1


class FlownThrust:
    """The collective thrust (autopilot's 0..1) the autopilot flew, from the setpoints sent: a send at ``t_s``
    (s, the sender's clock) is flown until the next one; a ``None`` send (a hold: the autopilot's position
    controller picks its own thrust; or the stream stopped) makes that stretch unknown. Keeps ``keep_s`` of
    history before the newest send."""

    def __init__(self, keep_s: float = 1.0) -> None:
        self.keep_s = float(keep_s)
        self._t: list[float] = []
        self._thrust: list[float | None] = []

    def record(self, t_s: float, thrust: float | None) -> None:
        if self._t and t_s < self._t[-1]:
            return  # the clock is monotonic: a send from the past is a caller's error, not history
        if self._thrust and thrust == self._thrust[-1]:
            return  # the same thrust goes on: one stretch
        self._t.append(float(t_s))
        self._thrust.append(thrust)
        cut = bisect.bisect_right(self._t, t_s - self.keep_s) - 1  # the send in effect keep_s ago stays
        if cut > 64:
            del self._t[:cut], self._thrust[:cut]

    def mean(self, t0_s: float, t1_s: float) -> float | None:
        """Time-weighted mean thrust flown over [t0_s, t1_s] (the one in effect at ``t0_s`` if the interval is
        empty); None if any part of it has no known thrust (a hold, or before the first kept send)."""
        i = bisect.bisect_right(self._t, t0_s) - 1
        if i < 0:
            return None
        if t1_s <= t0_s:
            return self._thrust[i]
        total = 0.0
        while i < len(self._t) and self._t[i] < t1_s:
            thrust = self._thrust[i]
            if thrust is None:
                return None
            start = max(self._t[i], t0_s)
            end = min(self._t[i + 1], t1_s) if i + 1 < len(self._t) else t1_s
            total += thrust * (end - start)
            i += 1
        return total / (t1_s - t0_s)
