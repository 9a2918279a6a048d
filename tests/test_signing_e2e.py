"""MAVLink 2 signing end to end: the SITL (``slot-sitl --signing-key-file``) and the companion
(``mavlink.signing_key_file``) with the same key file fly a signed mission; unsigned, wrongly signed and replayed
messages injected toward each side are refused and counted there; a companion with another key never gets a vehicle
(it refuses every frame of the autopilot's, so it never answers); the key appears in no log (flight log, .tlog,
stdout / stderr of both, ground truth).
"""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav
from test_faults_in_flight import check_setpoints, ground_truth, mode_segments, read_tlog, start_sitl

from slot_companion.config import load_config

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

KEY_HEX = "5a17c0de00ff11ee22dd33cc44bb55aa6699788796a5b4c3d2e1f00f1e2d3c4b"
OTHER_HEX = "0123456789abcdef" * 4
SIGNING_EPOCH_S = 1420070400.0


def _key_file(tmp_path: Path, text: str = KEY_HEX, name: str = "mavlink.key", mode: int = 0o600) -> Path:
    path = tmp_path / name
    path.write_text(text + "\n")
    path.chmod(mode)
    return path


def _signer(key_hex: str | None, sysid: int, compid: int, link_id: int = 0):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key_hex is not None:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = bytes.fromhex(key_hex), True, link_id
        m.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
    return m


def _frames(path: Path) -> list[tuple[float, bytes]]:
    """(UNIX time, raw frame) of every complete record of a .tlog."""
    data, out, i = path.read_bytes(), [], 0
    while i + 20 <= len(data):
        n = 12 + data[i + 9] + (13 if data[i + 10] & mav.MAVLINK_IFLAG_SIGNED else 0)
        if i + 8 + n > len(data):
            break
        out.append((struct.unpack(">Q", data[i:i + 8])[0] * 1e-6, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def _wait_for(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
        time.sleep(0.05)


def _companion(tmp_path: Path, sitl, key: Path, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "slot_companion", "run", "--start-mode", "auto", "--url",
           f"udpin:127.0.0.1:{sitl.companion_port}", "--camera", "none", "--log-dir", str(tmp_path / "logs"),
           "--set", f"runtime.state_dir={tmp_path}", "--set", f"mavlink.signing_key_file={key}", *extra]  # fmt: skip
    return cmd


def _sitl_counts(stderr: str) -> dict[str, int]:
    m = re.search(r"MAVLink signing: (\d+) signed messages accepted; (\d+) refused \(unsigned (\d+), wrong key (\d+), "
                  r"replay (\d+)\)", stderr)  # fmt: skip
    assert m, stderr[-2000:]
    return dict(zip(("accepted", "refused", "unsigned", "wrong_key", "replay"), map(int, m.groups())))


def test_sitl_refuses_a_bad_signing_key_file_in_one_line(tmp_path, capsys):
    from sitl.cli import main

    for path, words in ((_key_file(tmp_path, name="open.key", mode=0o644), "mode 0644 lets group or others"),
                        (_key_file(tmp_path, KEY_HEX[:-2], name="short.key"), "must hold 64 hex digits"),
                        (tmp_path / "missing.key", "No such file")):  # fmt: skip
        assert main(["--scenario", "none", "--no-camera", "--signing-key-file", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"slot-sitl: MAVLink signing key file {path}: ") and words in err, err
        assert err.count("\n") == 1 and KEY_HEX not in err.lower() and KEY_HEX[:-2] not in err.lower()


@pytest.mark.slow
def test_a_signed_flight_refuses_unsigned_wrongly_signed_and_replayed_messages_on_both_sides(tmp_path):
    cfg = load_config([])
    (tmp_path / "logs").mkdir()
    key = _key_file(tmp_path)
    sitl = start_sitl(tmp_path, scenario="none", camera=False, gcs=False, duration_s=90.0,
                      signing_key_file=str(key), udpin_endpoints=1)  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    comp = subprocess.Popen(_companion(tmp_path, sitl, key, "--duration", "5"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    inject = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_companion, to_sitl = ("127.0.0.1", sitl.companion_port), ("127.0.0.1", sitl.extra_ports[0])
    try:
        logs = tmp_path / "logs"
        _wait_for(lambda: any('"phase_offboard"' in p.read_text() for p in logs.glob("flight-*.jsonl")), 60.0,
                  "OFFBOARD in the flight log")  # fmt: skip
        tlog = next(logs.glob("flight-*.tlog"))
        # toward the companion: the autopilot's HEARTBEAT saying POSCTL (it would end the mission as preempted),
        # unsigned and with another key; then a replay of a real, earlier signed heartbeat of the autopilot
        posctl = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                               mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
                                               3 << 16, mav.MAV_STATE_ACTIVE, 3)  # fmt: skip
        for key_hex in (None, OTHER_HEX):
            m = _signer(key_hex, 1, 1)
            for _ in range(5):
                inject.sendto(posctl.pack(m), to_companion)
                time.sleep(0.02)
        hb_in = [f for _, f in _frames(tlog) if f[7] == mav.MAVLINK_MSG_ID_HEARTBEAT and (f[5], f[6]) == (1, 1)]
        cmd_out = [f for _, f in _frames(tlog) if f[7] == mav.MAVLINK_MSG_ID_COMMAND_LONG and (f[5], f[6]) == (1, 191)]
        assert hb_in and cmd_out
        for _ in range(3):
            inject.sendto(hb_in[0], to_companion)
        # toward the SITL: POSCTL and a forced disarm, unsigned and with another key; a replay of the companion's
        # own earlier signed commands (arm, takeoff: a takeoff obeyed now would preempt the mission)
        set_mode = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
        disarm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        for key_hex, ids in ((None, (255, 190)), (None, (1, 191)), (OTHER_HEX, (1, 191))):
            m = _signer(key_hex, *ids)
            for msg in (set_mode, disarm):
                inject.sendto(msg.pack(m), to_sitl)
                time.sleep(0.02)
        for frame in cmd_out[:4]:
            inject.sendto(frame, to_sitl)
        out, _ = comp.communicate(timeout=90)
    finally:
        inject.close()
        if comp.poll() is None:
            comp.kill()
            out = comp.communicate()[0]
        sitl.stop()
    sitl_err = sitl.err_path.read_text()
    report: dict = {}
    # the signed mission completed: nothing injected took the vehicle (no preemption, no disarm in the air)
    assert comp.returncode == 0 and "auto session completed" in out, out[-3000:]
    samples, _ = ground_truth(sitl.gt_path)
    modes = [m for _, _, m in mode_segments(samples)]
    assert modes[:5] == ["POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD", "AUTO.LAND"], modes
    # every frame on the wire, both ways, was signed
    tlog = next((tmp_path / "logs").glob("flight-*.tlog"))
    frames = _frames(tlog)
    assert frames and all(f[2] & mav.MAVLINK_IFLAG_SIGNED for _, f in frames)
    report["tlog_frames_signed"] = len(frames)
    recs = read_tlog(tlog)
    check_setpoints(recs, cfg)
    # the companion refused and counted what was injected toward it
    log_path = next((tmp_path / "logs").glob("flight-*.jsonl"))
    summary = json.loads(log_path.read_text().splitlines()[-1])
    rejects = summary["counters"]["link"]["signature_rejects"]
    report["companion_rejects"] = rejects
    assert rejects.get("unsigned", 0) >= 5 and rejects.get("wrong_key", 0) >= 5 and rejects.get("replay", 0) >= 3
    # the SITL refused and counted what was injected toward it, and accepted everything the companion sent
    counts = _sitl_counts(sitl_err)
    report["sitl"] = counts
    assert counts["unsigned"] >= 4 and counts["wrong_key"] >= 2 and counts["replay"] >= 4, counts
    assert counts["refused"] == counts["unsigned"] + counts["wrong_key"] + counts["replay"]
    assert counts["accepted"] > 500  # the companion's setpoints, heartbeats, commands
    # the key is in no log, as hex (either case) or as bytes
    key_bytes = bytes.fromhex(KEY_HEX)
    texts = {"companion output": out, "sitl stderr": sitl_err, "flight log": log_path.read_text(),
             "ground truth": sitl.gt_path.read_text()}  # fmt: skip
    for name, text in texts.items():
        assert KEY_HEX not in text.lower(), f"the key is in the {name}"
    for path in (tlog, log_path, sitl.gt_path, sitl.err_path):
        assert key_bytes not in path.read_bytes() and KEY_HEX.encode() not in path.read_bytes().lower(), path
    assert str(key) in texts["flight log"]  # (the header names the file, which is fine)
    print("signing:", json.dumps(report))


@pytest.mark.slow
def test_a_companion_with_another_key_never_gets_the_vehicle(tmp_path):
    (tmp_path / "logs").mkdir()
    sitl = start_sitl(tmp_path, scenario="none", camera=False, gcs=False, duration_s=60.0,
                      signing_key_file=str(_key_file(tmp_path)))  # fmt: skip
    other = _key_file(tmp_path, OTHER_HEX, name="other.key")
    try:
        r = subprocess.run(_companion(tmp_path, sitl, other, "--set", "mavlink.connect_timeout_s=3"),
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    finally:
        sitl.stop()
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "no autopilot heartbeat" in out, out[-2000:]
    summary = json.loads(next((tmp_path / "logs").glob("flight-*.jsonl")).read_text().splitlines()[-1])
    assert summary["counters"]["link"]["signature_rejects"].get("wrong_key", 0) >= 3  # the autopilot's frames
    counts = _sitl_counts(sitl.err_path.read_text())
    assert counts["accepted"] == 0, counts  # (a udpin companion answers only an autopilot it accepted: it sent nothing)
    samples, _ = ground_truth(sitl.gt_path)
    assert not any(r_["armed"] for r_ in samples)
    assert OTHER_HEX not in out.lower() and KEY_HEX not in sitl.err_path.read_text().lower()
