"""slot_companion.mavlink.link against a scripted pymavlink peer on loopback UDP (free ports)."""

from __future__ import annotations

import asyncio
import contextlib
import math

import pytest
from pymavlink.dialects.v20 import common as mav

from slot_companion.mavlink.link import LinkError, MavlinkLink, parse_url, px4_mode_name, signing_key

KEY_HEX = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


class FakePeer(asyncio.DatagramProtocol):
    """A scripted autopilot: records what it receives; ``on_command`` decides the ACK (None = no ACK)."""

    def __init__(self, sysid=1, compid=1, key: bytes | None = None) -> None:
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 1 << 40
        self.received: list = []
        self.commands: list = []
        self.on_command = lambda msg: mav.MAV_RESULT_ACCEPTED
        self.transport = None
        self.remote = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def write(self, buf: bytes) -> None:
        self.transport.sendto(buf, self.remote)

    def datagram_received(self, data, addr) -> None:
        self.remote = addr
        for msg in self.mav.parse_buffer(data) or []:
            self.received.append(msg)
            if msg.get_type() == "COMMAND_LONG":
                self.commands.append(msg)
                result = self.on_command(msg)
                if result is not None:
                    self.mav.send(mav.MAVLink_command_ack_message(
                        msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
            elif msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                self.mav.send(mav.MAVLink_timesync_message(msg.ts1 + 5_000_000_000, msg.ts1))  # clock 5 s ahead

    def heartbeat(self, autopilot=mav.MAV_AUTOPILOT_PX4, custom_mode=(6 << 16), armed=True) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.mav.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode, 4, 3))

    def of_type(self, name: str) -> list:
        return [m for m in self.received if m.get_type() == name]


async def _pair(key_hex: str = "", peer_key: bytes | None = None, **link_kw):
    """A link bound to a free loopback port and a peer that writes to it first (udpin, like PX4 SITL)."""
    loop = asyncio.get_running_loop()
    link = await MavlinkLink("udpin:127.0.0.1:0", signing_key_hex=key_hex, **link_kw).start()
    _, peer = await loop.create_datagram_endpoint(lambda: FakePeer(key=peer_key), local_addr=("127.0.0.1", 0))
    peer.remote = link.local_address
    peer.transport.sendto(b"\x00", peer.remote)  # the peer writes first, as PX4 does; the link answers it
    await _until(lambda: link.stats.datagrams > 0)
    return link, peer


@contextlib.asynccontextmanager
async def linked(**kw):
    """``_pair`` as a context manager that closes both ends."""
    link, peer = await _pair(**kw)
    try:
        yield link, peer
    finally:
        await link.close()
        peer.transport.close()


async def _until(cond, timeout_s=2.0):
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not cond():
        assert asyncio.get_running_loop().time() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


@pytest.mark.asyncio
async def test_heartbeat_identity_and_autopilot_recognition():
    async with linked(heartbeat_hz=20.0) as (link, peer):
        # another component (a camera) heartbeating first is not the autopilot, even from compid 1
        peer.heartbeat(autopilot=mav.MAV_AUTOPILOT_INVALID)
        with pytest.raises(LinkError, match="no autopilot heartbeat"):
            await link.wait_autopilot(0.2)
        peer.mav.srcComponent = 7  # an autopilot is recognised by autopilot != INVALID, not by compid
        peer.heartbeat(custom_mode=(4 << 16) | (3 << 24))
        ap = await link.wait_autopilot(1.0)
        assert (ap.system_id, ap.component_id) == (1, 7)
        assert ap.armed and ap.mode == "AUTO.LOITER"
        await _until(lambda: peer.of_type("HEARTBEAT"))
        hb = peer.of_type("HEARTBEAT")[0]
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
        assert hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == mav.MAV_AUTOPILOT_INVALID
        n0 = len(peer.of_type("HEARTBEAT"))
        await asyncio.sleep(0.3)
        assert 3 <= len(peer.of_type("HEARTBEAT")) - n0 <= 9  # 20 Hz for 0.3 s


@pytest.mark.asyncio
async def test_command_ack_after_retry():
    async with linked() as (link, peer):
        peer.on_command = lambda msg: None if msg.confirmation == 0 else mav.MAV_RESULT_ACCEPTED  # first copy lost
        result = await link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1], timeout_s=0.1, retries=3)
        assert result == mav.MAV_RESULT_ACCEPTED
        assert [c.confirmation for c in peer.commands] == [0, 1]
        c = peer.commands[0]
        assert (c.target_system, c.target_component, c.param1) == (1, 1, 1.0)
        assert math.isnan(c.param2) and math.isnan(c.param7)  # unused params are NaN


@pytest.mark.asyncio
async def test_command_timeout_and_refusal_raise_link_error():
    async with linked() as (link, peer):
        peer.on_command = lambda msg: None
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(LinkError, match="no COMMAND_ACK after 3 tries"):
            await link.command(mav.MAV_CMD_NAV_TAKEOFF, timeout_s=0.05, retries=2)
        assert asyncio.get_running_loop().time() - t0 < 1.0
        assert len(peer.commands) == 3
        peer.on_command = lambda msg: mav.MAV_RESULT_DENIED
        with pytest.raises(LinkError, match="MAV_CMD_NAV_TAKEOFF refused: MAV_RESULT_DENIED"):
            await link.command(mav.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1)
        peer.on_command = lambda msg: mav.MAV_RESULT_UNSUPPORTED
        assert await link.set_message_interval(31, 100.0, accept=(mav.MAV_RESULT_UNSUPPORTED,)) == 3
        assert peer.commands[-1].param2 == pytest.approx(1e4)
        with pytest.raises(LinkError, match="no matching LOCAL_POSITION_NED"):
            await link.wait_message("LOCAL_POSITION_NED", 0.05)


@pytest.mark.asyncio
async def test_garbage_bytes_counted_and_stream_survives():
    async with linked() as (link, peer):
        sub = link.subscribe(["HEARTBEAT"])
        good = mav.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3).pack(peer.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        for junk in (b"\xfd\x09garbage!!", bytes(range(256)), bytes(bad_crc), b"\x00" * 40):
            peer.transport.sendto(junk, peer.remote)
        peer.transport.sendto(good, peer.remote)
        msg = await sub.get(1.0)
        assert msg.get_type() == "HEARTBEAT"
        assert link.stats.malformed >= 3  # (the 1-byte hello of _pair is one more)
        assert link.autopilot.known
        sub.close()


@pytest.mark.asyncio
async def test_timesync_offset():
    async with linked() as (link, peer):
        await _until(lambda: link.clock_offset_s is not None)
        assert link.clock_offset_s == pytest.approx(5.0, abs=0.01)
        assert link.to_local_time(105.0) == pytest.approx(100.0, abs=0.01)
        # the peer's TIMESYNC request is answered with our time
        peer.mav.send(mav.MAVLink_timesync_message(0, 123))
        await _until(lambda: any(m.ts1 == 123 and m.tc1 > 0 for m in peer.of_type("TIMESYNC")))


@pytest.mark.asyncio
async def test_signing():
    key = bytes.fromhex(KEY_HEX)
    async with linked(key_hex=KEY_HEX, peer_key=key, heartbeat_hz=20.0) as (link, peer):
        await _until(lambda: peer.of_type("HEARTBEAT"))
        assert peer.mav.signing.goodsig_count > 0 and peer.mav.signing.badsig_count == 0
        peer.heartbeat()  # signed by the peer: accepted
        await link.wait_autopilot(1.0)
        n = link.autopilot.heartbeats
        unsigned = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        peer.transport.sendto(mav.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3).pack(unsigned), peer.remote)
        await _until(lambda: link.stats.malformed >= 1)
        assert link.autopilot.heartbeats == n  # the unsigned heartbeat was rejected


def test_bad_urls_and_keys():
    assert parse_url("udp:0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540)
    assert parse_url("udpout:127.0.0.1:14580") == ("udpout", "127.0.0.1", 14580)
    for url in ("serial:/dev/ttyS0:921600", "udpin:14540", "udpin:host:x", "tcp:1.2.3.4:5760"):
        with pytest.raises(LinkError, match="unsupported MAVLink URL"):
            parse_url(url)
    assert signing_key("") is None and len(signing_key(KEY_HEX)) == 32
    for k in ("abc", "zz" * 32):
        with pytest.raises(LinkError, match="64 hex digits"):
            signing_key(k)
    assert px4_mode_name(6 << 16) == "OFFBOARD" and px4_mode_name((4 << 16) | (6 << 24)) == "AUTO.LAND"
