"""slot_companion.mavlink.link against scripted pymavlink peers on loopback UDP (free ports).

The link's autopilot is (1, 1) unless a test says otherwise; the peers are autopilots or spoofers.
Waits end on the event a test names (a counter reaching a value, a fence message arriving), never
on a byte count that an unrelated packet could satisfy.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from slot_companion.mavlink.link import SIGNING_EPOCH_S, Endpoint, LinkError, MavlinkLink, parse_url, px4_mode_name

KEY = bytes.fromhex("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff")
OTHER_KEY = bytes(range(32))


def now_ts() -> int:
    """The current MAVLink signing timestamp (10 us units since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


def signer(key: bytes | None, sysid: int = 1, compid: int = 1, ts: int | None = None, link_id: int = 0):
    """A MAVLink instance to pack frames with (signed with ``key`` from ``ts``, or unsigned)."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = key, True, link_id
        m.signing.timestamp = now_ts() if ts is None else ts
    return m


def hb(autopilot=mav.MAV_AUTOPILOT_PX4, custom_mode=(6 << 16), armed=True):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode, 4, 3)


class FakePeer(asyncio.DatagramProtocol):
    """A scripted autopilot: records what it receives; ``on_command`` decides the ACK (None = no ACK)."""

    def __init__(self, sysid=1, compid=1, key: bytes | None = None, clock_ahead_s: float = 5.0) -> None:
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = now_ts()
        self.clock_ahead_ns = int(clock_ahead_s * 1e9)
        self.received: list = []
        self.commands: list = []
        self.on_command = lambda msg: mav.MAV_RESULT_ACCEPTED
        self.transport = None
        self.remote = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def write(self, buf: bytes) -> None:
        self.transport.sendto(buf, self.remote)

    def raw(self, data: bytes) -> None:
        self.transport.sendto(data, self.remote)

    def datagram_received(self, data, addr) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            self.received.append(msg)
            if msg.get_type() == "COMMAND_LONG":
                self.commands.append(msg)
                result = self.on_command(msg)
                if result is not None:
                    self.mav.send(mav.MAVLink_command_ack_message(
                        msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
            elif msg.get_type() == "TIMESYNC" and msg.tc1 == 0 and self.clock_ahead_ns is not None:
                self.mav.send(mav.MAVLink_timesync_message(msg.ts1 + self.clock_ahead_ns, msg.ts1))

    def heartbeat(self, **kw) -> None:
        self.mav.send(hb(**kw))

    def of_type(self, name: str) -> list:
        return [m for m in self.received if m.get_type() == name]


async def _peer(link: MavlinkLink, **kw) -> FakePeer:
    _, peer = await asyncio.get_running_loop().create_datagram_endpoint(
        lambda: FakePeer(**kw), local_addr=("127.0.0.1", 0))
    peer.remote = link.local_address
    return peer


@contextlib.asynccontextmanager
async def linked(hello: bool = True, peer_kw: dict | None = None, **link_kw):
    """A udpin link on a free loopback port and an autopilot peer; with ``hello`` the peer heartbeats first
    (as PX4 does) and the wait ends when the link knows the autopilot. Closes both ends."""
    link = await MavlinkLink("udpin:127.0.0.1:0", **link_kw).start()
    peer = await _peer(link, **(peer_kw or {}))
    try:
        if hello:
            peer.heartbeat()
            await link.wait_autopilot(1.0)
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
async def test_heartbeat_identity_and_autopilot_recognition_by_system_and_component():
    async with linked(hello=False, heartbeat_hz=20.0) as (link, peer):
        # from (1, 1) but autopilot INVALID (a camera, a GCS): not the autopilot
        peer.heartbeat(autopilot=mav.MAV_AUTOPILOT_INVALID)
        # autopilots with the wrong component or the wrong system are never the autopilot
        for sysid, compid in ((1, 7), (2, 1)):
            peer.raw(hb().pack(signer(None, sysid, compid)))
        await _until(lambda: link.stats.rejected_by_source["HEARTBEAT"] == 2)
        with pytest.raises(LinkError, match="no autopilot heartbeat"):
            await link.wait_autopilot(0.1)
        peer.heartbeat(custom_mode=(4 << 16) | (3 << 24))
        ap = await link.wait_autopilot(1.0)
        assert (ap.system_id, ap.component_id) == (1, 1)
        assert ap.armed and ap.mode == "AUTO.LOITER" and ap.heartbeats == 1
        peer.raw(hb(armed=False).pack(signer(None, 2, 1)))  # a second autopilot, disarmed
        peer.heartbeat(custom_mode=(4 << 16) | (3 << 24))  # fence
        await _until(lambda: link.autopilot.heartbeats == 2)
        assert link.autopilot.armed and (link.autopilot.system_id, link.autopilot.component_id) == (1, 1)
        assert link.stats.rejected_by_source["HEARTBEAT"] == 3
        await _until(lambda: peer.of_type("HEARTBEAT"))
        ours = peer.of_type("HEARTBEAT")[0]
        assert (ours.get_srcSystem(), ours.get_srcComponent()) == (1, 191)
        assert ours.type == mav.MAV_TYPE_ONBOARD_CONTROLLER and ours.autopilot == mav.MAV_AUTOPILOT_INVALID
        n0 = len(peer.of_type("HEARTBEAT"))
        await asyncio.sleep(0.3)
        assert 3 <= len(peer.of_type("HEARTBEAT")) - n0 <= 9  # 20 Hz for 0.3 s


@pytest.mark.asyncio
async def test_wildcard_target_locks_to_the_first_matching_autopilot():
    async with linked(hello=False, target_component=0) as (link, peer):
        peer.raw(hb().pack(signer(None, 2, 1)))  # the wrong system even with a component wildcard
        peer.raw(hb().pack(signer(None, 1, 7)))  # system 1, any component: this is ours now
        ap = await link.wait_autopilot(1.0)
        assert (ap.system_id, ap.component_id) == (1, 7)
        peer.raw(hb(armed=False).pack(signer(None, 1, 1)))  # another autopilot of system 1 never takes over
        peer.raw(hb().pack(signer(None, 1, 7)))
        await _until(lambda: link.autopilot.heartbeats == 2)
        assert (link.autopilot.component_id, link.autopilot.armed) == (7, True)
        assert link.stats.rejected_by_source["HEARTBEAT"] == 2
    async with linked(hello=False, target_system=0) as (link, peer):  # any system, component 1
        peer.raw(hb().pack(signer(None, 2, 7)))
        peer.raw(hb().pack(signer(None, 2, 1)))
        ap = await link.wait_autopilot(1.0)
        assert (ap.system_id, ap.component_id, ap.heartbeats) == (2, 1, 1)


@pytest.mark.asyncio
async def test_subscriptions_take_the_autopilots_messages_unless_asked_otherwise():
    async with linked() as (link, peer):
        own, anyone = link.subscribe(["SYSTEM_TIME"]), link.subscribe(["SYSTEM_TIME"], from_autopilot_only=False)
        peer.raw(mav.MAVLink_system_time_message(1, 2).pack(signer(None, 1, 50)))  # same system, other component
        peer.raw(mav.MAVLink_system_time_message(3, 4).pack(signer(None, 1, 1)))
        assert (await anyone.get(1.0)).time_unix_usec == 1
        assert (await anyone.get(1.0)).time_unix_usec == 3
        assert (await own.get(1.0)).time_unix_usec == 3 and own.queue.empty()
        assert link.stats.rejected_by_source == {"SYSTEM_TIME": 1}
        own.close()
        anyone.close()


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
async def test_a_command_whose_ack_is_lost_counts_as_done_once_telemetry_shows_its_effect():
    async with linked() as (link, peer):
        peer.on_command = lambda msg: None  # carried out, its ACK lost (a flooded link)
        effect = {"seen": False}
        with pytest.raises(LinkError, match="no COMMAND_ACK after 2 tries"):  # no effect seen: still an error
            await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.05, retries=1, done=lambda: effect["seen"])
        assert link.stats.acks_inferred == 0 and len(peer.commands) == 2
        effect["seen"] = True  # e.g. AUTO.LAND in the autopilot's HEARTBEAT
        result = await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.05, retries=3, done=lambda: effect["seen"])
        assert result == mav.MAV_RESULT_ACCEPTED and link.stats.acks_inferred == 1
        assert len(peer.commands) == 3  # sent once, not again once its effect was seen
        peer.on_command = lambda msg: mav.MAV_RESULT_DENIED  # a refusal is a refusal, whatever telemetry shows
        with pytest.raises(LinkError, match="refused"):
            await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.05, done=lambda: True)


@pytest.mark.asyncio
async def test_command_ack_from_another_sender_is_ignored():
    async with linked() as (link, peer):
        def spoof(msg):  # another system acknowledges; the autopilot stays silent
            ack = mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0, 1, 191)
            peer.raw(ack.pack(signer(None, 2, 1)))

        peer.on_command = spoof
        with pytest.raises(LinkError, match="no COMMAND_ACK"):
            await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.05, retries=1)
        assert link.stats.rejected_by_source["COMMAND_ACK"] == 2


@pytest.mark.asyncio
async def test_garbage_bytes_counted_and_stream_survives():
    async with linked() as (link, peer):
        sub = link.subscribe(["HEARTBEAT"])
        good = hb().pack(peer.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        for junk in (b"\xfd\x09garbage!!", bytes(range(256)), bytes(bad_crc), b"\x00" * 40):
            peer.raw(junk)
        peer.raw(good)
        msg = await sub.get(1.0)
        assert msg.get_type() == "HEARTBEAT"
        assert link.stats.malformed >= 4 and link.stats.messages == 2  # the hello and this one
        # the start of a frame cut short (a HEARTBEAT header), then a whole frame, in one datagram: the whole
        # one still parses, whether the cut one's length ends inside it (a CRC failure) or past the datagram
        for stray in (hb().pack(peer.mav)[:10], b"\xfd\x20\x00"):
            peer.raw(stray + hb().pack(peer.mav))
            assert (await sub.get(1.0)).get_type() == "HEARTBEAT"
        sub.close()


@pytest.mark.asyncio
async def test_timesync_offset():
    async with linked() as (link, peer):
        await _until(lambda: link.clock_offset_s is not None)
        assert link.clock_offset_s == pytest.approx(5.0, abs=0.01)
        assert link.to_local_time(105.0) == pytest.approx(100.0, abs=0.01)
        # the autopilot's TIMESYNC request is answered with our time
        peer.mav.send(mav.MAVLink_timesync_message(0, 123))
        await _until(lambda: any(m.ts1 == 123 and m.tc1 > 0 for m in peer.of_type("TIMESYNC")))


def test_timesync_follows_a_step_of_the_autopilots_clock_once_a_second_sample_confirms_it():
    """A SITL that slips its clock under load (or a reboot) steps the offset: kept, the old shortest round trips
    misdated every state for up to 8 samples (8 s), and the perception refused every frame as stale. One outlier
    alone does not move the offset: it is asked again at once."""
    link = MavlinkLink("udpout:127.0.0.1:9")
    sent: list = []
    link.send = sent.append

    def reply(now: float, rtt: float, offset: float) -> None:  # our request sent rtt ago, a clock offset ahead
        link._on_timesync(mav.MAVLink_timesync_message(round((now - 0.5 * rtt + offset) * 1e9),
                                                       round((now - rtt) * 1e9)), now)  # fmt: skip

    for k in range(8):
        reply(10.0 + k, 0.002, 5.0)
    assert link.clock_offset_s == pytest.approx(5.0, abs=1e-6)
    reply(18.0, 0.001, 5.3)  # the shortest round trip yet, 0.3 s off: no step on its own word
    assert link.clock_offset_s == pytest.approx(5.0, abs=1e-6) and link.stats.timesync_steps == 0
    assert [m.tc1 for m in sent] == [0]  # asked again, now
    reply(18.01, 0.003, 5.0)  # the answer agrees with the kept samples: the outlier is forgotten
    reply(19.0, 0.006, 4.7)  # the clock slipped 0.3 s: two samples agree (longer round trips than the kept ones)
    assert link.clock_offset_s == pytest.approx(5.0, abs=1e-6)
    reply(19.01, 0.006, 4.7)
    assert link.clock_offset_s == pytest.approx(4.7, abs=1e-6) and link.stats.timesync_steps == 1
    reply(20.0, 0.008, 4.704)  # within the round trips' bound: kept beside it, no step
    assert link.clock_offset_s == pytest.approx(4.7, abs=1e-6) and link.stats.timesync_steps == 1


@pytest.mark.asyncio
async def test_timesync_from_another_sender_does_not_move_the_clock_offset():
    async with linked() as (link, peer):
        await _until(lambda: link.clock_offset_s is not None)
        # perfect-looking replies (round trip 0, the best sample if accepted) claiming a clock 100 s ahead,
        # from another component of the autopilot's system and from another system
        for sysid, compid in ((1, 7), (2, 1)):
            ts1 = link._now_ns()
            peer.raw(mav.MAVLink_timesync_message(ts1 + 100_000_000_000, ts1).pack(signer(None, sysid, compid)))
            peer.raw(mav.MAVLink_timesync_message(0, 777).pack(signer(None, sysid, compid)))  # requests
        await _until(lambda: link.stats.rejected_by_source["TIMESYNC"] == 4)
        peer.heartbeat()
        await _until(lambda: link.autopilot.heartbeats == 2)  # fence: everything above was handled
        assert link.clock_offset_s == pytest.approx(5.0, abs=0.01)
        assert not any(m.ts1 == 777 for m in peer.of_type("TIMESYNC"))  # only the autopilot's are answered
        # the same reply from the autopilot is taken: the test above can fail. Two of them that agree are a step
        # of its clock; 8 are sent, so that the answers to the link's own requests in between cannot matter
        for _ in range(8):
            ts1 = link._now_ns()
            peer.mav.send(mav.MAVLink_timesync_message(ts1 + 100_000_000_000, ts1))
        await _until(lambda: link.clock_offset_s > 50.0)


@pytest.mark.asyncio
async def test_udpin_answers_only_the_autopilot_not_garbage_or_other_systems():
    async with linked(heartbeat_hz=50.0) as (link, autopilot):
        await _until(lambda: len(autopilot.of_type("HEARTBEAT")) >= 2)
        other = await _peer(link)  # another socket
        try:
            bad_crc = bytearray(hb().pack(signer(None, 1, 1)))
            bad_crc[-2] ^= 0x55
            for data in (b"\xfe\x00garbage", bytes(bad_crc), hb().pack(signer(None, 2, 1)),
                         hb().pack(signer(None, 1, 7)), mav.MAVLink_system_time_message(1, 2).pack(signer(None, 9, 9))):
                other.raw(data)
            await _until(lambda: sum(link.stats.rejected_by_source.values()) == 3 and link.stats.unknown == 1)
            assert link.stats.malformed >= 1  # the bad CRC (the garbage frames as an unknown message id)
            n = len(autopilot.of_type("HEARTBEAT"))
            await asyncio.sleep(0.1)
            assert len(autopilot.of_type("HEARTBEAT")) >= n + 3  # the stream still goes to the autopilot
            assert other.received == []
            # the autopilot itself writing from a new port (a restart) moves the stream there
            other.heartbeat()
            await _until(lambda: len(other.of_type("HEARTBEAT")) >= 2)
        finally:
            other.transport.close()


@pytest.mark.asyncio
async def test_signing_rejects_unsigned_wrong_key_and_replayed_frames():
    async with linked(signing_key=KEY, heartbeat_hz=20.0, peer_kw={"key": KEY}) as (link, peer):
        await _until(lambda: peer.of_type("HEARTBEAT"))
        assert peer.mav.signing.goodsig_count > 0 and peer.mav.signing.badsig_count == 0  # we sign
        assert link.autopilot.heartbeats == 1  # the peer's signed hello was accepted
        rejects = link.stats.signature_rejects

        async def fence(n_heartbeats: int) -> None:  # a correctly signed heartbeat, handled after the rest
            peer.heartbeat()
            await _until(lambda: link.autopilot.heartbeats == n_heartbeats)

        peer.raw(hb(armed=False).pack(signer(None)))  # unsigned
        await fence(2)
        assert link.stats.bad_signature == 1 and rejects["unsigned"] == 1 and link.autopilot.armed
        peer.raw(hb(armed=False).pack(signer(OTHER_KEY)))  # signed with another key
        await fence(3)
        assert link.stats.bad_signature == 2 and rejects["wrong_key"] == 1
        # replays: the same frame twice, then one older than the last accepted from that stream
        old = hb(armed=False).pack(signer(KEY, ts=peer.mav.signing.timestamp - 1000))
        frame = hb(armed=False).pack(signer(KEY, ts=peer.mav.signing.timestamp + 10))
        peer.mav.signing.timestamp += 20
        peer.raw(frame)
        await _until(lambda: link.autopilot.heartbeats == 4)
        assert not link.autopilot.armed  # accepted once
        peer.raw(frame)
        peer.raw(old)
        await fence(5)
        assert link.stats.bad_signature == 4 and rejects["replay"] == 2
        # a new stream (link id 1) must start within a minute of our timestamp
        peer.raw(hb(armed=False).pack(signer(KEY, link_id=1, ts=link.mav.signing.timestamp - 7_000_000)))
        await fence(6)
        assert rejects["replay"] == 3 and link.autopilot.armed
        # a forged frame with a far-future timestamp does not lock the real stream out
        peer.raw(hb(armed=False).pack(signer(OTHER_KEY, ts=(1 << 48) - 10)))
        await fence(7)
        assert rejects == {"unsigned": 1, "wrong_key": 2, "replay": 3} and link.stats.bad_signature == 6
        # RADIO_STATUS (injected unsigned by radios) passes
        sub = link.subscribe(["RADIO_STATUS"])
        peer.raw(mav.MAVLink_radio_status_message(1, 2, 3, 4, 5, 6, 7).pack(signer(None)))
        assert (await sub.get(1.0)).rssi == 1
        sub.close()


@pytest.mark.asyncio
async def test_signing_udpin_follows_only_correctly_signed_frames():
    async with linked(signing_key=KEY, heartbeat_hz=50.0, peer_kw={"key": KEY}) as (link, autopilot):
        other = await _peer(link)
        try:
            other.raw(hb().pack(signer(None)))
            other.raw(hb().pack(signer(OTHER_KEY)))
            await _until(lambda: link.stats.bad_signature == 2)
            await asyncio.sleep(0.05)
            assert other.received == []
            other.raw(hb().pack(signer(KEY, link_id=2)))
            await _until(lambda: len(other.of_type("HEARTBEAT")) >= 2)
        finally:
            other.transport.close()


def test_urls():
    assert parse_url("udp:0.0.0.0:14540") == Endpoint("udpin", "0.0.0.0", 14540)
    assert parse_url("udpout:127.0.0.1:14580") == Endpoint("udpout", "127.0.0.1", 14580)
    assert parse_url("tcp:10.0.0.2:5760") == Endpoint("tcp", "10.0.0.2", 5760)
    assert parse_url("serial:/dev/ttyACM0:921600") == Endpoint("serial", device="/dev/ttyACM0", baud=921600)
    assert parse_url("serial:///dev/ttyS1:57600") == Endpoint("serial", device="/dev/ttyS1", baud=57600)
    assert parse_url("/dev/ttyACM0,921600") == Endpoint("serial", device="/dev/ttyACM0", baud=921600)
    assert parse_url("/dev/ttyUSB0") == Endpoint("serial", device="/dev/ttyUSB0", baud=115200)
    for url in ("udpin:14540", "udpin:host:x", "tcp:host:0", "tcpin:0.0.0.0:5760", "serial:", "/dev/tty,fast",
                "serial:/dev/ttyS0:0", "bogus"):
        with pytest.raises(LinkError, match="unsupported MAVLink URL"):
            parse_url(url)
    assert px4_mode_name(6 << 16) == "OFFBOARD" and px4_mode_name((4 << 16) | (6 << 24)) == "AUTO.LAND"
