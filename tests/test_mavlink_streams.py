"""Serial (a pseudo-terminal pair) and TCP (a local server) links: byte streams through pymavlink's
connection classes, frames split across reads, our output, command round trips, reconnection."""

from __future__ import annotations

import asyncio
import os
import tty

import pytest
from pymavlink.dialects.v20 import common as mav

import slot_companion.mavlink.link as link_mod
from slot_companion.mavlink.link import LinkError, MavlinkLink


def hb(armed=False):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, 3 << 16, 4, 3)


class StreamPeer:
    """An autopilot on the other end of a byte stream: parses what we send, ACKs commands."""

    def __init__(self, write, sysid=1, compid=1) -> None:
        self.write = write
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.received: list = []

    def feed(self, data: bytes) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            self.received.append(msg)
            if msg.get_type() == "COMMAND_LONG":
                self.mav.send(mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0,
                                                              msg.get_srcSystem(), msg.get_srcComponent()))  # fmt: skip

    def of_type(self, name: str) -> list:
        return [m for m in self.received if m.get_type() == name and m.get_srcComponent() == 191]


async def _until(cond, timeout_s=3.0):
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not cond():
        assert asyncio.get_running_loop().time() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


@pytest.mark.asyncio
async def test_serial_link_over_a_pseudo_terminal_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    loop = asyncio.get_running_loop()
    peer = StreamPeer(lambda buf: os.write(master, buf))
    os.set_blocking(master, False)
    loop.add_reader(master, lambda: peer.feed(os.read(master, 4096)))
    link = MavlinkLink(f"serial:{os.ttyname(slave)}:921600", heartbeat_hz=20.0)
    try:
        await link.start()
        frame = hb(armed=True).pack(peer.mav)
        os.write(master, b"\x00\x01noise" + frame[:7])  # noise, then a frame split across two reads
        await asyncio.sleep(0.05)
        os.write(master, frame[7:])
        ap = await link.wait_autopilot(1.0)
        assert ap.armed and ap.mode == "POSCTL" and link.stats.stream_reads >= 2
        assert link.stats.messages == 1 and link.stats.malformed == 1  # the noise only, not the split frame
        await _until(lambda: len(peer.of_type("HEARTBEAT")) >= 2)
        ours = peer.of_type("HEARTBEAT")[0]
        assert (ours.get_srcSystem(), ours.type) == (1, mav.MAV_TYPE_ONBOARD_CONTROLLER)
        assert await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.5) == mav.MAV_RESULT_ACCEPTED
        # a frame cut short (its header only), then a whole one: the parser resynchronises on the whole one
        n = link.autopilot.heartbeats
        os.write(master, hb(armed=True).pack(peer.mav)[:10] + hb(armed=True).pack(peer.mav))
        await _until(lambda: link.autopilot.heartbeats == n + 1)
        # a burst of frames written in one go, one byte at a time in another: all arrive
        sub = link.subscribe(["SYSTEM_TIME"])
        burst = b"".join(mav.MAVLink_system_time_message(i, i).pack(peer.mav) for i in range(5))
        os.write(master, burst[:3])
        for i in range(3, len(burst)):
            os.write(master, burst[i:i + 1])
        assert [(await sub.get(1.0)).time_boot_ms for _ in range(5)] == [0, 1, 2, 3, 4]
        sub.close()
    finally:
        await link.close()
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


@pytest.mark.asyncio
async def test_serial_device_that_cannot_be_opened_is_a_link_error(tmp_path):
    with pytest.raises(LinkError, match=r"cannot open MAVLink serial:.*nonexistent"):
        await MavlinkLink(f"serial:{tmp_path}/nonexistent:57600").start()


@pytest.mark.asyncio
async def test_tcp_link_against_a_local_server_and_its_reconnection(monkeypatch):
    monkeypatch.setattr(link_mod, "STREAM_REOPEN_PERIOD_S", 0.05)
    peers: list[StreamPeer] = []
    drop_first = asyncio.Event()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = StreamPeer(writer.write)
        peers.append(peer)
        frame = hb(armed=len(peers) > 1).pack(peer.mav)
        writer.write(frame[:4])  # split across TCP segments
        await writer.drain()
        await asyncio.sleep(0.02)
        writer.write(frame[4:])
        try:
            while True:
                if len(peers) == 1 and drop_first.is_set():
                    break
                try:
                    data = await asyncio.wait_for(reader.read(4096), 0.02)
                except TimeoutError:
                    continue
                if not data:
                    break
                peer.feed(data)
        finally:
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = MavlinkLink(f"tcp:127.0.0.1:{port}", heartbeat_hz=0.5)  # rare writes: the loss is seen by reading
    try:
        await link.start()
        ap = await link.wait_autopilot(1.0)
        assert not ap.armed and link.stats.malformed == 0
        await _until(lambda: len(peers[0].of_type("HEARTBEAT")) >= 1)
        assert await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.5) == mav.MAV_RESULT_ACCEPTED
        drop_first.set()  # the server drops the connection: the link sees the end of the stream and reconnects
        await _until(lambda: link.stats.stream_losses == 1, timeout_s=0.5)
        await _until(lambda: len(peers) == 2 and len(peers[1].of_type("HEARTBEAT")) >= 1)
        await _until(lambda: link.autopilot.armed)
        assert link.stats.stream_losses == 1
    finally:
        await link.close()
        server.close()
        await server.wait_closed()


@pytest.mark.asyncio
async def test_tcp_connection_refused_is_a_link_error():
    server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    server.close()
    await server.wait_closed()
    with pytest.raises(LinkError, match=f"cannot open MAVLink tcp:127.0.0.1:{port}: .*refused"):
        await MavlinkLink(f"tcp:127.0.0.1:{port}").start()
