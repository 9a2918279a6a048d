"""The visual-inertial estimator in the daemon, end to end: ``fly`` on ``ellipse`` with
``runtime.vision_estimator: vio``, flown on it (``runtime.state_source: vision``). The companion asks the SITL
for HIGHRES_IMU at ``mavlink.imu_rate_hz``, forwards each reading to its perception process (on the frames'
clock), and the VIO there runs on the frames and those readings. Judged against the SITL's ground truth, which
the companion never reads."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from gcs_pilot import read_tlog
from test_faults_in_flight import SimTime, ground_truth

from slot_companion.config import load_config, sitl_config_files
from slot_companion.evaluation.sitl_mission import fly
from slot_companion.localization.state_source import COAST_MAX_S
from slot_companion.runtime.flight_log import read_flight_log

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)
# The SITL's calibrated sensor model, as `fly` flies (the default one makes OT-MPC orbit the object at 2 m/s, the
# camera sweeping the floor: 2 of 3 runs here ended in the failsafe, the VIO lost to vision 44 % of the time,
# 2026-12-22), and OT-MPC's altitude floor at 1.0 m, 0.5 m above failsafe.min_altitude_m, as the fault flights have
# it (at its default 0.8 m a CI run's calm chase ended in the minimum-altitude failsafe at 0.39 m, 2026-12-22).
VIO_SET = ("ot_mpc.z_min_m=1.0",)


@pytest.mark.slow
def test_the_daemon_feeds_the_autopilots_imu_to_the_visual_inertial_estimator(tmp_path):
    cfg = load_config(sitl_config_files(), ["runtime.vision_estimator=vio", "runtime.state_source=vision", *VIO_SET])
    result, s = fly(cfg, scenario="ellipse", duration_s=10.0, seed=0, log_dir=str(tmp_path))
    assert result.status in ("completed", "failsafe"), (result.status, result.reason)
    if isinstance(s["cpus"], dict):  # perception is the navigation: the SITL is not pinned beside it (sitl_mission)
        assert s["cpus"]["sitl"] == "not pinned: flying on vision", s["cpus"]
    c = result.counters
    wall = s["wall_s"]
    report = {"imu_forwarded": c["imu_forwarded"], "imu_rejected": c["imu_rejected"], "wall_s": wall}
    # asked for 250 Hz: the readings arrive at that rate over the whole session (connect to disarm)
    assert c["imu_forwarded"] > 0.8 * cfg.mavlink.imu_rate_hz * (wall - 5.0) and c["imu_rejected"] == 0, report
    log_path = Path(s["flight_log"])
    _, records = read_flight_log(log_path)
    cycles = [r for r in records if r.get("kind") == "cycle" and "status" in r]
    frames = [r["status"]["frame"] for r in cycles if r["status"].get("frame")]
    per_frame = np.asarray([f.get("imu_samples", 0) for f in frames])
    report["imu_per_frame_median"] = float(np.median(per_frame))
    report["imu_lost"] = int(max(f.get("imu_lost", 0) for f in frames))
    # every reading reaches the VIO: 250 Hz over 30 frames a second is ~8 per perceived frame, 16-17 while an
    # overload sheds every 2nd frame (runtime.overload.frame_stride; a CI run was overloaded throughout)
    assert 5 <= np.median(per_frame) <= 12 * cfg.runtime.overload.frame_stride and report["imu_lost"] == 0, report
    # the VIO's position against the ground truth, at the estimate's own time (sim clock through the .tlog)
    sim = SimTime(read_tlog(log_path.with_suffix(".tlog")))
    samples, _ = ground_truth(s["ground_truth_log"])
    gt_t = np.asarray([r["t_s"] for r in samples])
    gt_p = np.asarray([r["pos_w_m"] for r in samples])
    modes = s["ground_truth"]["modes"]  # [(sim s, mode)]: the OFFBOARD segment is what the companion flew
    t_off = next((t for t, m in modes if m == "OFFBOARD"), np.inf)
    t_end = next((t for t, m in modes if t > t_off and m != "OFFBOARD"), np.inf)
    errs, lost, coast_errs, coast_max = [], 0, [], 0.0
    for r in cycles:
        vo, nav = r["status"].get("vo"), r["status"].get("nav") or {}
        if not vo or r["status"].get("mode") not in ("track", "lost", "search"):  # flown on it (not nav_invalid)
            continue
        t_rel = r["t_s"] + (vo["t_s"] - r["status"]["t_s"])  # the estimate's time, on the daemon's relative clock
        t_sim = float(sim.of_daemon(t_rel))
        truth = np.array([np.interp(t_sim, gt_t, gt_p[:, k]) for k in range(3)])
        err = float(np.linalg.norm(np.asarray(vo["p_w_m"]) - truth))
        if not vo["lost"]:
            errs.append(err)
            continue
        lost += 1
        if nav.get("coasting") and t_off <= t_sim <= t_end:  # flown on while the IMU alone carries it
            coast_errs.append(err)
            coast_max = max(coast_max, vo.get("coast_s") or 0.0)
    errs = np.asarray(errs)
    report["coasting_flown_cycles"] = len(coast_errs)
    report["coasting_error_max_m"] = round(max(coast_errs, default=0.0), 4)
    report["coasting_longest_flown_s"] = round(coast_max, 3)
    assert coast_max <= COAST_MAX_S, report  # never flown on an estimate the IMU has carried longer
    # ... and what it flew while coasting was as good as the tracked estimate: measured (3 runs, 2026-12-21)
    # 110-177 coasting cycles flown, error max 0.10-0.18 m, longest coast 0.53-0.73 s (tracked: max 0.13-0.18 m).
    # A starved run before COAST_MAX_S was flown on a coast of 5 s whose position ran 11 m (its std below 0.1 m).
    assert report["coasting_error_max_m"] < 0.45, report
    # how old the estimate the planners got was (the perception process behind its camera on a slow machine)
    ages = [r["status"]["t_s"] - r["status"]["vo"]["t_s"] for r in cycles
            if (r["status"].get("vo") or {}).get("t_s") is not None]  # fmt: skip
    report["vo_age_max_s"] = round(max(ages, default=0.0), 3)
    # flown on it: the planners' state is the VIO's, valid also while it coasts on the IMU (lost to vision)
    navs = [r["status"].get("nav") or {} for r in cycles]
    report["nav_valid_share"] = round(float(np.mean([bool(n.get("valid")) for n in navs])), 3)
    report["nav_coasting_share"] = round(float(np.mean([bool(n.get("coasting")) for n in navs])), 3)
    report["object_in_image_pct"] = s["ground_truth"]["object_in_image_pct"]
    report.update(vio_cycles=len(errs), vio_lost_cycles=lost,  # (none before an early failsafe: a CI run here)
                  vio_error_median_m=round(float(np.median(errs)), 4) if len(errs) else None,
                  vio_error_max_m=round(float(np.max(errs)), 4) if len(errs) else None)  # fmt: skip
    print("vio in the daemon:", report)
    # measured (4 runs, flown on the VIO): 529-766 tracking cycles with an estimate, lost to vision in 11-15 % of
    # them (the ellipse floor is poor in corners: the VIO coasts on the IMU, 10-16 % of all cycles), error median
    # 0.035-0.064 m, max 0.077-0.105 m; nav valid 99.0-99.7 % of the cycles, the object in the image 96.2-96.4 %.
    # One CI run: lost to vision 33 %, coasting 37 %, error median 0.055 m, max 0.21 m, object in the image 68.4 %.
    # Flown on the autopilot's state instead: lost in 28-43 %, error median 0.048-0.070 m, max 0.117-0.276 m.
    # With the VIO started at the frame's time from a newer state (the perception process behind its camera):
    # median 0.23-0.86 m, max 1.09 m. With a coasting VIO counted invalid (COAST_MAX_STD_M 0), the flight ends in
    # the failsafe ("navigation state invalid") at the first frames lost over the floor
    # the failsafe, on a machine that cannot run the VIO in real time: on a 2-3x slower one (2026-12-21) the perception
    # took 43-51 ms per frame at the 90th percentile (a 33 ms frame period), the estimate reached the planners up to
    # 0.7 s old, past failsafe.state_timeout_s, and the flight ended in the failsafe "navigation state invalid" in all
    # 7 runs (held on the autopilot's state, then landed); with the control loop at 50 Hz 1 of 2 runs completed, the
    # estimate at most 0.31 s old
    if result.status == "failsafe":
        assert "navigation state invalid" in result.reason, (result.reason, report)
        # the failsafe names what made the state invalid: an estimate gone stale, or a coast past COAST_MAX_S
        report["coast_max_s"] = round(max(((r["status"].get("vo") or {}).get("coast_s") or 0.0 for r in cycles),
                                          default=0.0), 3)  # fmt: skip
        assert report["vo_age_max_s"] > cfg.failsafe.state_timeout_s or report["coast_max_s"] > COAST_MAX_S, report
        gt = s["ground_truth"]
        assert gt["final"]["armed"] is False and gt["final"]["landed_state"] == 1, report  # held, landed, disarmed
        warnings.warn(f"VIO flight ended in the failsafe on this machine (estimate {report['vo_age_max_s']} s old): "
                      "its error and the flown-on-it checks not judged", stacklevel=1)  # fmt: skip
    # the estimate's error is judged on a flight that completed: before a failsafe the starved VIO was reported here
    # at median errors of 0.011, 0.007 and 0.26 m in 3 runs (a CI run the last), the machine as much as the estimator
    if result.status == "completed":
        assert len(errs) > 250, report
        # (Before, on the default sensor model and the 0.8 m floor, the SITL pinned beside perception: 7 runs
        # 2026-12-21, median 0.034-0.106 m, max 0.10-0.19 m, 0.130 m median in a CI run, so the bound was 0.2 m.)
        # (2026-12-22, the SITL not pinned beside perception, 3 runs: median 0.023-0.040 m, max 0.041-0.065 m,
        # estimate at most 0.11-0.15 s old, coasting 4-7 % of the cycles, the object in the image 96.0-96.6 %;
        # pinned beside it, 4 of 4 ended in the failsafe, the estimate 0.64-0.76 s old. A CI check in a slow hour:
        # median 0.133 m, max 0.284 m, coasting 51 % of the cycles, so the bounds stay at 0.2 and 0.45 m)
        # (2026-12-22, each frame with the state at its time, the IMU awaited, the latest-frame camera socket: 3
        # runs in a slow hour: median 0.029-0.073 m, max 0.040-0.093 m, coasting error max 0.031-0.045 m)
        assert report["vio_error_median_m"] < 0.2 and report["vio_error_max_m"] < 0.45, report
        # (it need not coast: a clean-clone CI check of 2026-12-22 tracked all 846 cycles, never lost to vision,
        # error median 0.017 m, max 0.031 m, the estimate at most 0.099 s old; the coast, when there is one, is
        # judged above)
        assert report["nav_valid_share"] >= 0.95, report
        assert report["object_in_image_pct"] >= 50.0, report
