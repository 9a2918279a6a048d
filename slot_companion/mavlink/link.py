"""The companion's MAVLink link: one transport, one reader fanning out, heartbeat, commands, TIMESYNC.

- Transports (``parse_url``): ``udpin:HOST:PORT`` (bind; ``udp:`` is the same, as in pymavlink),
  ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` (connect), ``serial:DEVICE[:BAUD]`` or mavutil's
  ``DEVICE[,BAUD]`` (baud 115200 unless given). Serial and TCP are opened by pymavlink's own
  connection classes (``mavutil.mavserial``: pyserial; ``mavutil.mavtcp``) in a thread, then read from
  the event loop (``loop.add_reader`` on their fd; ``mavserial.recv()``, the TCP socket directly since
  ``mavtcp.recv()`` prints and retries on EOF); a lost stream is reopened every second. Our writes go
  through a bounded non-blocking output buffer instead of their ``write()``, which blocks (serial) or
  silently drops the unsent part of a frame (TCP). MAVLink 2, the ``common`` dialect; frames of ids
  outside it are counted (``stats.unknown``) and logged, never dispatched (their CRC cannot be checked).
- The autopilot is the configured ``target_system`` / ``target_component``; 0 in either is a wildcard
  fixed by the first autopilot heartbeat (``autopilot != INVALID``) that matches. Only messages from
  that system *and* component are telemetry: TIMESYNC, COMMAND_ACK, the autopilot status and the
  default subscriptions take nothing else. Other senders' messages are counted in
  ``stats.rejected_by_source`` and reach only subscriptions made with ``from_autopilot_only=False``.
  A ``udpin`` link answers the address of the last valid (parsed, CRC and signature checked)
  message from the autopilot, never that of garbage or of another sender.
- One reader: every datagram or stream chunk is parsed once and fanned out to subscriptions (bounded
  queues; a slow consumer loses its oldest messages, never blocks the reader). A stream keeps a
  partial frame for the next read; after a frame that fails its CRC the parser resynchronises on the
  byte after its start marker. Malformed bytes and bad signatures are counted in ``stats``, never raised.
- HEARTBEAT at ``heartbeat_hz`` as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID.
- Commands: COMMAND_LONG with NaN for unused params, resent (confirmation + 1) until a COMMAND_ACK from
  the target arrives; IN_PROGRESS extends the wait. A refusal or no answer raises ``LinkError``.
- TIMESYNC: we ask once per second and keep the offset of the autopilot's clock to ours (the
  lowest-round-trip sample of the last few); we answer the autopilot's requests.
- Signing (optional): a 32-byte key from ``signing_key_file`` (64 hex digits, the file readable by its
  owner only) signs everything we send. Incoming messages must carry a valid signature (checked before
  the timestamp, so a forged frame cannot advance a stream's timestamp) with a timestamp newer than the
  last one accepted from that (link id, system, component) stream; unsigned ones are refused except
  RADIO_STATUS. Rejections are counted in ``stats.bad_signature`` and, by reason, in
  ``stats.signature_rejects`` (``unsigned``, ``wrong_key``, ``replay``). Our signing timestamp
  (10 us units since 2015-01-01) follows the wall clock and persists across runs in a state file
  (``signing_timestamp_file``, default the key file + ``.timestamp``) holding a lease
  ``SIGNING_LEASE_S`` ahead, renewed every ``SIGNING_SAVE_PERIOD_S``: a new run starts above every
  timestamp an earlier run may have used, even after a kill -9 and a clock step back.
- Telemetry log (optional, ``tlog_path`` or ``open_tlog``): every valid message received (any sender)
  and every message sent, as MAVProxy writes ``.tlog`` files (8-byte big-endian UNIX time in us, then
  the raw frame), flushed every ``HOUSEKEEPING_PERIOD_S`` and on ``close()``.

Every wait has a timeout. Times are ``time.monotonic()`` seconds unless a name says otherwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import math
import os
import stat
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO

from pymavlink.dialects.v20 import common as mav

log = logging.getLogger(__name__)

PX4_MAIN_MODE = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB_MODE = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
SIGNING_EPOCH_S = 1420070400.0  # 2015-01-01T00:00:00Z, the MAVLink signing timestamp origin
SIGNING_UNITS_PER_S = 100_000  # the signing timestamp counts 10 us
SIGNING_NEW_STREAM_MAX_AGE_S = 60.0  # a new incoming stream may start at most this far behind our timestamp
SIGNING_LEASE_S = 10.0  # s of timestamps reserved ahead in the state file
SIGNING_SAVE_PERIOD_S = 2.0  # s between state-file writes (and when the lease runs below half)
TIMESYNC_PERIOD_S = 1.0
HOUSEKEEPING_PERIOD_S = 0.5  # s: tlog flush, signing timestamp follows the wall clock
STREAM_REOPEN_PERIOD_S = 1.0  # s between attempts to reopen a lost serial / TCP stream
STREAM_OUT_MAX_BYTES = 65536  # unsent bytes kept for a stream; further messages are dropped (counted)
DEFAULT_SERIAL_BAUD = 115200  # mavutil's default
_TIMESYNC_KEEP = 8  # samples kept; the one with the shortest round trip wins
#: s beyond the round trips' bound (a sample's offset is within half its round trip of the truth) at which a
#: TIMESYNC sample disagrees with the kept ones: the peer's clock stepped (a SITL slipping its clock under load, a
#: reboot). Two such samples that agree with each other replace the kept ones: kept, a 0.25 s slip misdated every
#: state on the frames' clock for up to 8 s, and every frame was refused as stale (docs/results/faults.md)
_TIMESYNC_STEP_TOL_S = 0.01
_TIMESYNC_CONFIRM_PERIOD_S = 0.1  # s: at most this often, a disagreeing sample is confirmed at once by a request
_URL_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEVICE[:BAUD] or DEVICE[,BAUD]"


class LinkError(RuntimeError):
    """A MAVLink link operation failed; the message says what (command, timeout, transport, key file)."""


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
    datagrams: int = 0  # UDP datagrams received
    stream_reads: int = 0  # serial / TCP reads that returned bytes
    messages: int = 0  # valid messages (CRC and signature checked), from any sender
    unknown: int = 0  # frames of message ids not in our dialect (unchecked CRC): logged, never dispatched
    malformed: int = 0  # runs of bytes that did not parse (bad CRC, length, prefix, a partial datagram)
    bad_signature: int = 0  # valid frames refused by signing: unsigned, wrong key or replayed
    signature_rejects: Counter = field(default_factory=Counter)  # bad_signature by reason
    rejected_by_source: Counter = field(default_factory=Counter)  # by type: not from the autopilot
    send_errors: int = 0
    send_dropped: int = 0  # messages not sent because a stream's output buffer was full or closed
    stream_losses: int = 0  # serial / TCP streams lost (and reopened when possible)
    dropped_to_slow_consumers: int = 0
    tlog_records: int = 0
    acks_inferred: int = 0  # commands taken as carried out without their ACK: the effect seen in telemetry
    timesync_steps: int = 0  # steps of the autopilot's clock found by TIMESYNC (its offset then re-learnt)
    by_type: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict:
        return {k: dict(v) if isinstance(v, Counter) else v for k, v in self.__dict__.items()}


def _agree(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two TIMESYNC samples (round trip s, offset s) can share one clock offset: each is within half its
    round trip of the truth (plus ``_TIMESYNC_STEP_TOL_S``)."""
    return abs(a[1] - b[1]) <= 0.5 * (a[0] + b[0]) + _TIMESYNC_STEP_TOL_S


class Subscription:
    """Messages of some types (None = all), in a bounded queue; the oldest are dropped when full.
    ``from_autopilot_only`` (the default) takes only the autopilot's messages."""

    def __init__(
        self, link: MavlinkLink, names: frozenset[str] | None, maxsize: int, from_autopilot_only: bool = True
    ) -> None:
        self._link, self.names, self.from_autopilot_only = link, names, from_autopilot_only
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)

    def offer(self, msg, from_autopilot: bool = True) -> None:
        if self.names is not None and msg.get_type() not in self.names:
            return
        if self.from_autopilot_only and not from_autopilot:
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


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string: ``kind`` udpin / udpout / tcp (``host``, ``port``) or serial
    (``device``, ``baud`` in bit/s)."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def stream(self) -> bool:
        return self.kind in ("tcp", "serial")


def _bad_url(url: str) -> LinkError:
    return LinkError(f"unsupported MAVLink URL {url!r}; expected {_URL_FORMS}")


def parse_url(url: str) -> Endpoint:
    """A connection string (the module docstring's forms) -> ``Endpoint``; ``LinkError`` if unsupported."""
    kind, sep, rest = url.partition(":")
    if kind == "serial" and sep:
        device, baud = rest.removeprefix("//"), ""  # serial:///dev/ttyACM0:57600 is MAVSDK's spelling
        head, colon, tail = device.rpartition(":")
        if colon and tail.isdigit():
            device, baud = head, tail
        return _serial(url, device, baud)
    if url.startswith("/") or url.upper().startswith("COM"):  # mavutil's DEVICE[,BAUD]
        device, _, baud = url.partition(",")
        return _serial(url, device, baud)
    if kind == "udp":
        kind = "udpin"
    host, _, port = rest.rpartition(":")
    if kind not in ("udpin", "udpout", "tcp") or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise _bad_url(url)
    if kind == "tcp" and int(port) == 0:
        raise _bad_url(url)
    return Endpoint(kind, host=host, port=int(port))


def _serial(url: str, device: str, baud: str) -> Endpoint:
    if not device or (baud and (not baud.isdigit() or int(baud) == 0)):
        raise _bad_url(url)
    return Endpoint("serial", device=device, baud=int(baud) if baud else DEFAULT_SERIAL_BAUD)


# ---------------------------------------------------------------------------------------- signing files
def parse_signing_key(text: str, source: str = "signing key") -> bytes:
    """64 hex digits (surrounding whitespace, e.g. a trailing newline, ignored) -> the 32-byte key."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        key = b""
    if len(key) != 32:
        raise LinkError(f"{source}: must hold 64 hex digits (a 32-byte key)")
    return key


def load_signing_key(path: str) -> bytes | None:
    """The key in the file ``path`` ("" = unsigned: None). ``LinkError`` naming the file and the reason
    unless it is a regular file with no group / other permission bits (``mode & 0o077 == 0``)."""
    if not path:
        return None
    where = f"MAVLink signing key file {path}"
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        reason = "is a symbolic link; name the file itself" if os.path.islink(path) else exc.strerror
        raise LinkError(f"{where}: {reason}") from None
    try:  # the checks are on the opened file, not on the name (no race)
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise LinkError(f"{where}: not a regular file")
        if st.st_mode & 0o077:
            raise LinkError(f"{where}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others access it; "
                            f"it must be readable by its owner only (chmod 600)")  # fmt: skip
        data = os.read(fd, 200)
    except OSError as exc:
        raise LinkError(f"{where}: {exc.strerror}") from None
    finally:
        os.close(fd)
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        text = ""
    return parse_signing_key(text, where)


def read_signing_timestamp(path: str) -> int | None:
    """The timestamp (10 us units) stored in the state file ``path``; None when it does not exist."""
    try:
        with open(path, encoding="ascii") as f:
            text = f.read(64).strip()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise LinkError(f"MAVLink signing timestamp file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    if not text.isdigit() or int(text) >= 1 << 48:
        raise LinkError(f"MAVLink signing timestamp file {path}: not a timestamp; remove it only if the "
                        f"system clock is right")  # fmt: skip
    return int(text)


def write_signing_timestamp(path: str, timestamp: int) -> None:
    """Store ``timestamp`` atomically (a temporary file renamed over ``path``, mode 0600)."""
    tmp = f"{path}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(f"{int(timestamp)}\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise LinkError(f"cannot write MAVLink signing timestamp file {path}: {exc.strerror or exc}") from None


def _frame_source(buf: bytes | bytearray) -> tuple[int, int]:
    """(system, component) from a raw MAVLink 1 or 2 frame's header."""
    return (buf[5], buf[6]) if buf[0] == mav.PROTOCOL_MARKER_V2 else (buf[3], buf[4])


class MavlinkLink:
    """The companion's side of one MAVLink connection. ``await start()``, then use; ``await close()``.

    ``signing_key`` (32 bytes) or ``signing_key_file`` turn signing on; ``signing_timestamp_file``
    ("" = the key file + ``.timestamp``; required with a bare ``signing_key`` to persist it) keeps
    the signing timestamp across runs. ``tlog_path`` writes a telemetry log. ``clock`` is monotonic
    (s), ``wall_clock`` UNIX time (s: signing and tlog timestamps)."""

    def __init__(
        self,
        url: str,
        *,
        system_id: int = 1,
        component_id: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        target_component: int = 1,
        heartbeat_hz: float = 1.0,
        signing_key: bytes | None = None,
        signing_key_file: str = "",
        signing_timestamp_file: str = "",
        tlog_path: str | os.PathLike | None = None,
        open_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.endpoint = parse_url(url)
        self.kind = self.endpoint.kind
        self.url = url
        self.system_id, self.component_id = int(system_id), int(component_id)
        self.target_system, self.target_component = int(target_system), int(target_component)
        self.heartbeat_period_s = 1.0 / float(heartbeat_hz)
        self.open_timeout_s = float(open_timeout_s)
        self.clock, self.wall_clock = clock, wall_clock
        self.stats = LinkStats()
        self.autopilot = AutopilotStatus()
        # the autopilot's (system, component): fixed now, or by the first matching heartbeat for a 0 wildcard
        self._ap_ids: tuple[int, int] | None = (
            (self.target_system, self.target_component) if self.target_system and self.target_component else None)
        self.mav = mav.MAVLink(self, srcSystem=self.system_id, srcComponent=self.component_id)  # sends
        self._rx = mav.MAVLink(None)  # parses; no key: signatures are checked by _signature_verdict
        self._rx.robust_parsing = True
        if signing_key is not None and signing_key_file:
            raise LinkError("give signing_key or signing_key_file, not both")
        key = signing_key if signing_key is not None else load_signing_key(signing_key_file)
        if key is not None and len(key) != 32:
            raise LinkError("MAVLink signing key: must be 32 bytes")
        self._key = key
        self._ts_path = signing_timestamp_file or (f"{signing_key_file}.timestamp" if signing_key_file else "")
        self._ts_lease = 0  # the timestamp stored in the state file: never sign beyond it
        self._ts_saved_s = -math.inf
        self._stream_ts: dict[tuple[int, int, int], int] = {}  # (link id, sys, comp) -> last accepted
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = 0
            self.mav.signing.sign_outgoing = True
        self._tlog: BinaryIO | None = None
        self._tlog_path = tlog_path
        self._open = False
        self._transport: asyncio.DatagramTransport | None = None
        self._remote: tuple[str, int] | None = None
        self._conn = None  # the mavutil connection of a stream
        self._fd: int | None = None
        self._out = bytearray()
        self._writing = False
        self._reopen_task: asyncio.Task | None = None
        self._subs: set[Subscription] = set()
        self._acks: dict[int, asyncio.Queue] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._tasks: list[asyncio.Task] = []
        self._timesync: deque[tuple[float, float]] = deque(maxlen=_TIMESYNC_KEEP)  # (rtt_s, offset_s)
        self._timesync_step: tuple[float, float] | None = None  # a sample that disagreed with the kept ones
        self._timesync_confirm_t = -math.inf
        self._autopilot_seen: asyncio.Event | None = None

    @classmethod
    def from_config(cls, cfg_mavlink, url: str | None = None, *, tlog_path: str | os.PathLike | None = None,
                    **kw) -> MavlinkLink:  # fmt: skip
        """A link from ``config.mavlink`` (``url`` overrides ``mavlink.url``). The caller decides the tlog
        path (``mavlink.tlog`` says whether to write one). Bad URLs and key files raise ``LinkError``."""
        m = cfg_mavlink
        return cls(
            url or m.url, system_id=m.system_id, component_id=m.component_id, target_system=m.target_system,
            target_component=m.target_component, heartbeat_hz=m.heartbeat_hz, signing_key_file=m.signing_key_file,
            signing_timestamp_file=m.signing_timestamp_file, tlog_path=tlog_path, **kw,
        )  # fmt: skip

    @property
    def signing(self) -> bool:
        return self._key is not None

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> MavlinkLink:
        """Open the transport (and the tlog, the signing state); ``LinkError`` when one cannot be opened."""
        loop = asyncio.get_running_loop()
        self._autopilot_seen = asyncio.Event()
        if self._key is not None:
            self._start_signing_clock()
        if self._tlog_path is not None and self._tlog is None:
            self.open_tlog(self._tlog_path)
        ep = self.endpoint
        try:
            if ep.stream:
                await self._open_stream()
            elif ep.kind == "udpin":
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(ep.host, ep.port))
            else:
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=("0.0.0.0", 0))
                self._remote = (ep.host, ep.port)
        except OSError as exc:
            self._close_tlog()
            raise LinkError(f"cannot open MAVLink {self.url}: {exc.strerror or exc}") from None
        except LinkError:
            self._close_tlog()
            raise
        self._open = True
        self._tasks = [
            asyncio.create_task(self._heartbeat_loop(), name="mavlink-heartbeat"),
            asyncio.create_task(self._timesync_loop(), name="mavlink-timesync"),
            asyncio.create_task(self._housekeeping_loop(), name="mavlink-housekeeping"),
        ]
        return self

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) of our UDP socket."""
        if self._transport is None:
            raise LinkError("link not started (or not UDP)")
        return self._transport.get_extra_info("sockname")[:2]

    async def close(self) -> None:
        """Stop the tasks, close the transport, flush and close the tlog, store the signing timestamp."""
        self._open = False
        tasks = self._tasks + ([self._reopen_task] if self._reopen_task is not None else [])
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks, self._reopen_task = [], None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._close_stream()
        self._close_tlog()
        if self._key is not None and self._ts_path and self._ts_lease:
            try:
                write_signing_timestamp(self._ts_path, self.mav.signing.timestamp)  # nothing is sent after this
            except LinkError as exc:
                log.error("%s", exc)

    async def __aenter__(self) -> MavlinkLink:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _housekeeping_loop(self) -> None:
        while True:
            await asyncio.sleep(HOUSEKEEPING_PERIOD_S)
            if self._tlog is not None:
                try:
                    self._tlog.flush()
                except OSError as exc:
                    log.error("MAVLink telemetry log: %s; closed", exc.strerror or exc)
                    self._close_tlog()
            if self._key is not None:
                s = self.mav.signing
                s.timestamp = max(s.timestamp, self._wall_timestamp())
                self._renew_lease()

    # ------------------------------------------------------------------ tlog
    def open_tlog(self, path: str | os.PathLike) -> None:
        """Append a MAVLink telemetry log (.tlog) to ``path`` from now on; ``LinkError`` if it cannot."""
        self._close_tlog()
        try:
            self._tlog = open(path, "ab")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LinkError(f"cannot open MAVLink telemetry log {path}: {exc.strerror or exc}") from None
        self._tlog_path = path

    @property
    def tlog_path(self) -> str | os.PathLike | None:
        return self._tlog_path if self._tlog is not None else None

    def _tlog_write(self, buf: bytes | bytearray) -> None:
        if self._tlog is None:
            return
        try:
            self._tlog.write(struct.pack(">Q", int(self.wall_clock() * 1e6)) + bytes(buf))
            self.stats.tlog_records += 1
        except OSError as exc:
            log.error("MAVLink telemetry log: %s; closed", exc.strerror or exc)
            self._close_tlog()

    def _close_tlog(self) -> None:
        if self._tlog is not None:
            with contextlib.suppress(OSError):
                self._tlog.close()
            self._tlog = None

    # ------------------------------------------------------------------ signing clock
    def _wall_timestamp(self) -> int:
        return int((self.wall_clock() - SIGNING_EPOCH_S) * SIGNING_UNITS_PER_S)

    def _start_signing_clock(self) -> None:
        stored = read_signing_timestamp(self._ts_path) if self._ts_path else None
        self.mav.signing.timestamp = max(self._wall_timestamp(), stored + 1 if stored is not None else 0)
        self._ts_lease, self._ts_saved_s = 0, -math.inf
        self._renew_lease(force=True)

    def _renew_lease(self, force: bool = False) -> None:
        """Store timestamp + ``SIGNING_LEASE_S`` every ``SIGNING_SAVE_PERIOD_S`` or when less than half of
        the lease is left (an incoming timestamp can move ours ahead)."""
        if not self._ts_path:
            return
        ts, now = self.mav.signing.timestamp, self.clock()
        half = SIGNING_LEASE_S / 2 * SIGNING_UNITS_PER_S
        if not force and now - self._ts_saved_s < SIGNING_SAVE_PERIOD_S and ts + half < self._ts_lease:
            return
        lease = ts + int(SIGNING_LEASE_S * SIGNING_UNITS_PER_S)
        try:
            write_signing_timestamp(self._ts_path, lease)
        except LinkError:
            if force:
                raise
            log.exception("signing timestamp not stored")
            return
        self._ts_lease, self._ts_saved_s = lease, now

    def _signature_verdict(self, msg) -> str | None:
        """None when ``msg`` may pass signing; else the reason: ``unsigned``, ``wrong_key``, ``replay``."""
        buf = msg.get_msgbuf()
        if buf[0] != mav.PROTOCOL_MARKER_V2 or not buf[2] & mav.MAVLINK_IFLAG_SIGNED:
            return None if msg.get_type() == "RADIO_STATUS" else "unsigned"  # radios inject it unsigned
        sig = hashlib.sha256(self._key + bytes(buf[:-6])).digest()[:6]
        if not hmac.compare_digest(sig, bytes(buf[-6:])):
            return "wrong_key"
        timestamp = int.from_bytes(buf[-12:-6], "little")
        stream = (buf[-13], *_frame_source(buf))
        last = self._stream_ts.get(stream)
        s = self.mav.signing
        if last is None:
            if timestamp + SIGNING_NEW_STREAM_MAX_AGE_S * SIGNING_UNITS_PER_S < s.timestamp:
                return "replay"
        elif timestamp <= last:
            return "replay"
        self._stream_ts[stream] = timestamp
        if timestamp > s.timestamp:  # MAVLink: we next sign with the newest timestamp seen
            s.timestamp = timestamp
            self._renew_lease()
        return None

    # ------------------------------------------------------------------ streams (serial, TCP)
    def _open_conn(self):
        """Blocking: open the stream with pymavlink's connection class (run in a thread)."""
        from pymavlink import mavutil  # lazily: it sets MAVLINK_DIALECT and loads a dialect

        ep = self.endpoint
        if ep.kind == "serial":
            try:
                import serial  # noqa: F401 - mavserial needs pyserial
            except ImportError:
                raise LinkError(f"cannot open MAVLink {self.url}: pyserial is not installed") from None
            conn = mavutil.mavserial(ep.device, baud=ep.baud, source_system=self.system_id,
                                     source_component=self.component_id)  # fmt: skip
        else:
            conn = mavutil.mavtcp(f"{ep.host}:{ep.port}", retries=0, source_system=self.system_id,
                                  source_component=self.component_id)  # fmt: skip
        if conn.fd is None:
            conn.close()
            raise LinkError(f"cannot open MAVLink {self.url}: no file descriptor to watch")
        return conn

    async def _open_stream(self) -> None:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()

        def deliver(conn, exc) -> None:
            if fut.done():  # timed out meanwhile
                if conn is not None:
                    conn.close()
            elif exc is not None:
                fut.set_exception(exc)
            else:
                fut.set_result(conn)

        def run() -> None:  # a daemon thread, so that a hung TCP connect never holds up the exit
            conn, err = None, None
            try:
                conn = self._open_conn()
            except LinkError as exc:
                err = exc
            except Exception as exc:  # serial.SerialException, OSError, ValueError from mavutil
                err = LinkError(f"cannot open MAVLink {self.url}: {getattr(exc, 'strerror', None) or exc}")
            with contextlib.suppress(RuntimeError):  # the loop has closed
                loop.call_soon_threadsafe(deliver, conn, err)

        threading.Thread(target=run, name="mavlink-open", daemon=True).start()
        try:
            conn = await asyncio.wait_for(fut, self.open_timeout_s)
        except TimeoutError:
            raise LinkError(f"cannot open MAVLink {self.url}: no connection within {self.open_timeout_s:g} s") from None
        self._conn, self._fd = conn, conn.fd
        os.set_blocking(self._fd, False)
        self._reset_parser()
        loop.add_reader(self._fd, self._on_readable)

    def _on_readable(self) -> None:
        try:  # TCP from the socket itself: mavtcp.recv() prints and retries on EOF, we reopen on our own
            data = self._conn.recv(4096) if self.kind == "serial" else self._conn.port.recv(4096)
        except BlockingIOError:
            return
        except Exception as exc:  # serial.SerialException (device gone), OSError (connection reset)
            self._stream_lost(str(getattr(exc, "strerror", None) or exc))
            return
        if not data:
            if self.kind == "tcp":
                self._stream_lost("closed by the peer")
            return
        self.stats.stream_reads += 1
        self._handle(self._parse(data), None)

    def _stream_write(self, buf: bytes) -> None:
        if self._fd is None or len(self._out) + len(buf) > STREAM_OUT_MAX_BYTES:
            self.stats.send_dropped += 1
            return
        self._out += buf
        self._tlog_write(buf)
        if not self._writing:
            self._flush_out()

    def _flush_out(self) -> None:
        if self._fd is None:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self.stats.send_errors += 1
            self._stream_lost(exc.strerror or str(exc))
            return
        del self._out[:n]
        loop = asyncio.get_running_loop()
        if self._out and not self._writing:
            loop.add_writer(self._fd, self._flush_out)
            self._writing = True
        elif not self._out and self._writing:
            loop.remove_writer(self._fd)
            self._writing = False

    def _close_stream(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(Exception):
                loop = asyncio.get_running_loop()
                loop.remove_reader(self._fd)
                loop.remove_writer(self._fd)
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
        self._conn, self._fd, self._writing = None, None, False
        self._out.clear()

    def _stream_lost(self, reason: str) -> None:
        log.warning("MAVLink %s lost (%s); reopening every %g s", self.url, reason, STREAM_REOPEN_PERIOD_S)
        self.stats.stream_losses += 1
        self._close_stream()
        if self._open and self._reopen_task is None:
            self._reopen_task = asyncio.get_running_loop().create_task(self._reopen_loop(), name="mavlink-reopen")

    async def _reopen_loop(self) -> None:
        try:
            while self._open:
                await asyncio.sleep(STREAM_REOPEN_PERIOD_S)
                try:
                    await self._open_stream()
                except LinkError as exc:
                    log.debug("%s", exc)
                    continue
                log.info("MAVLink %s reopened", self.url)
                return
        finally:
            self._reopen_task = None

    # ------------------------------------------------------------------ sending
    def write(self, buf: bytes) -> None:
        """The file interface pymavlink's ``MAVLink.send`` uses: one whole frame per call."""
        if not self._open:
            return
        if self.endpoint.stream:
            self._stream_write(bytes(buf))
            return
        if self._transport is None or self._remote is None:
            return  # udpin before the autopilot has written: nobody to talk to yet
        try:
            self._transport.sendto(buf, self._remote)
        except OSError:
            self.stats.send_errors += 1
            return
        self._tlog_write(buf)

    def send(self, msg) -> None:
        """Send one message now (non-blocking); a no-op before ``start()`` and after ``close()``."""
        if self._open:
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
        msgs = self._parse(data)
        while self._rx.buf_len() > 0:  # UDP never splits a frame: a partial one left over is garbage ...
            self.stats.malformed += 1
            rest = bytes(self._rx.buf[self._rx.buf_index + 1:])  # ... from its marker: parse what follows it
            self._reset_parser()
            msgs += self._parse(rest)
        self._handle(msgs, addr)

    def _parse(self, data: bytes) -> list:
        """Feed bytes to the parser; returns the messages (BAD_DATA included). After a frame that fails to
        decode (CRC, length) the bytes after its start marker are parsed again, so a stray marker in noise
        cannot swallow the valid frame behind it."""
        rx, out = self._rx, []
        try:
            msg = rx.parse_char(data)
            while msg is not None:
                out.append(msg)
                if msg.get_type() == "BAD_DATA" and not str(msg.reason).startswith("Bad prefix") and len(msg.data) > 1:
                    rest = bytes(rx.buf[rx.buf_index:])
                    self._reset_parser()
                    rx.buf = bytearray(msg.data[1:]) + rest
                msg = rx.parse_char(b"")
        except Exception:  # pymavlink raises on some garbage even in robust mode
            self.stats.malformed += 1
            self._reset_parser()
        return out

    def _reset_parser(self) -> None:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mav.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False

    def _handle(self, msgs: list, addr) -> None:
        for msg in msgs:
            name = msg.get_type()
            if name == "BAD_DATA":
                self.stats.malformed += 1
                continue
            if self._key is not None:
                verdict = self._signature_verdict(msg)
                if verdict is not None:
                    self.stats.bad_signature += 1
                    self.stats.signature_rejects[verdict] += 1
                    continue
            self._tlog_write(msg.get_msgbuf())
            if msg.get_msgId() == mav.MAVLINK_MSG_ID_UNKNOWN:  # not in our dialect: no CRC check was possible
                self.stats.unknown += 1
                continue
            self.stats.messages += 1
            self.stats.by_type[name] += 1
            src = _frame_source(msg.get_msgbuf())
            now = self.clock()
            try:
                if name == "HEARTBEAT":
                    self._on_heartbeat(msg, src, now)
                from_ap = src == self._ap_ids
                if not from_ap:
                    self.stats.rejected_by_source[name] += 1
                elif addr is not None and self.kind == "udpin":
                    self._remote = addr[:2]  # answer the autopilot where it last wrote from
                self._dispatch(name, msg, from_ap, now)
            except Exception:  # a consumer's bug or a peer's odd message must never stop the reader
                self.stats.malformed += 1
                log.exception("error dispatching %s", name)

    def is_from_autopilot(self, msg) -> bool:
        """Whether ``msg`` came from the autopilot's system and component."""
        return _frame_source(msg.get_msgbuf()) == self._ap_ids

    def _dispatch(self, name: str, msg, from_ap: bool, now: float) -> None:
        if name == "COMMAND_ACK" and from_ap:
            if msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id):
                q = self._acks.get(msg.command)
                if q is not None:
                    q.put_nowait(msg)
        elif name == "TIMESYNC" and from_ap:
            self._on_timesync(msg, now)
        for sub in list(self._subs):
            sub.offer(msg, from_ap)

    def _on_heartbeat(self, msg, src: tuple[int, int], now: float) -> None:
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return  # a GCS, camera, another companion: not the autopilot
        if self._ap_ids is None:  # a wildcard target: the first matching autopilot is ours for good
            if self.target_system not in (0, src[0]) or self.target_component not in (0, src[1]):
                return
            self._ap_ids = src
        if src != self._ap_ids:
            return
        ap = self.autopilot
        ap.system_id, ap.component_id = src
        ap.autopilot, ap.vehicle_type = msg.autopilot, msg.type
        ap.base_mode, ap.custom_mode, ap.system_status = msg.base_mode, msg.custom_mode, msg.system_status
        ap.last_heartbeat_s = now
        ap.heartbeats += 1
        if self._autopilot_seen is not None:
            self._autopilot_seen.set()

    def subscribe(
        self, names: Iterable[str] | None = None, maxsize: int = 64, *, from_autopilot_only: bool = True
    ) -> Subscription:
        """A subscription to messages of ``names`` (None = every message) from the autopilot (or from
        anyone: ``from_autopilot_only=False``); ``close()`` it when done."""
        sub = Subscription(self, frozenset(names) if names is not None else None, maxsize, from_autopilot_only)
        self._subs.add(sub)
        return sub

    async def messages(
        self, names: Iterable[str] | None = None, maxsize: int = 64, *, from_autopilot_only: bool = True
    ) -> AsyncIterator:
        """Async generator of incoming messages of ``names``; unsubscribes in ``finally``."""
        sub = self.subscribe(names, maxsize, from_autopilot_only=from_autopilot_only)
        try:
            while True:
                yield await sub.queue.get()
        finally:
            sub.close()

    async def wait_message(
        self, name: str, timeout_s: float, predicate: Callable | None = None, *, from_autopilot_only: bool = True
    ):
        """The next ``name`` message (satisfying ``predicate``) within ``timeout_s``, else ``LinkError``."""
        sub = self.subscribe([name], maxsize=256, from_autopilot_only=from_autopilot_only)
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
        """Wait for the autopilot's first heartbeat (``autopilot != INVALID`` from the target ids)."""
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
        done: Callable[[], bool] | None = None,
    ) -> int:
        """Send COMMAND_LONG (params 1-7, missing = NaN) to the target, resent up to ``retries`` times
        ``timeout_s`` apart, and wait for its COMMAND_ACK. Returns the result; raises ``LinkError`` when
        the result is not in ``accept`` or no final ACK arrives.

        ``done``: the command's effect as telemetry shows it (e.g. the mode in HEARTBEAT). Where it holds once
        an ACK is overdue, the command was carried out and its ACK lost (a flooded link): accepted, counted in
        ``stats.acks_inferred``, and not sent again."""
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
                            break  # resend, unless its effect is seen
                        if ack.result == mav.MAV_RESULT_IN_PROGRESS:
                            deadline = self.clock() + in_progress_timeout_s
                            continue
                        if ack.result in accept:
                            return int(ack.result)
                        raise LinkError(f"{command_name(command)} refused: {result_name(ack.result)}")
                    if done is not None and done():
                        self.stats.acks_inferred += 1
                        return mav.MAV_RESULT_ACCEPTED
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
        sample = (rtt, offset)
        if self._timesync and not _agree(sample, min(self._timesync)):
            step, self._timesync_step = self._timesync_step, sample
            if step is None or not _agree(sample, step):  # one sample alone is no step: ask again, now
                if now - self._timesync_confirm_t >= _TIMESYNC_CONFIRM_PERIOD_S:
                    self._timesync_confirm_t = now
                    self.send(mav.MAVLink_timesync_message(0, self._now_ns()))
                return
            log.info("TIMESYNC: the autopilot's clock stepped by %+.3f s", offset - self.clock_offset_s)
            self._timesync.clear()  # two samples agree on a new offset: the peer's clock stepped
            self._timesync.append(step)
            self.stats.timesync_steps += 1
        self._timesync_step = None
        self._timesync.append(sample)

    @property
    def clock_offset_s(self) -> float | None:
        """Autopilot clock minus ours (s), from the lowest-RTT of the recent TIMESYNC samples since its clock last
        stepped; None before the first."""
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
    "AutopilotStatus", "Endpoint", "LinkError", "LinkStats", "MavlinkLink", "PX4_AUTO_SUB_MODE", "PX4_MAIN_MODE",
    "Subscription", "command_name", "load_signing_key", "parse_signing_key", "parse_url", "px4_mode_name",
    "read_signing_timestamp", "result_name", "write_signing_timestamp",
]
