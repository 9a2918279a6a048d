"""Which state the planners fly on: ``runtime.state_source`` = ``autopilot`` or ``vision``.

- ``autopilot``: the autopilot's own estimate (LOCAL_POSITION_NED + ATTITUDE_QUATERNION, converted
  to ENU/FLU by the MAVLink shell), as is.
- ``vision``: position (and velocity, when VO has one) from the companion's visual odometry,
  carried from the frame time to the control time by the autopilot's own displacement since the frame
  (:class:`AutopilotTrack`; its estimate runs at the IMU rate), else by the VO's velocity (the VO runs at
  the camera rate, the planners at 100 Hz, and a perception process behind its camera delivers estimates
  0.2-0.5 s old: carried by a constant velocity, such estimates overshot the vehicle's climbs and
  descents by up to 1 m in a starved daemon flight, and the altitude loop on them swung from 1.1 to 3.8 m
  and down to 0.1 m). The attitude stays the autopilot's: its AHRS runs at IMU
  rate and already anchors the VO's tilt (``VisualOdometry`` fuses it as a prior), so a 30 Hz
  copy of it would only add latency. The same VO estimate goes to the autopilot as ODOMETRY /
  VISION_POSITION_ESTIMATE (``slot_companion.mavlink.vision_messages``).

``valid`` is False when the state must not be flown on: with ``vision``, VO lost or no VO
estimate younger than ``max_age_s``; with ``autopilot``, an autopilot state older than
``max_age_s``. A visual-inertial estimate (``VoEstimate.inertial``) that is lost to vision but
coasting on the IMU stays valid while its position standard deviation is at most
``COAST_MAX_STD_M`` and for at most ``COAST_MAX_S`` since its last vision fix (``NavState.coasting``):
the IMU bridges a few feature-poor frames, as the paper's Dynamic-VINS does, instead of a failsafe at
the first frame without features. The time bound does not trust the covariance alone: it is only as
good as the filter's model, and in a daemon flight on a starved machine a VIO coasted 5 s, its position running 11 m,
with its position std still below 0.1 m. The
supervisor turns an invalid state into its failsafe; this module never hides it behind a silent
fallback.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

#: m, largest position standard deviation of a VIO estimate coasting on the IMU that is still flown on: a third
#: of OT-MPC's distance band (d_min 1.5 to d_max 1.8 m), so that 1 sigma of drift stays well inside it [chosen]
COAST_MAX_STD_M = 0.1
#: s, longest a VIO estimate lost to vision is flown on: twice the longest coast measured in 4 daemon flights on
#: ``ellipse`` (0.43-0.80 s, one of them beside a busy process per core; 2026-12-21) [chosen]
COAST_MAX_S = 1.6


@dataclass(frozen=True)
class NavState:
    """Vehicle state for the planners: world ENU position / velocity, body FLU attitude."""

    t_s: float
    p_w_m: np.ndarray
    v_w_m_s: np.ndarray
    q_wb: np.ndarray
    source: str = "autopilot"
    valid: bool = True
    coasting: bool = False  # a VIO estimate lost to vision, carried by the IMU (valid within COAST_MAX_STD_M, _S)


class AutopilotTrack:
    """The autopilot's recent positions and velocities (world ENU), for :func:`select_nav_state` to carry a vision
    estimate from its own time to now by the autopilot's displacement since then. Pure: fed by the caller."""

    def __init__(self, span_s: float = 1.0) -> None:
        """``span_s``: how far back (s) states are kept (estimates older than the state timeout are not flown)."""
        self.span_s = float(span_s)
        self._rows: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def add(self, state: NavState) -> None:
        """The autopilot's state (kept if finite and newer than the last one)."""
        t = float(state.t_s)
        if not (np.isfinite(t) and np.all(np.isfinite(state.p_w_m)) and np.all(np.isfinite(state.v_w_m_s))):
            return
        if self._rows and t <= self._rows[-1][0]:
            return
        self._rows.append((t, np.asarray(state.p_w_m, float), np.asarray(state.v_w_m_s, float)))
        while self._rows[0][0] < t - self.span_s:
            self._rows.popleft()

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, velocity) at ``t_s`` (s), interpolated between the states around it; None outside them."""
        rows = self._rows
        if not rows or not rows[0][0] <= t_s <= rows[-1][0]:
            return None
        ts = np.fromiter((r[0] for r in rows), float, len(rows))
        j = min(int(np.searchsorted(ts, t_s, side="left")), len(rows) - 1)
        b = rows[j]
        if j == 0 or b[0] == t_s:
            return b[1], b[2]
        a = rows[j - 1]
        w = (t_s - a[0]) / (b[0] - a[0])
        return a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2])


def select_nav_state(
    state_source: str, t_s: float, autopilot: NavState, vo=None, max_age_s: float = 0.5,
    track: AutopilotTrack | None = None,
) -> NavState:  # fmt: skip
    """The state the planners fly on at time ``t_s`` (s).

    ``autopilot``: the autopilot's state; ``vo``: the latest :class:`VoEstimate` or None; ``track``: the
    autopilot's recent states, by whose displacement since ``vo.t_s`` the estimate is carried to now (else by
    its velocity over its age).
    """
    if state_source == "autopilot":
        return replace(autopilot, valid=autopilot.valid and 0.0 <= t_s - autopilot.t_s <= max_age_s)
    if state_source != "vision":
        raise ValueError(f"state_source must be 'autopilot' or 'vision', got {state_source!r}")
    if vo is None:
        return replace(autopilot, source="vision", valid=False)
    age = t_s - vo.t_s
    v = np.asarray(vo.v_w_m_s if vo.v_w_m_s is not None else autopilot.v_w_m_s, float)
    then = track.at(vo.t_s) if track is not None and 0.0 <= t_s - autopilot.t_s <= max_age_s else None
    if then is not None and 0.0 <= age <= max_age_s:  # the autopilot's displacement since the estimate
        p = vo.p_w_m + (autopilot.p_w_m - then[0]) + v * max(0.0, t_s - autopilot.t_s)
        v = v + (autopilot.v_w_m_s - then[1])
    else:
        p = vo.p_w_m + (v * age if 0.0 <= age <= max_age_s else 0.0)
    cov_p = np.asarray(vo.cov_6, float)[:3, :3]
    coasting = bool(vo.lost and vo.inertial and np.all(np.isfinite(cov_p)))
    if coasting:
        coasting = float(np.max(np.linalg.eigvalsh(cov_p))) <= COAST_MAX_STD_M**2 and 0.0 <= vo.coast_s <= COAST_MAX_S
    ok = (not vo.lost or coasting) and 0.0 <= age <= max_age_s and bool(np.all(np.isfinite(p)))
    return NavState(t_s, np.asarray(p, float), np.asarray(v, float), autopilot.q_wb, "vision", ok, coasting and ok)
