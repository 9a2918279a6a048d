"""End to end over loopback: the daemon with the real pipeline flies the real SITL (a subprocess on free ports).

Arms, takes off, enters OFFBOARD, tracks the ellipse scenario's object for 10 s, lands and disarms; judged by
the SITL's ground-truth log, which the companion never reads.
"""

from __future__ import annotations

import os
import warnings

import pytest

from slot_companion.config import load_config, sitl_config_files
from slot_companion.evaluation.sitl_mission import fly

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)


@pytest.mark.slow
def test_daemon_flies_the_sitl_mission(tmp_path):
    cfg = load_config(sitl_config_files())  # as the `fly` command has it
    result, s = fly(cfg, scenario="ellipse", duration_s=10.0, seed=0, log_dir=str(tmp_path))
    assert result.status == "completed", (result.status, result.reason, s.get("sitl_stderr"))
    gt = s["ground_truth"]
    modes = [m for _, m in gt["modes"]]
    assert modes[:4] == ["POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD"] and "AUTO.LAND" in modes
    assert gt["t_armed_s"] is not None and gt["t_disarmed_s"] > gt["t_armed_s"]
    # tracked 10 s of the companion's wall clock; a starved SITL simulates less of it (its clock slips, counted)
    assert gt["offboard_s"] + gt["offboard_slipped_s"] >= 9.5
    if gt["offboard_slipped_s"] > 0:
        warnings.warn(f"the SITL's clock slipped {gt['offboard_slipped_s']} s in OFFBOARD here", stacklevel=1)
    assert gt["final"]["armed"] is False and gt["final"]["landed_state"] == 1
    # OT-MPC's band is 1.5-1.8 m, +- 0.15 m; measured (2026-12-24) 1.571-1.576 m and 96.2-96.4 % in this flight,
    # 1.517-1.535 m and 98.1-99.2 % in 15 flights of 20-40 s
    band = cfg.ot_mpc.d_min_m - 0.15, cfg.ot_mpc.d_max_m + 0.15
    assert band[0] < gt["offboard_distance_m"]["mean"] < band[1], gt["offboard_distance_m"]
    assert gt["object_in_image_pct"] >= 90.0
    assert gt["max_altitude_m"] < 2.2
    fl = s["flight_log_summary"]
    assert fl["complete"] and fl["pipeline_errors"] == 0 and fl["pipeline_modes"].get("track", 0) > 0.5 * fl["cycles"]
    d = s["daemon"]
    assert d["rejected_setpoints"] == 0 and d["setpoint_rate_hz"] > 80.0
    # cycles within the 10 ms period: measured 98.6-99.3 % in this flight, 99.4-100 % in 40 s flights without an
    # overload (2026-12-24); a slowed machine (the daemon says so: overloaded ticks) gave 84.9-93.7 % here and
    # 63-75 % in slow hours of earlier days, 40 s flights: judged against the 90 % only when not overloaded
    print("fly:", {"on_time_share": d["on_time_share"], "overloaded_ticks": d["overloaded_ticks"],
                   "cycle_ms": d["cycle_ms"], "distance_m": gt["offboard_distance_m"],
                   "object_in_image_pct": gt["object_in_image_pct"]})  # fmt: skip
    if d["overloaded_ticks"] == 0:
        assert d["on_time_share"] >= 0.90, d
    else:
        assert d["on_time_share"] >= 0.50, d
        warnings.warn(f"on time {d['on_time_share']:.1%}, {d['overloaded_ticks']} ticks overloaded: the machine is "
                      "slowed, the 90 % not judged", stacklevel=1)
    # a fresh state for the frames from take-off to landing, control loop or not: measured 0 frames newer than the
    # state by > 0.1 s in 331 perceived; 104 of 440, from the landing on, while only the control ticks shared it
    # (frames older than the state are the perception process behind its camera: 69 skipped in a slow CI run)
    assert d["frames_state_old"] < 0.1 * d["frames"], d
    assert s["ok"] and s["sitl_exit"] == 0
    allowed = sorted(os.sched_getaffinity(0))  # runtime.control_cpus [0]: the SITL pinned with perception
    if len(allowed) >= 2 and 0 in allowed:
        others = [c for c in allowed if c != 0]
        assert s["cpus"] == {"control": [0], "perception": others, "sitl": others}, s["cpus"]
