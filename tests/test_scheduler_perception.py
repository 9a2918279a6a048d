"""The control loop's intake of perception snapshots (runtime.scheduler.ControlLoop._on_perception)."""

from __future__ import annotations

import numpy as np
import pytest

from slot_companion.config import load_config


def test_a_perception_snapshot_on_the_autopilot_clock_keeps_the_estimates_own_time():
    """Frames stamped on the autopilot's clock are mapped to ours through TIMESYNC; the VO / VIO estimate keeps
    its offset from its frame (a VIO started from a newer state is at the state's time, not the frame's)."""
    import dataclasses
    from types import SimpleNamespace

    from slot_companion.localization.visual_odometry import VoEstimate
    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.perception_stage import PerceptionSnapshot
    from slot_companion.runtime.scheduler import ControlLoop

    link = SimpleNamespace(to_local_time=lambda t: t + 100.0, autopilot=SimpleNamespace(known=True))
    loop = ControlLoop(load_config([]), None, link, None, None, Counters(), lambda: 101.5, 0.0,
                       frame_clock="autopilot")  # fmt: skip
    vo = VoEstimate(t_s=1.4, p_w_m=np.zeros(3), R_w_c=np.eye(3), v_w_m_s=np.zeros(3), cov_6=np.eye(6) * 1e-4,
                    cov_v=None, n_inliers=0, n_tracked=0, lost=True, reset_counter=0, keyframe_id=0, quality_pct=0,
                    points_w_m=np.zeros((0, 3)), inertial=True)  # fmt: skip
    snap = PerceptionSnapshot(1.0, None, vo, np.zeros((0, 3)))
    loop._on_perception("snapshot", snap)
    (got,) = loop.snapshots
    assert got.t_s == 101.0 and got.info["t_camera_s"] == 1.0
    assert got.vo.t_s == pytest.approx(101.4)  # 0.4 s after its frame, as in the perception process
    loop._on_perception("snapshot", dataclasses.replace(snap, vo=dataclasses.replace(vo, t_s=3.5)))
    assert loop.snapshots[-1].vo.t_s == 101.5  # never later than now
    loop.close()
