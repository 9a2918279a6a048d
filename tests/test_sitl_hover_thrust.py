"""The SITL's hover thrust follows its airframe file: MPC_THR_HOVER (reported over the PARAM protocol) is
the airframe's m g / max thrust, the vehicle really hovers there, and another airframe is one option away
(`slot-sitl --airframe hover_plus10`, RunnerOptions(airframe=...)): the bundled test airframe hovers at
0.495, 10 % above the default's 0.45."""

import dataclasses
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.airframe import load_airframe
from sitl.mavlink_server import MavlinkServer
from sitl.vehicle import SimVehicle

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_HOVER = 0.45


class _Peer:
    """A MAVLink 2 ground station on a free local UDP port that answers whoever writes to it."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.remote = None
        self.mav = mav.MAVLink(self, srcSystem=245, srcComponent=190)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.remote)

    def wait(self, mtype: str, cond=lambda m: True, timeout=5.0, between=None):
        """First ``mtype`` message meeting ``cond``; ``between()`` runs while waiting (e.g. a lockstep)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if between is not None:
                between()
            try:
                data, self.remote = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == mtype and cond(m):
                    return m
        raise AssertionError(f"no {mtype} within {timeout} s")

    def read_param(self, name: str, between=None) -> float:
        self.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name, between=between).param_value


def test_bundled_test_airframe_hovers_ten_percent_above_the_default():
    default, plus10 = load_airframe(), load_airframe("hover_plus10")
    assert default.hover_thrust == pytest.approx(DEFAULT_HOVER, abs=1e-4)
    assert plus10.hover_thrust == pytest.approx(1.1 * default.hover_thrust, rel=1e-5)  # 0.495
    assert plus10.mass_kg == default.mass_kg and plus10.inertia_diag_kg_m2 == default.inertia_diag_kg_m2
    assert SimVehicle(plus10).autopilot.params["MPC_THR_HOVER"] == pytest.approx(0.495, abs=1e-6)


@pytest.mark.parametrize("field,factor", [("mass_kg", 1.1), ("omega_max_rad_s", 1.1**-0.5)])
def test_mpc_thr_hover_over_param_request_read_follows_the_airframe(field, factor):
    """A vehicle built with 10 % more weight, or 10 % less rotor thrust, reports MPC_THR_HOVER 0.495."""
    base = load_airframe()
    af = dataclasses.replace(base, **{field: getattr(base, field) * factor})
    v = SimVehicle(af, rng=np.random.default_rng(0))
    peer = _Peer()
    server = MavlinkServer(v, [f"udpout:127.0.0.1:{peer.port}"])

    def lockstep():
        v.step(0.004)
        server.service()

    try:
        peer.wait("HEARTBEAT", between=lockstep)
        hover = peer.read_param("MPC_THR_HOVER", between=lockstep)
    finally:
        server.close()
        peer.sock.close()
    assert hover == pytest.approx(0.495, abs=1e-6)  # float32 on the wire
    assert hover == pytest.approx(af.hover_thrust, abs=1e-4)


@pytest.mark.parametrize("name", ["default", "hover_plus10"])
def test_the_vehicle_hovers_at_mpc_thr_hover(name):
    """Thrust normalized by MPC_THR_HOVER hovers: what a companion seeding its thrust map from it relies on."""
    v = SimVehicle(load_airframe(name), rng=np.random.default_rng(0), start_pos_w_m=(0, 0, 2), in_air=True)
    hover = v.autopilot.params["MPC_THR_HOVER"]
    v.set_mode("AUTO.LOITER")
    thrusts = []
    for _ in range(300):  # 3 s of position hold
        v.step(0.01)
        thrusts.append(v.autopilot.last_thrust_sp)
    assert np.mean(thrusts[100:]) == pytest.approx(hover, rel=2e-3)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    v.set_attitude_target(level, hover)
    v.set_mode("OFFBOARD")
    z0 = v.pos_w_m[2]
    for _ in range(300):  # 3 s of open-loop thrust = MPC_THR_HOVER
        v.set_attitude_target(level, hover)
        v.step(0.01)
    assert abs(v.pos_w_m[2] - z0) < 0.02 and abs(v.vel_w_m_s[2]) < 0.01


def test_slot_sitl_airframe_option_reports_the_airframes_hover_thrust(tmp_path):
    """`slot-sitl --airframe hover_plus10`: a ground station reads MPC_THR_HOVER = 0.495."""
    peer = _Peer()
    log = tmp_path / "gt.jsonl"
    cmd = [sys.executable, "-m", "sitl", "--airframe", "hover_plus10", "--scenario", "none", "--no-camera",
           "--companion-port", str(peer.port), "--gcs-port", "0", "--duration", "3", "--log", str(log)]  # fmt: skip
    p = subprocess.Popen(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT)), stderr=subprocess.PIPE, text=True)
    try:
        peer.wait("HEARTBEAT", timeout=10.0)
        hover = peer.read_param("MPC_THR_HOVER")
        _, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
        peer.sock.close()
    assert p.returncode == 0, err
    assert hover == pytest.approx(0.495, abs=1e-6)
    assert '"airframe": "quad330-hover-plus10"' in log.read_text().splitlines()[0]
