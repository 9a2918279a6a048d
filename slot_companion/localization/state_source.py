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
``max_age_s``. The supervisor turns that into its failsafe; this module never hides it behind
a silent fallback.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class NavState:
    """Vehicle state for the planners: world ENU position / velocity, body FLU attitude."""

    t_s: float
    p_w_m: np.ndarray
    v_w_m_s: np.ndarray
    q_wb: np.ndarray
    source: str = "autopilot"
    valid: bool = True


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
    ok = (not vo.lost) and 0.0 <= age <= max_age_s and bool(np.all(np.isfinite(p)))
    return NavState(t_s, np.asarray(p, float), np.asarray(v, float), autopilot.q_wb, "vision", ok)
