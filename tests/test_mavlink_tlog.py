"""The MAVLink telemetry log: both directions, MAVProxy's record format, readable by pymavlink's mavlogdump,
flushed while the link runs."""

from __future__ import annotations

import asyncio
import struct
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from slot_companion.mavlink.link import LinkError, MavlinkLink


class Peer(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.mav = mav.MAVLink(self, srcSystem=1, srcComponent=1)
        self.transport = self.remote = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def write(self, buf: bytes) -> None:
        self.transport.sendto(buf, self.remote)

    def datagram_received(self, data, addr) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() == "COMMAND_LONG":
                self.mav.send(mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0, 1, 191))


def _records(path) -> list[tuple[float, bytes]]:
    """(UNIX time s, frame) of each record: 8-byte big-endian us, then one MAVLink 2 frame."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        (t_us,) = struct.unpack(">Q", data[i:i + 8])
        n = 12 + data[i + 9] + (13 if data[i + 10] & mav.MAVLINK_IFLAG_SIGNED else 0)
        assert data[i + 8] == mav.PROTOCOL_MARKER_V2
        out.append((t_us * 1e-6, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


async def _exchange(path) -> int:
    """A link with a tlog and an autopilot: heartbeats both ways, a command and its ACK. Returns the
    number of records the link wrote."""
    link = await MavlinkLink("udpin:127.0.0.1:0", heartbeat_hz=20.0, tlog_path=path).start()
    _, peer = await asyncio.get_running_loop().create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
    peer.remote = link.local_address
    try:
        peer.mav.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
        await link.wait_autopilot(1.0)
        await link.command(mav.MAV_CMD_NAV_LAND, timeout_s=0.5)
        # flushed while running (a kill -9 loses at most the last period): records on disk before close()
        deadline = time.monotonic() + 2.0
        while len(_records(path)) < 4:
            assert time.monotonic() < deadline, "tlog not flushed within 2 s"
            await asyncio.sleep(0.05)
    finally:
        await link.close()
        peer.transport.close()
    return link.stats.tlog_records


def test_tlog_holds_both_directions_and_mavlogdump_reads_it(tmp_path):
    path = tmp_path / "flight.tlog"
    t0 = time.time()
    n_written = asyncio.run(_exchange(path))
    records = _records(path)
    assert all(t0 - 1 < t < time.time() + 1 for t, _ in records) and len(records) == n_written
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--show-source", str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout  # fmt: skip
    lines = out.splitlines()

    def has(kind: str, src: tuple[int, int]) -> bool:
        return any(f"{kind} {{" in ln and f"srcSystem={src[0]} srcComponent={src[1]}" in ln for ln in lines)

    assert has("HEARTBEAT", (1, 191)) and has("HEARTBEAT", (1, 1))  # ours out, the autopilot's in
    assert has("COMMAND_LONG", (1, 191)) and has("COMMAND_ACK", (1, 1))
    assert sum("{" in ln for ln in lines) == len(records)  # every record parses


@pytest.mark.asyncio
async def test_tlog_that_cannot_be_opened_is_a_link_error(tmp_path):
    with pytest.raises(LinkError, match="cannot open MAVLink telemetry log .*missing"):
        await MavlinkLink("udpin:127.0.0.1:0", tlog_path=tmp_path / "missing" / "x.tlog").start()
