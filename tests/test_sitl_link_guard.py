"""No stranger redirects a link (issue 14): the SITL's MAVLink endpoints keep talking to their peer when
another socket sends garbage, mutated or truncated packets, messages claiming the SITL's own id (a
"second autopilot"), or valid messages from a foreign system.

The rule (sitl/mavlink_server.py ``_Endpoint.offer``): only a datagram of valid MAVLink (CRC ok, nothing
truncated, no message claiming the SITL's own sysid/compid or sysid 0) may move a link, and only away
from a remote that has been silent for ``peer_timeout_s`` (the configured udpout address may always take
its link back, and a link whose remote went silent falls back to it). Datagrams refused are dropped and
counted as ``foreign_datagrams``.
"""

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.mavlink_server import MavlinkServer, _Endpoint
from sitl.runner import RunnerOptions, start_in_thread
from sitl.vehicle import SimVehicle

HB_PERIOD_US = 100_000  # the SITL's heartbeat at 10 Hz in these tests


class _Sock:
    """A UDP socket with a MAVLink 2 encoder for (sysid, compid) that counts the SITL's heartbeats."""

    def __init__(self, sysid=245, compid=190, to=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.to = to
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.heartbeats = 0
        self.datagrams = 0
        self.acks = []

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def write(self, buf):
        self.sock.sendto(buf, self.to)

    def raw(self, data: bytes):
        self.sock.sendto(data, self.to)

    def pump(self):
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            self.to = self.to or addr
            self.datagrams += 1
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                    self.heartbeats += 1
                elif m.get_type() == "COMMAND_ACK":
                    self.acks.append(m)

    def close(self):
        self.sock.close()


def _fuzz_packets(rng: np.random.Generator, n: int, foreign: bool = True) -> list[bytes]:
    """Seeded hostile datagrams: garbage, mutated and truncated valid packets, the SITL's own id, sysid 0,
    and (``foreign``) a foreign system's valid commands (arm; stop the heartbeat), MAVLink 1."""

    def enc(sysid, compid, msg, v1=False):
        m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if v1:
            m.WIRE_PROTOCOL_VERSION = "1.0"
        return msg.pack(m, force_mavlink1=v1)

    hb_gcs = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    hb_ap = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 81, 0, 4, 3)
    arm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    no_hb = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, -1, 0, 0, 0, 0, 0)
    valid = [enc(77, 190, hb_gcs), enc(77, 190, arm), enc(77, 1, no_hb), enc(1, 1, hb_ap), enc(1, 1, arm),
             enc(0, 0, hb_gcs), enc(0, 190, arm), enc(78, 190, hb_gcs, v1=True)]  # fmt: skip
    plain = valid if foreign else valid[3:7]  # sent as they are (without foreign: own id and sysid 0 only)
    out = []
    for _ in range(n):
        k = int(rng.integers(0, 5))
        pkt = valid[int(rng.integers(0, len(valid)))]  # broken below: never valid
        if k == 0:
            out.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        elif k == 1:  # mutated: 1-3 bytes changed
            b = bytearray(pkt)
            for i in rng.integers(0, len(b), int(rng.integers(1, 4))):
                b[i] ^= int(rng.integers(1, 256))
            out.append(bytes(b))
        elif k == 2:  # truncated
            out.append(pkt[: int(rng.integers(1, len(pkt)))])
        elif k == 3:  # valid packet + trailing garbage
            out.append(pkt + rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes())
        else:
            out.append(plain[int(rng.integers(0, len(plain)))])
    return out


# ------------------------------------------------------------------ the rule, without traffic
def test_endpoint_offer_rule():
    ep = _Endpoint("udpout:localhost:9", 1, 1)
    try:
        home, stranger, newcomer = ("127.0.0.1", 9), ("127.0.0.1", 4000), ("127.0.0.1", 4001)
        # the home counts as heard at the endpoint's start (monotonic s); the rule is checked from a start whose sums
        # below are exact in binary floating point: from the clock's own (16379.42 s in a CI run) "exactly the
        # timeout" came out 2e-12 s longer than it
        t0 = ep.remote_heard_s = 1024.0
        assert ep.remote == home and ep.remote_alive(t0)  # the configured peer counts as heard at start
        assert not ep.offer(stranger, t0 + 1.0)  # the remote is alive: refused
        assert ep.offer(home, t0 + 2.0) and ep.remote == home  # the remote itself: alive again
        assert not ep.offer(stranger, t0 + 2.0 + ep.peer_timeout_s)  # silent for exactly the timeout: still alive
        assert ep.offer(stranger, t0 + 2.1 + ep.peer_timeout_s) and ep.remote == stranger  # silent: taken over
        assert not ep.offer(newcomer, t0 + 3.0 + ep.peer_timeout_s)  # now the stranger's link, alive
        assert ep.offer(home, t0 + 3.0 + ep.peer_timeout_s) and ep.remote == home  # home takes it back at once
        ep.offer(stranger, t0 + 10.0 + ep.peer_timeout_s)
        assert ep.remote == stranger and not ep.fall_back(t0 + 11.0 + ep.peer_timeout_s)
        assert ep.fall_back(t0 + 10.1 + 2 * ep.peer_timeout_s) and ep.remote == home  # stranger silent: home
    finally:
        ep.close()
    ep = _Endpoint("udpin:127.0.0.1:0", 1, 1)
    try:
        assert ep.remote is None and not ep.remote_alive(0.0) and not ep.fall_back(100.0)
        assert ep.offer(("127.0.0.1", 5000), 100.0) and ep.remote == ("127.0.0.1", 5000)  # first valid sender
        assert not ep.offer(("127.0.0.1", 5001), 101.0)
    finally:
        ep.close()


def test_a_strangers_truncated_packet_cannot_swallow_the_peers_next_packet():
    v = SimVehicle(rng=np.random.default_rng(0))
    peer = _Sock()
    server = MavlinkServer(v, [f"udpout:127.0.0.1:{peer.port}"])
    stranger = _Sock(sysid=77, to=("127.0.0.1", server.endpoints[0].local_port))
    peer.to = stranger.to
    try:
        stranger.raw(b"\xfd\xff\x00\x00\x00\x4d\xbe")  # a MAVLink 2 header announcing 255 bytes, then nothing
        time.sleep(0.01)
        server.service()
        peer.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[math.nan] * 6)
        time.sleep(0.01)
        server.service()
        time.sleep(0.01)
        peer.pump()
        assert [a.command for a in peer.acks] == [mav.MAV_CMD_REQUEST_MESSAGE]
        assert server.stats["foreign_datagrams"] == 1 and server.stats["malformed"] == 1
    finally:
        server.close()
        peer.close()
        stranger.close()


def test_only_valid_mavlink_from_a_plausible_peer_can_take_a_silent_link():
    v = SimVehicle(rng=np.random.default_rng(0))
    server = MavlinkServer(v, ["udpout:127.0.0.1:9"])
    ep, stranger = server.endpoints[0], ("127.0.0.1", 4000)
    try:
        ep.remote_heard_s = -math.inf  # the configured peer has been silent for ever
        for pkt in _fuzz_packets(np.random.default_rng(3), 2000, foreign=False):
            server._handle_bytes(ep, pkt, stranger)
        s = server.stats
        assert ep.remote == ("127.0.0.1", 9) and s["remote_switches"] == 0 and s["foreign_datagrams"] == 2000
        assert s["own_or_zero_id"] > 0 and s["messages"] == 0 and not v.armed  # nothing was obeyed
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        server._handle_bytes(ep, hb.pack(mav.MAVLink(None, srcSystem=77, srcComponent=190)), stranger)
        assert ep.remote == stranger and s["remote_switches"] == 1 and s["messages"] == 1
    finally:
        server.close()


# ------------------------------------------------------------------ over UDP, in real time
def _run(seconds, peer, stranger=None, fuzz=None, talkers=None, hb_period_s=1.0):
    """Pump both sockets for ``seconds``; each of ``talkers`` (default: the peer) sends a GCS heartbeat
    every ``hb_period_s``, the stranger sends ``fuzz`` datagrams spread over the window. Returns the
    SITL heartbeats the peer and the stranger received."""
    talkers = (peer,) if talkers is None else talkers
    hb0, shb0 = peer.heartbeats, stranger.heartbeats if stranger else 0
    t0 = time.monotonic()
    next_hb = t0
    fuzz = list(fuzz or [])
    n_fuzz = len(fuzz)
    while (elapsed := time.monotonic() - t0) < seconds:
        if time.monotonic() >= next_hb:
            for t in talkers:
                t.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            next_hb += hb_period_s
        # all of it by the window's last tick, however long a tick takes (at a fixed count per 5 ms tick, a
        # slower loop sent only 2560-2664 of 3000 in the window)
        due = n_fuzz if elapsed + 0.01 >= seconds else math.ceil(n_fuzz * elapsed / seconds)
        while fuzz and n_fuzz - len(fuzz) < due:
            stranger.raw(fuzz.pop())
        peer.pump()
        if stranger:
            stranger.pump()
        time.sleep(0.005)
    while fuzz:  # a tick that ran past the window's end
        stranger.raw(fuzz.pop())
    return peer.heartbeats - hb0, (stranger.heartbeats - shb0) if stranger else 0


@pytest.mark.slow
def test_garbage_and_foreign_packets_from_another_socket_do_not_redirect_the_stream():
    peer = _Sock()
    runner, thread, stop = start_in_thread(
        RunnerOptions(scenario=None, camera=False, endpoints=(f"udpout:127.0.0.1:{peer.port}",))
    )
    ep = runner.mavlink.endpoints[0]
    stranger = _Sock(sysid=77, to=("127.0.0.1", ep.local_port))
    try:
        t_end = time.monotonic() + 5.0
        while peer.to is None:
            assert time.monotonic() < t_end, "no heartbeat from the SITL"
            peer.pump()
            time.sleep(0.01)
        peer.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, HB_PERIOD_US, *[math.nan] * 5)
        _run(0.5, peer)
        before, _ = _run(2.0, peer, stranger)
        fuzz = _fuzz_packets(np.random.default_rng(14), 3000)
        during, s_during = _run(2.0, peer, stranger, fuzz)
        after, s_after = _run(2.0, peer, stranger)
        s = runner.mavlink.stats
        print(
            f"SITL heartbeats to the peer in 2 s: {before} before, {during} during 3000 hostile datagrams, "
            f"{after} after; to the stranger: {stranger.datagrams} datagrams; foreign_datagrams "
            f"{s['foreign_datagrams']}, own_or_zero_id {s['own_or_zero_id']}, malformed {s['malformed']}"
        )
        assert before >= 15 and during >= before - 3 and after >= before - 3
        assert stranger.datagrams == 0 and s_during == s_after == 0
        assert ep.remote == ("127.0.0.1", peer.port) and s["remote_switches"] == 0
        assert not runner.vehicle.armed  # the foreign system's ARM was never obeyed
        # loopback UDP drops some of a 3000-datagram burst on a busy machine (measured 2816-3000 counted)
        assert s["foreign_datagrams"] >= 2700 and s["own_or_zero_id"] > 0 and s["handler_errors"] == 0

        # a silent peer's link may be taken by a newcomer with valid MAVLink, and falls back home after it
        ep.peer_timeout_s = 0.5
        _run(1.0, peer, stranger, talkers=())  # the peer goes quiet (still listening)
        _run(0.3, peer, stranger, talkers=(stranger,), hb_period_s=0.1)  # a newcomer talks
        to_peer, to_stranger = _run(0.5, peer, stranger, talkers=(stranger,), hb_period_s=0.1)
        assert ep.remote == ("127.0.0.1", stranger.port) and to_stranger >= 4 and to_peer == 0
        _run(0.8, peer, stranger, talkers=())  # the newcomer goes quiet too: back to the configured peer
        to_peer, to_stranger = _run(0.5, peer, stranger, talkers=())
        assert ep.remote == ("127.0.0.1", peer.port) and to_peer >= 4 and to_stranger == 0
        assert runner.mavlink.stats["remote_switches"] == 2
    finally:
        stop.set()
        thread.join(5.0)
        runner.close()
        peer.close()
        stranger.close()


@pytest.mark.slow
@pytest.mark.asyncio
async def test_an_unmodified_mavsdk_client_still_finds_the_vehicle_after_a_fuzz_burst():
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    runner, thread, stop = start_in_thread(
        RunnerOptions(scenario=None, camera=False, endpoints=(f"udpout:127.0.0.1:{port}",))
    )
    stranger = _Sock(sysid=77, to=("127.0.0.1", runner.mavlink.endpoints[0].local_port))
    drones = []

    async def connect():
        drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        drones.append(drone)
        await drone.add_any_connection(f"udpin://0.0.0.0:{port}")
        return await drone.first_autopilot(timeout_s=10.0)

    try:
        system = await connect()
        assert system is not None
        for i, pkt in enumerate(_fuzz_packets(np.random.default_rng(7), 2000)):  # the burst, MAVSDK connected
            stranger.raw(pkt)
            if i % 100 == 99:
                await asyncio.sleep(0.02)  # ~0.4 s in all: no socket buffer overflows
        await asyncio.sleep(1.0)
        stranger.pump()
        assert await system.is_connected() and stranger.datagrams == 0
        drones.pop().destroy()
        system = await connect()  # a client started after the burst finds the vehicle too
        assert system is not None and await system.is_connected()
        assert runner.mavlink.stats["remote_switches"] == 0 and runner.mavlink.stats["foreign_datagrams"] >= 1900
    finally:
        for d in drones:
            d.destroy()
        stop.set()
        thread.join(5.0)
        runner.close()
        stranger.close()
