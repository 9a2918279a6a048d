"""`slot-sitl` / `python -m sitl`: runs, logs ground truth, stops cleanly on SIGTERM, rejects bad input."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _sitl(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ports = ["--companion-port", str(_free_port()), "--gcs-port", str(_free_port())]
    return [sys.executable, "-m", "sitl", *ports, *args], env


def test_runs_a_scenario_with_camera_and_logs_ground_truth(tmp_path):
    log = tmp_path / "gt.jsonl"
    cmd, env = _sitl("--scenario", "ellipse", "--duration", "1.0", "--camera-port", str(_free_port(socket.SOCK_STREAM)),
                     "--log", str(log), "--seed", "3")  # fmt: skip
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    header, rows = lines[0]["header"], lines[1:]
    assert header["scenario"] == "ellipse" and header["seed"] == 3 and header["gimbal_axes"] == ["tilt"]
    assert 45 <= len(rows) <= 55  # 50 Hz for 1 s
    row = rows[-1]
    assert set(row) >= {"t_s", "pos_w_m", "q_wb", "gimbal_rad", "object_pos_w_m", "R_w_c", "mode", "armed"}
    assert row["pos_w_m"][:2] == pytest.approx([0.4, 0.0])  # the scenario's start pose, landed
    assert row["object_pos_w_m"] == pytest.approx([2.0, 0.0, 0.1], abs=1e-6)  # waits 10 s at (2, 0)
    assert "frames" in r.stderr and "0 frames" not in r.stderr


def test_sigterm_stops_cleanly(tmp_path):
    log = tmp_path / "gt.jsonl"
    cmd, env = _sitl("--scenario", "none", "--duration", "600", "--log", str(log))
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 2000):
            time.sleep(0.1)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "stopped" in err and "Traceback" not in err
    for line in log.read_text().splitlines():
        json.loads(line)  # complete lines only


@pytest.mark.parametrize(
    "args,words",
    [
        (["--scenario", "no_such_scenario"], "unknown scenario"),
        (["--airframe", "/no/such/airframe.yaml"], "cannot read airframe"),
        (["--speed", "0"], "--speed"),
        (["--duration", "-1"], "--duration"),
        (["--mavlink", "tcp:1.2.3.4"], "endpoint"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, words):
    cmd, env = _sitl(*args, "--no-camera")
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr


def test_a_clock_too_slow_to_keep_up_slips_and_the_ground_truth_says_how_much(tmp_path, monkeypatch):
    """A 1 s stall of the wall clock (a starved process) is not caught up: the clock slips by it, counted in
    each later ground-truth row's ``slipped_s``, and the mission summary adds it to the offboard time."""
    import types

    import sitl.runner as runner_mod
    from slot_companion.config import load_config
    from slot_companion.evaluation.sitl_mission import ground_truth_summary

    calls = [0]

    def monotonic():  # 1 ms of wall time per call, and a 1 s stall at the 300th call
        calls[0] += 1
        return 0.001 * calls[0] + (1.0 if calls[0] >= 300 else 0.0)

    monkeypatch.setattr(runner_mod, "time", types.SimpleNamespace(monotonic=monotonic))
    log = tmp_path / "gt.jsonl"
    opts = runner_mod.RunnerOptions(scenario=None, endpoints=(f"udpout:127.0.0.1:{_free_port()}",), camera=False,
                                    log_path=log, duration_s=0.6)  # fmt: skip
    with runner_mod.SitlRunner(opts) as r:
        assert r.run() is runner_mod.RunStatus.DURATION
        assert r.overruns == 1 and 0.99 < r.slipped_s < 1.01  # the stall, less < 1 step the loop had not run
    rows = [json.loads(s) for s in log.read_text().splitlines()[1:]]
    slips = sorted({row["slipped_s"] for row in rows})
    assert slips[0] == 0.0 and len(slips) == 2 and 0.99 < slips[1] < 1.01
    # the same log, as if flown in OFFBOARD: the summary gives the simulated and the slipped seconds apart
    log.write_text("\n".join(json.dumps(dict(row, mode="OFFBOARD")) for row in rows) + "\n")
    gt = ground_truth_summary(log, load_config([]).camera)
    assert gt["offboard_slipped_s"] == round(slips[1], 2)
    assert abs(gt["offboard_s"] - (rows[-1]["t_s"] - rows[0]["t_s"])) < 0.01
