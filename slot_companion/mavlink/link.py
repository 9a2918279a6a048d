"""The companion's MAVLink link: one UDP transport, one reader fanning out, heartbeat, commands, TIMESYNC.

- Transport: ``udpin:HOST:PORT`` (bind and answer whoever wrote last; ``udp:`` is the same, as in
  pymavlink) or ``udpout:HOST:PORT`` (send to HOST:PORT). MAVLink 2, pymavlink's ``common`` dialect.
- One reader: the datagram protocol parses every datagram once and fans the messages out to
  subscriptions (bounded queues; a slow consumer loses its oldest messages, never blocks the reader).
  Malformed bytes, bad CRCs and bad signatures are counted in ``stats``, never raised.
- HEARTBEAT at ``heartbeat_hz`` as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID from our
  component (191). The autopilot is the first system heartbeating with ``autopilot != INVALID``;
  ``autopilot`` tracks its mode, armed state and the time of its last heartbeat.
- Commands: COMMAND_LONG with NaN for unused params, resent (confirmation + 1) until a COMMAND_ACK from
  the target arrives; IN_PROGRESS extends the wait. A refusal or no answer raises ``LinkError``.
- TIMESYNC: we ask once per second and keep the offset of the autopilot's clock to ours (the
  lowest-round-trip sample of the last few); we answer the autopilot's requests.
- Signing (optional): a 32-byte key (64 hex digits) signs everything we send; unsigned or badly signed
  incoming messages are rejected (counted) except RADIO_STATUS.

Every wait has a timeout. Times are ``time.monotonic()`` seconds unless a name says otherwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

log = logging.getLogger(__name__)

PX4_MAIN_MODE = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB_MODE = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
SIGNING_EPOCH_S = 1420070400.0  # 2015-01-01T00:00:00Z, the MAVLink signing timestamp origin
TIMESYNC_PERIOD_S = 1.0
_TIMESYNC_KEEP = 8  # samples kept; the one with the shortest round trip wins


class LinkError(RuntimeError):
    """A MAVLink link operation failed; the message says what (command, timeout, transport)."""


def px4_mode_name(custom_mode: int) -> str:
    """PX4 custom_mode (main mode bits 16-23, sub mode 24-31) -> e.g. ``OFFBOARD``, ``AUTO.LOITER``."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = next((k for k, v in PX4_MAIN_MODE.items() if v == main), f"MAIN{main}")
    if name == "AUTO":
        name += "." + next((k for k, v in PX4_AUTO_SUB_MODE.items() if v == sub), f"SUB{sub}")
    return name


def command_name(command: int) -> str:
    entry = mav.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


def result_name(result: int) -> str:
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"


@dataclass
class AutopilotStatus:
    """What the autopilot's heartbeats say. ``last_heartbeat_s`` is on our monotonic clock."""

    system_id: int = 0
    component_id: int = 0
    autopilot: int = mav.MAV_AUTOPILOT_INVALID
    vehicle_type: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    last_heartbeat_s: float = -math.inf
    heartbeats: int = 0

    @property
    def known(self) -> bool:
        return self.heartbeats > 0

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        return px4_mode_name(self.custom_mode) if self.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else "NONE"


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    malformed: int = 0  # bytes that did not parse (bad CRC, length, prefix) or failed a signature check
    bad_signature: int = 0
    send_errors: int = 0
    dropped_to_slow_consumers: int = 0
    by_type: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "by_type"}
        d["by_type"] = dict(self.by_type)
        return d


class Subscription:
    """Messages of some types (None = all), in a bounded queue; the oldest are dropped when full."""

    def __init__(self, link: MavlinkLink, names: frozenset[str] | None, maxsize: int) -> None:
        self._link, self.names = link, names
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)

    def offer(self, msg) -> None:
        if self.names is not None and msg.get_type() not in self.names:
            return
        if self.queue.full():
            self.queue.get_nowait()
            self._link.stats.dropped_to_slow_consumers += 1
        self.queue.put_nowait(msg)

    async def get(self, timeout_s: float):
        try:
            return await asyncio.wait_for(self.queue.get(), timeout_s)
        except TimeoutError:
            raise LinkError(f"no {self._describe()} within {timeout_s:g} s") from None

    def _describe(self) -> str:
        return "message" if self.names is None else "/".join(sorted(self.names))

    def close(self) -> None:
        self._link._subs.discard(self)


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable before the peer is up
        self.link.stats.send_errors += 1


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` / ``udpout:HOST:PORT`` -> (kind, host, port)."""
    kind, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if kind == "udp":
        kind = "udpin"
    if kind not in ("udpin", "udpout") or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise LinkError(f"unsupported MAVLink URL {url!r}; expected udpin:HOST:PORT or udpout:HOST:PORT")
    return kind, host, int(port)


def signing_key(hex_key: str) -> bytes | None:
    """``mavlink.signing_key_hex`` -> 32 key bytes, or None for "" (unsigned)."""
    if not hex_key:
        return None
    try:
        key = bytes.fromhex(hex_key)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise LinkError("mavlink.signing_key_hex must be 64 hex digits (a 32-byte key) or empty")
    return key


class MavlinkLink:
    """The companion's side of one MAVLink connection. ``await start()``, then use; ``await close()``."""

    def __init__(
        self,
        url: str,
        *,
        system_id: int = 1,
        component_id: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        target_component: int = 1,
        heartbeat_hz: float = 1.0,
        signing_key_hex: str = "",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.kind, self.host, self.port = parse_url(url)
        self.url = url
        self.system_id, self.component_id = int(system_id), int(component_id)
        self.target_system, self.target_component = int(target_system), int(target_component)
        self.heartbeat_period_s = 1.0 / float(heartbeat_hz)
        self.clock = clock
        self.stats = LinkStats()
        self.autopilot = AutopilotStatus()
        self.mav = mav.MAVLink(self, srcSystem=self.system_id, srcComponent=self.component_id)
        self.mav.robust_parsing = True
        key = signing_key(signing_key_hex)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
            self.mav.signing.sign_outgoing = True
            self.mav.signing.allow_unsigned_callback = lambda _m, msg_id: msg_id == mav.MAVLINK_MSG_ID_RADIO_STATUS
        self._transport: asyncio.DatagramTransport | None = None
        self._remote: tuple[str, int] | None = None
        self._subs: set[Subscription] = set()
        self._acks: dict[int, asyncio.Queue] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._tasks: list[asyncio.Task] = []
        self._timesync: deque[tuple[float, float]] = deque(maxlen=_TIMESYNC_KEEP)  # (rtt_s, offset_s)
        self._autopilot_seen: asyncio.Event | None = None

    @classmethod
    def from_config(cls, cfg_mavlink, url: str | None = None) -> MavlinkLink:
        m = cfg_mavlink
        return cls(
            url or m.url, system_id=m.system_id, component_id=m.component_id, target_system=m.target_system,
            target_component=m.target_component, heartbeat_hz=m.heartbeat_hz, signing_key_hex=m.signing_key_hex,
        )  # fmt: skip

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> MavlinkLink:
        loop = asyncio.get_running_loop()
        self._autopilot_seen = asyncio.Event()
        try:
            if self.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(self.host, self.port))
            else:
                transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), local_addr=("0.0.0.0", 0))
                self._remote = (self.host, self.port)
        except OSError as exc:
            raise LinkError(f"cannot open MAVLink {self.url}: {exc.strerror or exc}") from None
        self._transport = transport
        self._tasks = [
            asyncio.create_task(self._heartbeat_loop(), name="mavlink-heartbeat"),
            asyncio.create_task(self._timesync_loop(), name="mavlink-timesync"),
        ]
        return self

    @property
    def local_address(self) -> tuple[str, int]:
        if self._transport is None:
            raise LinkError("link not started")
        return self._transport.get_extra_info("sockname")[:2]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> MavlinkLink:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ------------------------------------------------------------------ sending
    def write(self, buf: bytes) -> None:  # the file interface pymavlink's MAVLink.send uses
        if self._transport is None or self._remote is None:
            return  # udpin before the peer has written: nobody to talk to yet
        try:
            self._transport.sendto(buf, self._remote)
        except OSError:
            self.stats.send_errors += 1

    def send(self, msg) -> None:
        """Send one message now (non-blocking)."""
        self.mav.send(msg)

    def send_heartbeat(self) -> None:
        self.send(mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3))

    async def _heartbeat_loop(self) -> None:
        while True:
            self.send_heartbeat()
            await asyncio.sleep(self.heartbeat_period_s)

    # ------------------------------------------------------------------ receiving (the one reader)
    def _on_datagram(self, data: bytes, addr) -> None:
        self.stats.datagrams += 1
        if self.kind == "udpin":
            self._remote = addr[:2]
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some garbage even in robust mode
            self.stats.malformed += 1
            msgs = []
        if self.mav.buf_len() > 0:  # UDP never splits a frame: a partial one left over is garbage
            self.stats.malformed += 1
            self._reset_parser()
        for msg in msgs:
            name = msg.get_type()
            if name == "BAD_DATA":
                self.stats.malformed += 1
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.stats.bad_signature += 1
                continue
            self.stats.messages += 1
            self.stats.by_type[name] += 1
            try:
                self._dispatch(name, msg)
            except Exception:  # a consumer's bug or a peer's odd message must never stop the reader
                self.stats.malformed += 1
                log.exception("error dispatching %s", name)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mav.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    def _dispatch(self, name: str, msg) -> None:
        now = self.clock()
        if name == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        elif name == "COMMAND_ACK":
            from_target = self.target_system in (0, msg.get_srcSystem()) and self.target_component in (
                0, msg.get_srcComponent())  # fmt: skip
            for_us = msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id)
            if from_target and for_us:
                q = self._acks.get(msg.command)
                if q is not None:
                    q.put_nowait(msg)
        elif name == "TIMESYNC":
            self._on_timesync(msg, now)
        for sub in list(self._subs):
            sub.offer(msg)

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return  # a GCS, camera, another companion: not the autopilot
        ap = self.autopilot
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if ap.known and src != (ap.system_id, ap.component_id):
            return
        if not ap.known and self.target_system not in (0, src[0]):
            return
        ap.system_id, ap.component_id = src
        ap.autopilot, ap.vehicle_type = msg.autopilot, msg.type
        ap.base_mode, ap.custom_mode, ap.system_status = msg.base_mode, msg.custom_mode, msg.system_status
        ap.last_heartbeat_s = now
        ap.heartbeats += 1
        if self._autopilot_seen is not None:
            self._autopilot_seen.set()

    def subscribe(self, names: Iterable[str] | None = None, maxsize: int = 64) -> Subscription:
        """A subscription to messages of ``names`` (None = every message); ``close()`` it when done."""
        sub = Subscription(self, frozenset(names) if names is not None else None, maxsize)
        self._subs.add(sub)
        return sub

    async def messages(self, names: Iterable[str] | None = None, maxsize: int = 64) -> AsyncIterator:
        """Async generator of incoming messages of ``names``; unsubscribes in ``finally``."""
        sub = self.subscribe(names, maxsize)
        try:
            while True:
                yield await sub.queue.get()
        finally:
            sub.close()

    async def wait_message(self, name: str, timeout_s: float, predicate: Callable | None = None):
        """The next ``name`` message (satisfying ``predicate``) within ``timeout_s``, else ``LinkError``."""
        sub = self.subscribe([name], maxsize=256)
        deadline = self.clock() + timeout_s
        try:
            while True:
                msg = await sub.get(max(0.0, deadline - self.clock()))
                if predicate is None or predicate(msg):
                    return msg
        except LinkError:
            raise LinkError(f"no matching {name} within {timeout_s:g} s") from None
        finally:
            sub.close()

    async def wait_autopilot(self, timeout_s: float) -> AutopilotStatus:
        """Wait for the first autopilot heartbeat (``autopilot != INVALID``); ``LinkError`` on timeout."""
        if self._autopilot_seen is None:
            raise LinkError("link not started")
        try:
            await asyncio.wait_for(self._autopilot_seen.wait(), timeout_s)
        except TimeoutError:
            raise LinkError(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s") from None
        return self.autopilot

    def autopilot_age_s(self) -> float:
        return self.clock() - self.autopilot.last_heartbeat_s

    # ------------------------------------------------------------------ commands
    async def command(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        timeout_s: float = 0.5,
        retries: int = 3,
        in_progress_timeout_s: float = 3.0,
        accept: Iterable[int] = (mav.MAV_RESULT_ACCEPTED,),
    ) -> int:
        """Send COMMAND_LONG (params 1-7, missing = NaN) to the target, resent up to ``retries`` times
        ``timeout_s`` apart, and wait for its COMMAND_ACK. Returns the result; raises ``LinkError`` when
        the result is not in ``accept`` or no final ACK arrives."""
        p = [float(v) for v in params] + [math.nan] * (7 - len(params))
        if len(p) != 7:
            raise LinkError(f"{command_name(command)}: {len(params)} params, at most 7")
        accept = set(accept)
        lock = self._cmd_locks.setdefault(command, asyncio.Lock())
        async with lock:
            acks: asyncio.Queue = asyncio.Queue()
            self._acks[command] = acks
            try:
                for confirmation in range(retries + 1):
                    self.send(mav.MAVLink_command_long_message(
                        self.target_system, self.target_component, command, confirmation, *p))
                    deadline = self.clock() + timeout_s
                    while True:
                        try:
                            ack = await asyncio.wait_for(acks.get(), max(0.0, deadline - self.clock()))
                        except TimeoutError:
                            break  # resend
                        if ack.result == mav.MAV_RESULT_IN_PROGRESS:
                            deadline = self.clock() + in_progress_timeout_s
                            continue
                        if ack.result in accept:
                            return int(ack.result)
                        raise LinkError(f"{command_name(command)} refused: {result_name(ack.result)}")
                raise LinkError(f"{command_name(command)}: no COMMAND_ACK after {retries + 1} tries "
                                f"{timeout_s:g} s apart")  # fmt: skip
            finally:
                self._acks.pop(command, None)

    async def set_message_interval(self, msg_id: int, rate_hz: float, **kw) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0, 0 = the autopilot's default, < 0 = off."""
        interval_us = -1.0 if rate_hz < 0 else (0.0 if rate_hz == 0 else 1e6 / rate_hz)
        return await self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us], **kw)

    async def set_mode_px4(self, main: str, sub: str | None = None, **kw) -> int:
        """MAV_CMD_DO_SET_MODE with PX4's main/sub mode (``OFFBOARD``, ``AUTO`` + ``LOITER``, ...)."""
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        sub_mode = PX4_AUTO_SUB_MODE[sub] if sub else 0
        return await self.command(mav.MAV_CMD_DO_SET_MODE, [base, PX4_MAIN_MODE[main], sub_mode], **kw)

    # ------------------------------------------------------------------ time sync
    def _now_ns(self) -> int:
        return int(self.clock() * 1e9)

    async def _timesync_loop(self) -> None:
        while True:
            self.send(mav.MAVLink_timesync_message(0, self._now_ns()))
            await asyncio.sleep(TIMESYNC_PERIOD_S)

    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 == 0:  # a request from the peer: answer with our time
            self.send(mav.MAVLink_timesync_message(self._now_ns(), msg.ts1))
            return
        sent_s = msg.ts1 * 1e-9
        rtt = now - sent_s
        if not 0.0 <= rtt < 1.0:
            return  # not one of ours (or stale)
        offset = msg.tc1 * 1e-9 - 0.5 * (sent_s + now)
        self._timesync.append((rtt, offset))

    @property
    def clock_offset_s(self) -> float | None:
        """Autopilot clock minus ours (s), from the lowest-RTT recent TIMESYNC; None before the first."""
        if not self._timesync:
            return None
        return min(self._timesync)[1]

    @property
    def timesync_rtt_s(self) -> float | None:
        return min(self._timesync)[0] if self._timesync else None

    def to_local_time(self, autopilot_time_s: float) -> float | None:
        """An autopilot timestamp (s since its boot) on our clock; None until TIMESYNC has answered."""
        off = self.clock_offset_s
        return None if off is None else autopilot_time_s - off


__all__ = [
    "AutopilotStatus", "LinkError", "LinkStats", "MavlinkLink", "PX4_AUTO_SUB_MODE", "PX4_MAIN_MODE",
    "Subscription", "command_name", "parse_url", "px4_mode_name", "result_name", "signing_key",
]
