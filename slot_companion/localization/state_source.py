"""Which state the planners fly on: ``runtime.state_source`` = ``autopilot`` or ``vision``.

- ``autopilot``: the autopilot's own estimate (LOCAL_POSITION_NED + ATTITUDE_QUATERNION, converted
  to ENU/FLU by the MAVLink shell), as is.
- ``vision``: position (and velocity, when VO has one) from the companion's visual odometry,
  predicted from the frame time to the control time with the velocity (the VO runs at the
  camera rate, the planners at 100 Hz). The attitude stays the autopilot's: its AHRS runs at IMU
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


def select_nav_state(
    state_source: str, t_s: float, autopilot: NavState, vo=None, max_age_s: float = 0.5
) -> NavState:
    """The state the planners fly on at time ``t_s`` (s).

    ``autopilot``: the autopilot's state; ``vo``: the latest :class:`VoEstimate` or None.
    """
    if state_source == "autopilot":
        return replace(autopilot, valid=autopilot.valid and 0.0 <= t_s - autopilot.t_s <= max_age_s)
    if state_source != "vision":
        raise ValueError(f"state_source must be 'autopilot' or 'vision', got {state_source!r}")
    if vo is None:
        return replace(autopilot, source="vision", valid=False)
    age = t_s - vo.t_s
    v = vo.v_w_m_s if vo.v_w_m_s is not None else autopilot.v_w_m_s
    p = vo.p_w_m + (np.asarray(v, float) * age if 0.0 <= age <= max_age_s else 0.0)
    cov_p = np.asarray(vo.cov_6, float)[:3, :3]
    coasting = bool(vo.lost and vo.inertial and np.all(np.isfinite(cov_p)))
    if coasting:
        coasting = float(np.max(np.linalg.eigvalsh(cov_p))) <= COAST_MAX_STD_M**2 and 0.0 <= vo.coast_s <= COAST_MAX_S
    ok = (not vo.lost or coasting) and 0.0 <= age <= max_age_s and bool(np.all(np.isfinite(p)))
    return NavState(t_s, np.asarray(p, float), np.asarray(v, float), autopilot.q_wb, "vision", ok, coasting and ok)
