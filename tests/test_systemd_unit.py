"""systemd/slot-companion.service: it verifies, it runs the pilot start mode, and under its own restart rules a
process that ends after a preemption, a failsafe or a crash never leads to a vehicle armed by itself."""

from __future__ import annotations

import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from gcs_pilot import Pilot

from sitl.runner import RunnerOptions, start_in_thread
from slot_companion.cli import build_parser
from slot_companion.evaluation.sitl_mission import free_port
from slot_companion.runtime.service import EXIT_CODES, EXIT_ERROR, EXIT_OK, EXIT_PREEMPTED, EXIT_REFUSED

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "slot-companion.service"
CLEAN_SIGNALS = {signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE}  # systemd.service(5)


def unit_settings(path: Path = UNIT) -> dict[str, list[str]]:
    """key -> values (in order) of a unit file, all sections together."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def systemd_restarts(unit: dict, exit_code: int | None = None, sig: int | None = None) -> bool:
    """Would systemd restart the service after this end (``Restart=`` semantics of systemd.service(5))?"""
    policy = unit["Restart"][-1]
    prevent = {int(v) for v in " ".join(unit.get("RestartPreventExitStatus", [])).split() if v.isdigit()}
    if sig is not None:
        unclean = sig not in CLEAN_SIGNALS
        return policy in ("always", "on-failure", "on-abnormal", "on-abort") and unclean or policy == "always"
    if exit_code in prevent:
        return False
    if policy == "always":
        return True
    return policy == "on-failure" and exit_code != 0


def _exec_start_argv(unit: dict) -> list[str]:
    argv = shlex.split(unit["ExecStart"][-1])
    assert Path(argv[0]).name == "slot-companion" and argv[1] == "run"
    return argv[1:]


def test_the_unit_runs_the_pilot_start_mode_with_safe_restart_rules():
    unit = unit_settings()
    args = build_parser().parse_args(_exec_start_argv(unit))
    assert args.start_mode == "pilot"  # named in the unit: no configuration file can make it fly by itself
    assert unit["Type"] == ["notify"] and int(unit["WatchdogSec"][0]) > 0
    assert int(unit["StartLimitBurst"][0]) <= 5 and int(unit["StartLimitIntervalSec"][0]) >= 60
    for status, code in EXIT_CODES.items():
        assert systemd_restarts(unit, exit_code=code) == (status == "error"), status
    assert systemd_restarts(unit, sig=signal.SIGKILL) and systemd_restarts(unit, sig=signal.SIGSEGV)  # a crash
    assert not systemd_restarts(unit, sig=signal.SIGTERM)  # systemctl stop
    for key in ("ProtectKernelTunables", "ProtectKernelModules", "ProtectControlGroups", "NoNewPrivileges"):
        assert unit[key] == ["yes"], key
    assert unit["CapabilityBoundingSet"] == [""] and "AF_PACKET" not in unit["RestrictAddressFamilies"][0]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_systemd_analyze_verifies_the_unit(tmp_path):
    exe = Path(sys.executable).with_name("slot-companion")
    text = UNIT.read_text().replace("/opt/slot-companion/.venv/bin/slot-companion", str(exe))
    (tmp_path / UNIT.name).write_text(text)
    proc = subprocess.run(["systemd-analyze", "verify", str(tmp_path / UNIT.name)], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def _without(argv: list[str], *options: str) -> list[str]:
    """``argv`` without the named options and their values."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in options:
            skip = True
        else:
            out.append(a)
    return out


def _companion(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "slot_companion", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


def _arm_events(runner) -> int:
    return sum(1 for _, msg in runner.vehicle.autopilot.events if msg == "armed")


@pytest.mark.slow
def test_after_a_preemption_no_process_under_the_unit_rules_arms_the_vehicle(tmp_path):
    unit = unit_settings()
    cport, gport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    runner, thread, stop = start_in_thread(RunnerOptions(
        scenario=None, endpoints=(f"udpout:127.0.0.1:{cport}", f"udpout:127.0.0.1:{gport}"), camera=False))  # fmt: skip
    pilot = Pilot(gport)
    common = ["--url", f"udpin:127.0.0.1:{cport}", "--camera", "none", "--log-dir", str(tmp_path),
              "--set", f"runtime.state_dir={tmp_path}", "--set", "runtime.flight_altitude_m=1.0"]  # fmt: skip
    procs: list[subprocess.Popen] = []
    try:
        # 1. an auto mission (named explicitly), preempted by the pilot in OFFBOARD: exit 3, no restart
        auto = _companion(["run", "--start-mode", "auto", "--duration", "60", *common])
        procs.append(auto)
        pilot.wait(lambda: pilot.mode == "OFFBOARD", 60.0, "the companion's OFFBOARD")
        pilot.set_mode("POSCTL")
        out, _ = auto.communicate(timeout=30)
        assert auto.returncode == EXIT_PREEMPTED and "preempted" in out, out
        assert not systemd_restarts(unit, exit_code=auto.returncode)
        pilot.land()
        assert _arm_events(runner) == 1
        # 2. the unit's own command (pilot mode) on the landed vehicle: crash it (SIGKILL), the unit's rules
        #    restart it, stop it (SIGTERM) -> exit 0, no restart. Neither process arms or takes off.
        argv = _without(_exec_start_argv(unit), "--config", "--camera", "--log-dir")  # this machine's instead
        run = _companion(argv + common)
        procs.append(run)
        pilot.pump(6.0)
        run.kill()
        run.communicate(timeout=10)
        assert systemd_restarts(unit, sig=-run.returncode)
        time.sleep(float(unit["RestartSec"][0]) / 5)
        run = _companion(argv + common)
        procs.append(run)
        pilot.pump(6.0)
        run.send_signal(signal.SIGTERM)
        out, _ = run.communicate(timeout=20)
        assert run.returncode == EXIT_OK and "pilot session stopped" in out, out
        assert not systemd_restarts(unit, exit_code=run.returncode)
        # 3. an auto process started by hand on the same autopilot boot refuses: the vehicle has flown
        again = _companion(["run", "--start-mode", "auto", "--duration", "10", *common])
        procs.append(again)
        out, _ = again.communicate(timeout=60)
        assert again.returncode == EXIT_REFUSED and "flown since the autopilot booted" in out, out
        assert _arm_events(runner) == 1 and not pilot.armed and not runner.vehicle.autopilot.armed
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        pilot.close()
        stop.set()
        thread.join(5.0)
        runner.close()


def test_exit_codes_are_distinct_and_only_error_restarts():
    assert len(set(EXIT_CODES.values()) - {EXIT_OK}) == len(EXIT_CODES) - 2  # completed and stopped share 0
    assert EXIT_CODES["error"] == EXIT_ERROR
