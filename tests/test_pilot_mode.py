"""End to end, ``pilot`` start mode: the SITL and ``slot-companion run`` as subprocesses, a scripted pilot on the
ground-station port.

The pilot arms, takes off and selects OFFBOARD; the companion tracks the object for 8 s; the pilot switches
to POSCTL, later selects OFFBOARD again; then the service gets SIGTERM in the air. From the companion's
``.tlog`` and the SITL's ground truth: the companion never sent ARM, TAKEOFF, LAND or DO_SET_MODE; its
tracking setpoints stopped within one control period of the heartbeat that showed POSCTL, and it streamed
holds at the current pose from then on; OFFBOARD was entered only when the pilot selected it; SIGTERM
exits 0 after a hand-back on holds (its last setpoints hold the current pose) and leaves the vehicle
flying (no landing of its own).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from gcs_pilot import Pilot, read_tlog
from pymavlink.dialects.v20 import common as mav

from slot_companion.config import load_config
from slot_companion.evaluation.sitl_mission import _in_image, free_port, start_sitl, stop_sitl

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

MAX_SETPOINT_GAP_S = 0.030  # s: no gap in the setpoint stream longer than this (issue 10)
FORBIDDEN = {mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_DO_SET_MODE}


def _mode(hb) -> str:
    main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
    return {3: "POSCTL", 6: "OFFBOARD"}.get(main, f"{main}.{sub}")


def _ground_truth(path: Path) -> list[dict]:
    rows = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if "header" not in r and "t_s" in r:  # samples only (not fault start / end lines)
            rows.append(r)
    return rows


@pytest.mark.slow
def test_the_pilot_hands_over_takes_back_and_the_service_stops(tmp_path):
    cfg = load_config([])
    cport, gport, camport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    gt_path = tmp_path / "gt.jsonl"
    sitl = start_sitl("ellipse", cport, camport, gt_path, 150.0, 0, tmp_path / "sitl.err", gcs_port=gport)
    pilot = Pilot(gport)
    comp = subprocess.Popen(
        [sys.executable, "-m", "slot_companion", "run", "--start-mode", "pilot", "--url", f"udpin:127.0.0.1:{cport}",
         "--camera", f"sitl://127.0.0.1:{camport}", "--log-dir", str(tmp_path), "--set",
         f"runtime.state_dir={tmp_path}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip
    try:
        pilot.arm_and_take_off(1.5)
        pilot.pump(4.0)  # the companion sees the vehicle in the air and streams holds (PX4 needs them)
        pilot.set_mode("OFFBOARD")
        pilot.pump(8.0)  # the companion tracks
        assert pilot.mode == "OFFBOARD"
        pilot.set_mode("POSCTL")
        pilot.pump(4.0)
        assert pilot.mode == "POSCTL"  # nobody took the vehicle back from the pilot
        pilot.set_mode("OFFBOARD")
        pilot.pump(3.0)
        assert comp.poll() is None
        z_stop = pilot.z_up_m
        comp.send_signal(signal.SIGTERM)
        out, _ = comp.communicate(timeout=30)
        rc = comp.returncode
        pilot.pump(2.0)
        # still flying where it was: the service neither landed nor dropped the vehicle (OT-MPC's soft altitude floor,
        # 0.8 m, let it track as low as 0.59 m, so the height is judged against the one at SIGTERM: measured changes
        # of -0.001 and +0.009 m with the hand-back on holds; +0.001 and -0.030 m without it, where two CI runs
        # ended at 0.58-0.60 m against an absolute 0.6 m)
        flying = pilot.armed and pilot.landed_state == mav.MAV_LANDED_STATE_IN_AIR and pilot.z_up_m > 0.3
        print(f"height at SIGTERM {z_stop:.3f} m, 2 s later {pilot.z_up_m:.3f} m")
        assert flying and abs(pilot.z_up_m - z_stop) < 0.15, (pilot.armed, pilot.landed_state, z_stop, pilot.z_up_m)
        pilot.land()
    finally:
        if comp.poll() is None:
            comp.kill()
            comp.communicate()
        pilot.close()
        stop_sitl(sitl)
    assert rc == 0, out
    assert "pilot session stopped" in out, out

    tlogs = sorted(tmp_path.glob("flight-*.tlog"))
    assert len(tlogs) == 1
    recs = read_tlog(tlogs[0])
    sent = [(t, m) for t, d, m in recs if d == "out"]
    # 1. never a command that flies the vehicle or changes its mode
    commands = [m for _, m in sent if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")]
    assert not [m for m in commands if m.command in FORBIDDEN], [m.command for m in commands]
    assert not [m for _, m in sent if m.get_type() == "SET_MODE"]
    # stopped while tracking, it handed back on holds: the setpoint PX4 flies for COM_OF_LOSS_T is a position hold
    setpoints = [(t, m.get_type()) for t, m in sent if m.get_type() in ("SET_ATTITUDE_TARGET",
                                                                        "SET_POSITION_TARGET_LOCAL_NED")]  # fmt: skip
    t_last_att = max(t for t, kind in setpoints if kind == "SET_ATTITUDE_TARGET")
    last_holds = [t for t, kind in setpoints if t > t_last_att]
    assert setpoints[-1][1] == "SET_POSITION_TARGET_LOCAL_NED" and len(last_holds) >= 5, len(last_holds)

    # 2. the switch to POSCTL: the autopilot's heartbeats as the companion received them
    hbs = [(t, _mode(m)) for t, d, m in recs if d == "in" and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    off = [t for t, mode in hbs if mode == "OFFBOARD"]
    t_off1 = off[0]
    t_pos = next(t for t, mode in hbs if mode == "POSCTL" and t > t_off1)
    t_off2 = next(t for t, mode in hbs if mode == "OFFBOARD" and t > t_pos)
    period = 1.0 / cfg.runtime.control_rate_hz
    att = [t for t, m in sent if m.get_type() == "SET_ATTITUDE_TARGET"]
    late = [t - t_pos for t in att if t_pos + period < t < t_off2]
    assert not late, f"tracking setpoints {late[:3]} s after the heartbeat that showed POSCTL"
    holds = [(t, m) for t, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t_pos < t < t_off2]
    # the first hold within the stream's largest allowed gap (30 ms, the real-time issue's bound): measured within
    # one period on a quiet machine, 24 ms in a slow hour (bench cycle median 6.5 ms against 3.6 ms), 2026-12-22
    assert holds and holds[0][0] - t_pos <= MAX_SETPOINT_GAP_S, holds[0][0] - t_pos
    assert len(holds) >= 0.9 * (t_off2 - t_pos) * cfg.mavlink.setpoint_rate_hz
    # the holds follow the vehicle flown by the pilot (the current pose), position + yaw only
    pos = [(t, m) for t, d, m in recs if d == "in" and m.get_type() == "LOCAL_POSITION_NED"]
    for t, h in holds[:: max(1, len(holds) // 20)]:
        _, p = min(pos, key=lambda r: abs(r[0] - t))
        assert np.hypot(h.x - p.x, h.y - p.y) < 0.3 and abs(h.z - p.z) < 0.3
        assert h.type_mask == 2552 and h.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    # tracked for the 8 s handover, the stream at its rate whatever the solve times (late cycles give holds:
    # measured 96 % attitudes on a quiet machine, 59 % with the machine 2.3x slower; rates are bench's and fly's)
    n_track = len([t for t in att if t_off1 < t < t_pos])
    n_hold = len([t for t, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t_off1 < t < t_pos])
    expected = (t_pos - t_off1) * cfg.mavlink.setpoint_rate_hz
    assert n_track + n_hold >= 0.9 * expected and n_track >= 100, (n_track, n_hold, expected)

    # 3. the ground truth: OFFBOARD only when the pilot selected it
    gt = _ground_truth(gt_path)
    modes = [gt[0]["mode"]] + [r["mode"] for a, r in zip(gt, gt[1:]) if r["mode"] != a["mode"]]
    i = modes.index("OFFBOARD")
    assert modes[i:i + 3] == ["OFFBOARD", "POSCTL", "OFFBOARD"], modes
    seg = [r for r in gt if r["mode"] == "POSCTL" and r["armed"] and r["t_s"] > 5.0]
    assert seg and seg[-1]["t_s"] - seg[0]["t_s"] >= 3.5  # the pilot's 4 s, not cut short by the companion
    first = []
    for r in gt:
        if r["mode"] == "OFFBOARD":
            first.append(r)
        elif first:
            break
    # the object's share in the image is reported, not bounded: it depends on the machine's speed (0.83-0.84 on a
    # quiet machine, 0.20 on a 2.3x slower one); tracking quality is fly's test and bench's figure
    seen = [_in_image(r["cam_pos_w_m"], r["R_w_c"], r["object_pos_w_m"], cfg.camera) for r in first[100:]]
    print(f"pilot mode: {n_track} attitude and {n_hold} hold setpoints in {t_pos - t_off1:.1f} s; first hold "
          f"{(holds[0][0] - t_pos) * 1e3:.1f} ms after the POSCTL heartbeat; object in image "
          f"{100 * np.mean(seen):.1f} % of the first handover; modes {modes}")


@pytest.mark.slow
def test_a_vehicle_already_in_offboard_at_start_is_not_taken(tmp_path):
    """Someone else flies the vehicle in OFFBOARD when the service starts: the companion streams holds only, and
    tracks only after the pilot selects OFFBOARD again."""
    import threading

    from sitl.runner import RunnerOptions, start_in_thread

    cport, gport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    runner, thread, stop = start_in_thread(RunnerOptions(
        scenario=None, endpoints=(f"udpout:127.0.0.1:{cport}", f"udpout:127.0.0.1:{gport}"), camera=False))  # fmt: skip
    pilot = Pilot(gport)
    other_stop = threading.Event()

    def other_offboard_controller():  # another offboard source (a ground station's) holding a position
        while not other_stop.is_set():
            pilot.conn.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 2552, 0.0, 0.0,
                                                              -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0.0)  # fmt: skip
            time.sleep(0.05)

    comp = None
    feeder = threading.Thread(target=other_offboard_controller, daemon=True)
    try:
        pilot.arm_and_take_off(1.5)
        feeder.start()
        pilot.pump(0.5)  # the other controller's stream is alive before OFFBOARD is asked (PX4 refuses it before)
        pilot.set_mode("OFFBOARD")
        comp = subprocess.Popen(
            [sys.executable, "-m", "slot_companion", "run", "--start-mode", "pilot", "--url",
             f"udpin:127.0.0.1:{cport}", "--camera", "none", "--log-dir", str(tmp_path), "--set",
             f"runtime.state_dir={tmp_path}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
        pilot.pump(8.0)  # the companion starts, connects and sees OFFBOARD that it was not given
        other_stop.set()
        feeder.join()
        pilot.set_mode("POSCTL")
        pilot.pump(2.0)
        pilot.set_mode("OFFBOARD")  # now the pilot hands it over
        pilot.pump(3.0)
        comp.send_signal(signal.SIGTERM)
        out, _ = comp.communicate(timeout=30)
        pilot.land()
    finally:
        other_stop.set()
        if comp is not None and comp.poll() is None:
            comp.kill()
            comp.communicate()
        pilot.close()
        stop.set()
        thread.join(5.0)
        runner.close()
    assert comp.returncode == 0, out
    recs = read_tlog(sorted(tmp_path.glob("flight-*.tlog"))[0])
    hbs = [(t, _mode(m)) for t, d, m in recs if d == "in" and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    t_pos = next(t for t, mode in hbs if mode == "POSCTL")
    t_handover = next(t for t, mode in hbs if mode == "OFFBOARD" and t > t_pos)
    att = [t for t, d, m in recs if d == "out" and m.get_type() == "SET_ATTITUDE_TARGET"]
    holds = [t for t, d, m in recs if d == "out" and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert holds and min(holds) < t_pos  # it streamed holds in the other controller's OFFBOARD ...
    assert not [t for t in att if t < t_handover], "tracked in an OFFBOARD it was not given"  # ... never tracking
    assert len([t for t in att if t > t_handover]) > 100  # it tracks once the pilot selects OFFBOARD
    events = [json.loads(line) for line in sorted(tmp_path.glob("flight-*.jsonl"))[0].read_text().splitlines()]
    assert any(r.get("event") == "offboard_at_start" for r in events)
