"""Hostile MAVLink at scale, in flight: 100 000 packets at the companion's port and at a SITL endpoint while
the companion flies the SITL (``auto``, ``station``). Neither crashes; the mission completes; the setpoint
stream keeps its rate; every setpoint on the wire stays finite and in bounds; the wrong messages are
refused and counted by kind.

The packets (from another process, so that the flight keeps its interpreter): random bytes; valid frames
with bytes flipped; well-formed messages from a second system (system 42: a second autopilot's HEARTBEAT,
spoofed COMMAND_ACK and TIMESYNC, LOCAL_POSITION_NED with NaN, a non-unit ATTITUDE_QUATERNION, absurd
positions, time going backwards); and well-formed messages under the autopilot's own id with NaN, absurd
positions and non-unit quaternions (which only their values give away: signing is off here).
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_faults_in_flight import FLIGHT_SET, check_setpoints, ground_truth, read_tlog, start_sitl

from slot_companion.config import load_config
from slot_companion.runtime.mission import Mission

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

N_PACKETS = 100_000
#: About 5 000 packets/s, half to each port, over ~21 s of the flight. At 10 000/s a CI check in a slow hour
#: (2026-12-22, bench cycle median 6.5 ms against 3.6) starved the control worker: cycles up to 175 ms, states up
#: to 0.5 s old, and the vehicle swung down into the altitude failsafe (0.44 m), twice in 3 runs; the receivers'
#: parsing of the flood is on the same two cores (docs/results/faults.md)
FUZZ_START_S = 3.5  # s after the start: the companion is in OFFBOARD at ~2.8 s
MISSION_S = 23.0  # s of tracking: the fuzz ends before the landing

FUZZER = r"""
import math, random, socket, sys, time
from pymavlink.dialects.v20 import common as mav

ports = [int(p) for p in sys.argv[1].split(",")]
n, t_start = int(sys.argv[2]), float(sys.argv[3])
rng = random.Random(7)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

class Buf:
    def write(self, b): pass
def enc(sysid, compid, msg):
    m = mav.MAVLink(Buf(), srcSystem=sysid, srcComponent=compid)
    return msg.pack(m)

nan = float("nan")
valid = [
    enc(1, 1, mav.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3)),
    enc(1, 1, mav.MAVLink_local_position_ned_message(1000, 0, 0, -1.5, 0, 0, 0)),
    enc(1, 1, mav.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])),
]
wrong = [  # (kind, frame)
    ("second_autopilot", enc(42, 1, mav.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3))),
    ("spoofed_ack", enc(42, 1, mav.MAVLink_command_ack_message(400, 0, 0, 0, 191, 1))),
    ("spoofed_timesync", enc(42, 1, mav.MAVLink_timesync_message(0, 123456789))),
    ("foreign_nan", enc(42, 1, mav.MAVLink_local_position_ned_message(5, nan, nan, nan, 0, 0, 0))),
    ("foreign_time_back", enc(42, 1, mav.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0]))),
    ("own_id_nan", enc(1, 1, mav.MAVLink_local_position_ned_message(0, nan, 0.0, nan, 0, 0, 0))),
    ("own_id_absurd", enc(1, 1, mav.MAVLink_local_position_ned_message(0, 1e9, -1e9, 5e8, 0, 0, 0))),
    ("own_id_non_unit_q",
     enc(1, 1, mav.MAVLink_attitude_quaternion_message(0, 3.0, 1.0, -2.0, 0.5, 0, 0, 0, [0, 0, 0, 0]))),
]
while time.monotonic() < t_start:
    time.sleep(0.01)
sent = {"random": 0, "mutated": 0}
t0 = time.monotonic()
for i in range(n):
    r = rng.random()
    if r < 0.3:
        pkt = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280)))
        sent["random"] += 1
    elif r < 0.6:
        b = bytearray(rng.choice(valid + [w for _, w in wrong]))
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.getrandbits(8)
        pkt = bytes(b)
        sent["mutated"] += 1
    else:
        kind, pkt = wrong[rng.randrange(len(wrong))]
        sent[kind] = sent.get(kind, 0) + 1
    sock.sendto(pkt, ("127.0.0.1", ports[i % len(ports)]))
    if i % 200 == 199:
        time.sleep(0.04)  # about 5 000 packets/s in all (N_PACKETS)
print(sent, round(time.monotonic() - t0, 1))
"""


async def _fly(cfg, sitl, tmp_path):
    from slot_companion.runtime.service import serve

    return await serve(
        cfg, url=f"udpin:127.0.0.1:{sitl.companion_port}", camera_url=f"sitl://127.0.0.1:{sitl.camera_port}",
        mission=Mission(duration_s=MISSION_S), log_dir=str(tmp_path), start_mode="auto", install_signal_handlers=False,
    )  # fmt: skip


def _fly_under_fuzz(tmp_path):
    cfg = load_config([], [*FLIGHT_SET, f"runtime.state_dir={tmp_path}"])
    sitl = start_sitl(tmp_path, scenario="station", duration_s=90.0, udpin_endpoints=1)
    ports = f"{sitl.companion_port},{sitl.extra_ports[0]}"
    t_fuzz = str(time.monotonic() + FUZZ_START_S)
    fuzzer = subprocess.Popen([sys.executable, "-c", FUZZER, ports, str(N_PACKETS), t_fuzz],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        result, log_path = asyncio.run(_fly(cfg, sitl, tmp_path))
        out, err = fuzzer.communicate(timeout=60)
    finally:
        fuzzer.kill()
        sitl_rc = sitl.stop()
    return cfg, result, log_path, sitl, sitl_rc, out, err


@pytest.mark.slow
def test_100k_hostile_packets_in_flight_are_refused_and_counted_and_the_stream_holds(tmp_path):
    cfg, result, log_path, sitl, sitl_rc, out, err = _fly_under_fuzz(tmp_path)
    assert "Traceback" not in err and out.strip(), err
    c = result.counters
    link = c["link"]
    print({"result": result.status, "rate_hz": c.get("setpoint_rate_hz"), "gap_s": c.get("max_setpoint_gap_s"),
           "malformed": link["malformed"], "rejected_by_source": link["rejected_by_source"],
           "telemetry_rejected": c.get("telemetry_rejected"), "fuzzer": out.strip()})  # fmt: skip
    assert result.status == "completed", (result.status, result.reason)
    sitl_log = sitl.err_path.read_text()
    assert sitl_rc in (0, None) and "Traceback" not in sitl_log
    m = re.search(r"MAVLink: (\d+) messages handled, (\d+) malformed, (\d+) foreign datagrams; refused: (\d+) bad "
                  r"values, (\d+) not for us, (\d+) own or zero id", sitl_log)  # fmt: skip
    assert m, sitl_log[-2000:]
    sitl_counts = dict(zip(("messages", "malformed", "foreign", "bad_values", "not_for_us", "own_or_zero_id"),
                           map(int, m.groups())))  # fmt: skip
    print("sitl", sitl_counts)
    # the SITL refused them too: measured 40 090 malformed, 11 085 under its own id (system 1)
    assert sitl_counts["malformed"] >= 10_000 and sitl_counts["own_or_zero_id"] >= 1_000, sitl_counts
    # the stream keeps its rate: measured 98.8 Hz, largest gap 79 ms (load 0.2; without the fuzz 20-40 ms);
    # bounds 90 Hz and 0.15 s (COM_OF_LOSS_T is 0.5 s)
    assert c["setpoint_rate_hz"] >= 90.0 and c["max_setpoint_gap_s"] <= 0.15, c
    # refused and counted by kind: garbage and flipped bytes as malformed, the second system by type,
    # and the autopilot-id messages with impossible values by the telemetry's checks
    assert link["malformed"] >= 10_000, link  # measured 66 534 of ~60 000 garbage + mutated (some split in two)
    by_src = link["rejected_by_source"]
    for name in ("HEARTBEAT", "COMMAND_ACK", "TIMESYNC", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
        assert by_src.get(name, 0) >= 100, (name, by_src)  # measured 2 400-2 500 each
    assert c["telemetry_rejected"] >= 1_000, c["telemetry_rejected"]  # measured 7 292 (NaN, absurd, non-unit q)
    # every setpoint on the wire finite and in bounds; the vehicle landed and disarmed
    counts = check_setpoints(read_tlog(Path(log_path).with_suffix(".tlog")), cfg)
    assert sum(counts.values()) >= 1_000, counts
    samples, _ = ground_truth(sitl.gt_path)
    assert not samples[-1]["armed"] and samples[-1]["landed_state"] == 1
    assert np.isfinite([s["pos_w_m"] for s in samples]).all()
