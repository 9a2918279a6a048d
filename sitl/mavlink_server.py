"""MAVLink vehicle side of the SITL: a PX4-like autopilot (sysid 1, compid 1) on one or more UDP endpoints.

Speaks MAVLink 2 with pymavlink's ``common`` dialect. NED/FRD <-> ENU/FLU conversion happens here and
only here. What it does:
- HEARTBEAT as MAV_AUTOPILOT_PX4 quadrotor, PX4 custom_mode; STATUSTEXT for autopilot events.
- COMMAND_LONG / COMMAND_INT with a COMMAND_ACK for every copy (resent copies too): ARM_DISARM,
  NAV_TAKEOFF, NAV_LAND, DO_SET_MODE, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  REQUEST_AUTOPILOT_CAPABILITIES, DO_GIMBAL_MANAGER_CONFIGURE, DO_GIMBAL_MANAGER_PITCHYAW; anything
  else -> MAV_RESULT_UNSUPPORTED.
- SET_ATTITUDE_TARGET, type_mask 7 (attitude + thrust), 3 (attitude + yaw-rate feed-forward) and 128
  (body rates + thrust); other masks are ignored and counted (``unsupported_setpoints``).
- SET_POSITION_TARGET_LOCAL_NED with PX4's type masks: position, velocity, or both (velocity as
  feed-forward), optional acceleration feed-forward, each with yaw and/or yaw rate (MAVSDK's
  set_position_ned, set_velocity_ned, set_velocity_body, set_position_velocity_ned, ...). A group is used
  only when none of its ignore bits is set (as PX4). Frames LOCAL_NED (the local frame below),
  LOCAL_OFFSET_NED (relative to the vehicle) and BODY_NED / BODY_OFFSET_NED (relative to the vehicle,
  turned by its heading). Acceleration alone, force (bit 512), unknown bits and other frames are ignored
  and counted (``unsupported_setpoints``). Every setpoint kind is proof of life for OFFBOARD.
- Telemetry per endpoint at rates settable with SET_MESSAGE_INTERVAL (``DEFAULT_RATES_HZ``).
- TIMESYNC: a request (tc1 = 0) gets a reply with tc1 = the SITL's simulated time since boot in ns and ts1
  echoed (time_boot_ms / time_usec count from the same boot; without a reboot the simulated time itself).
- The PARAM protocol with PX4's bytewise encoding (PARAM_SET echoes the value); MPC_THR_HOVER is the
  airframe's hover thrust (``sitl/airframes/*.yaml``).
- Gimbal protocol v2 as manager (compid 1) of a non-MAVLink device (gimbal_device_id 1):
  GIMBAL_MANAGER_INFORMATION on REQUEST_MESSAGE, DO_GIMBAL_MANAGER_CONFIGURE per the MAVLink spec (ids
  take control, 0 = nobody, -1 = unchanged, -2 = the sender, -3 = release if the sender is in control),
  GIMBAL_MANAGER_STATUS with the controllers. While someone is in primary control only its setpoints
  are obeyed; others' are ignored and counted (``gimbal_not_in_control``), DO_GIMBAL_MANAGER_PITCHYAW
  gets DENIED.
- Links: each UDP datagram is parsed on its own. A datagram from an address other than the endpoint's
  remote is obeyed only if it holds nothing but valid MAVLink (CRC ok) from a plausible peer (not the
  SITL's own sysid/compid, not sysid 0) and the remote has been silent for ``PEER_TIMEOUT_S`` (wall
  clock); then that address becomes the remote. A udpout endpoint's configured address may always take
  its link back, and a link whose remote went silent falls back to it. Everything else from a stranger
  is dropped (``foreign_datagrams``). With signing, only a correctly signed message may move a link.
- MAVLink 2 signing (optional, ``signing_key``: the 32-byte key; ``load_signing_key`` reads the companion's
  key-file format, 64 hex digits in a file readable by its owner only): everything sent is signed (link id
  0, one timestamp for all endpoints, 10 us units since 2015-01-01, following the wall clock and the newest
  timestamp accepted). A received message must carry a valid signature (checked before its timestamp, so a
  forged frame cannot advance a stream) with a timestamp newer than the last one accepted from its (link id,
  system, component) stream, on any endpoint (a new stream at most ``SIGNING_NEW_STREAM_MAX_AGE_S`` behind
  ours); unsigned messages are refused except RADIO_STATUS. Refusals are counted in ``stats``
  (``bad_signature``, and ``signature_unsigned`` / ``signature_wrong_key`` / ``signature_replay``), accepted
  signed messages in ``signed_messages``. The key itself is never logged.
- Faults (``sitl.faults``, put in effect by the runner): ``set_faults(MavlinkFaults(...))`` takes endpoints
  down one or both ways, suppresses or corrupts messages; ``reboot_begin()`` / ``reboot_end()`` model a
  restart of the autopilot's MAVLink side (silent, then a new boot: time from 0, sequence from 0).
Malformed bytes, messages for other systems, bad values and unsupported requests are ignored and
counted in ``stats``; nothing a peer sends can raise out of ``service()``.

Attitude in ATTITUDE, ATTITUDE_QUATERNION, ODOMETRY and the GLOBAL_POSITION_INT heading is the
autopilot's estimate ``SimVehicle.q_wb_est`` (the true attitude unless the vehicle has an attitude
error); rates, IMU and gimbal angles are the sensors' (true) values.

The local frame of LOCAL_POSITION_NED / ODOMETRY is the simulator world (origin at the world origin,
z = 0 on the ground plane), rotated to NED; GLOBAL_POSITION_INT places that origin at ``origin``.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import os
import socket
import stat
import struct
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

from sitl.autopilot import MODES, CommandResult, mode_from_main_sub
from sitl.faults import nan_value
from sitl.rotations import matrix_to_euler_zyx, matrix_to_quat, quat_product, quat_to_rot
from sitl.vehicle import SimVehicle

log = logging.getLogger(__name__)

GIMBAL_DEVICE_ID = 1  # a non-MAVLink gimbal device behind the manager (ids 1-6)
EARTH_RADIUS_M = 6378137.0
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)  # deg, deg, m AMSL (PX4 SITL's default home)
PX4_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release, PX4 encoding
PEER_TIMEOUT_S = 3.0  # s (wall clock) of silence after which another address may take a link over
SIGNING_EPOCH_S = 1420070400.0  # 2015-01-01T00:00:00Z, the MAVLink signing timestamp origin
SIGNING_UNITS_PER_S = 100_000  # the signing timestamp counts 10 us
SIGNING_NEW_STREAM_MAX_AGE_S = 60.0  # s a new incoming stream may start behind our timestamp (pymavlink's rule)

#: Default telemetry rates per endpoint (Hz), like PX4's onboard MAVLink mode.
DEFAULT_RATES_HZ = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mav.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: 5.0,
    mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: 10.0,
    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: 0.0,
    mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: 0.0,
    mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION: 0.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: 0.0,
}

SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_BATTERY | mav.MAV_SYS_STATUS_PREARM_CHECK
)  # fmt: skip

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK) and the frames flown
_PT_POS, _PT_VEL, _PT_ACC = 0x007, 0x038, 0x1C0
_PT_FORCE, _PT_YAW_IGNORE, _PT_YAW_RATE_IGNORE = 0x200, 0x400, 0x800
_PT_FRAMES = (
    mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED, mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED
)  # fmt: skip

# ---------------------------------------------------------------- frame conversion (NED/FRD <-> ENU/FLU)
_S = math.sqrt(0.5)
_Q_NED_ENU = np.array([0.0, _S, _S, 0.0])  # T_NED_ENU = rotation by pi about (1, 1, 0)/sqrt 2
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])  # T_FRD_FLU = rotation by pi about x


def _canonical(q: np.ndarray) -> np.ndarray:
    return -q if q[0] < 0 else q


def quat_enu_flu_to_ned_frd(q_enu_flu) -> np.ndarray:
    """q of R_ned_frd = T_NED_ENU R_enu_flu T_FLU_FRD (w >= 0). Self-inverse (both maps are rotations by pi)."""
    return _canonical(quat_product(quat_product(_Q_NED_ENU, np.asarray(q_enu_flu, dtype=float)), _Q_FRD_FLU))


def quat_ned_frd_to_enu_flu(q_ned_frd) -> np.ndarray:
    """q of R_enu_flu = T_ENU_NED R_ned_frd T_FRD_FLU (w >= 0)."""
    return quat_enu_flu_to_ned_frd(q_ned_frd)


def quat_body_flu_to_frd(q) -> np.ndarray:
    """Conjugate a body-relative rotation (e.g. camera to body) from FLU to FRD axes: T R T, T = diag(1,-1,-1)."""
    return _canonical(quat_product(quat_product(_Q_FRD_FLU, np.asarray(q, dtype=float)), _Q_FRD_FLU))


def enu_to_ned(v) -> np.ndarray:
    """(x, y, z) ENU -> (y, x, -z) NED; the same map converts NED back to ENU."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


def flu_to_frd(v) -> np.ndarray:
    """(x, y, z) FLU -> (x, -y, -z) FRD; the same map converts FRD back to FLU."""
    return np.array([v[0], -v[1], -v[2]], dtype=float)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------- PX4 bytewise parameter encoding
def param_encode(value: float, param_type: str) -> float:
    """PARAM_VALUE.param_value for a REAL32 ("f") or INT32 ("i", bytes reinterpreted) parameter."""
    if param_type == "i":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(np.float32(value))


def param_decode(wire: float, param_type: str) -> float:
    if param_type == "i":
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


_MAV_TYPE_OF = {"f": mav.MAV_PARAM_TYPE_REAL32, "i": mav.MAV_PARAM_TYPE_INT32}


def _text(s) -> str:
    if isinstance(s, bytes):
        s = s.decode("ascii", errors="replace")
    return s.split("\x00", 1)[0]


# ---------------------------------------------------------------- signing
class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file and the reason, never the key."""


def load_signing_key(path: str) -> bytes:
    """The 32-byte key in the file ``path``: 64 hex digits (surrounding whitespace ignored), in a regular file
    (not a symbolic link) with no group / other permission bits, the format of the companion's
    ``mavlink.signing_key_file``. ``SigningKeyError`` otherwise."""
    where = f"MAVLink signing key file {path}"
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        reason = "is a symbolic link; name the file itself" if os.path.islink(path) else exc.strerror
        raise SigningKeyError(f"{where}: {reason}") from None
    try:  # the checks are on the opened file, not on the name
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{where}: not a regular file")
        if st.st_mode & 0o077:
            raise SigningKeyError(f"{where}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others access it; "
                                  f"it must be readable by its owner only (chmod 600)")  # fmt: skip
        data = os.read(fd, 200)
    except OSError as exc:
        raise SigningKeyError(f"{where}: {exc.strerror}") from None
    finally:
        os.close(fd)
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise SigningKeyError(f"{where}: must hold 64 hex digits (a 32-byte key)")
    return key


class Signing:
    """The autopilot's signing state, one for all endpoints: the key, our timestamp (pymavlink's
    ``MAVLinkSigning``, shared by every endpoint's sender) and the last timestamp accepted per incoming
    (link id, system, component) stream."""

    def __init__(self, key: bytes, wall_clock=time.time) -> None:
        if len(key) != 32:
            raise SigningKeyError("MAVLink signing key: must be 32 bytes")
        self._key, self.wall_clock = bytes(key), wall_clock
        self.state = mav.MAVLinkSigning()
        self.state.secret_key, self.state.sign_outgoing, self.state.link_id = self._key, True, 0
        self.state.timestamp = self._wall_timestamp()
        self.stream_ts: dict[tuple[int, int, int], int] = {}

    def __repr__(self) -> str:  # never the key
        return f"Signing(timestamp={self.state.timestamp}, streams={len(self.stream_ts)})"

    def _wall_timestamp(self) -> int:
        return int((self.wall_clock() - SIGNING_EPOCH_S) * SIGNING_UNITS_PER_S)

    def follow_clock(self) -> None:
        """Our timestamp never falls behind the wall clock."""
        self.state.timestamp = max(self.state.timestamp, self._wall_timestamp())

    def new_boot(self) -> None:
        """A restarted autopilot forgets the incoming streams (the key and our timestamp persist, as PX4's)."""
        self.stream_ts.clear()
        self.follow_clock()

    def verdict(self, msg) -> str | None:
        """None when ``msg`` passes; else ``unsigned``, ``wrong_key`` or ``replay``."""
        buf = msg.get_msgbuf()
        if buf[0] != mav.PROTOCOL_MARKER_V2 or not buf[2] & mav.MAVLINK_IFLAG_SIGNED:
            return None if msg.get_type() == "RADIO_STATUS" else "unsigned"  # radios inject it unsigned
        sig = hashlib.sha256(self._key + bytes(buf[:-6])).digest()[:6]
        if not hmac.compare_digest(sig, bytes(buf[-6:])):
            return "wrong_key"
        timestamp = int.from_bytes(buf[-12:-6], "little")
        stream = (buf[-13], buf[5], buf[6])
        last = self.stream_ts.get(stream)
        if last is None:
            if timestamp + SIGNING_NEW_STREAM_MAX_AGE_S * SIGNING_UNITS_PER_S < self.state.timestamp:
                return "replay"
        elif timestamp <= last:
            return "replay"
        self.stream_ts[stream] = timestamp
        self.state.timestamp = max(self.state.timestamp, timestamp)  # MAVLink: sign with the newest seen
        return None


# ---------------------------------------------------------------- endpoints
class _Endpoint:
    """One UDP link with its own MAVLink parser, sequence numbers and message intervals.

    ``udpout:HOST:PORT`` sends to HOST:PORT (its home) from ``local_port`` (0 = any); ``udpin:HOST:PORT``
    binds HOST:PORT and has no remote until a peer writes. Who may become the remote (no stranger
    redirects a link): see ``offer``. ``mav`` sends (signing, when on, is the server's shared state);
    ``rx`` parses, with no key: signatures are checked by the server (``Signing.verdict``).
    """

    def __init__(self, spec: str, sysid: int, compid: int, local_port: int = 0) -> None:
        kind, _, rest = spec.partition(":")
        host, _, port = rest.rpartition(":")
        if kind not in ("udpout", "udpin") or not host or not port.isdigit():
            raise ValueError(f"bad MAVLink endpoint {spec!r}; expected udpout:HOST:PORT or udpin:HOST:PORT")
        self.spec = spec
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if kind == "udpin":
            self.sock.bind((host, int(port)))
            self.home: tuple[str, int] | None = None
        else:
            self.sock.bind(("0.0.0.0", local_port))
            self.home = (socket.gethostbyname(host), int(port))
        self.remote = self.home
        self.remote_heard_s = time.monotonic() if self.home else -math.inf  # the home counts as heard at start
        self.peer_timeout_s = PEER_TIMEOUT_S
        self.sock.setblocking(False)
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.interval_s = {mid: (1.0 / hz if hz > 0 else 0.0) for mid, hz in DEFAULT_RATES_HZ.items()}
        self.next_due_s: dict[int, float] = {}
        self.send_errors = 0
        self.rx_enabled = True  # False (a fault): datagrams are read and thrown away, as lost on the link
        self.tx_enabled = True  # False (a fault): nothing is sent (pymavlink's sequence still counts on)
        self.rx_lost = self.tx_lost = 0  # datagrams lost to faults

    def new_boot(self, sysid: int, compid: int, signing: Signing | None = None) -> None:
        """A restarted autopilot (``autopilot_reboot``): a fresh MAVLink state (sequence from 0, empty parser)
        and the default message intervals."""
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        if signing is not None:
            self.mav.signing = signing.state
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.interval_s = {mid: (1.0 / hz if hz > 0 else 0.0) for mid, hz in DEFAULT_RATES_HZ.items()}
        self.next_due_s = {}

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def write(self, buf: bytes) -> None:  # file interface used by pymavlink's MAVLink.send
        if self.remote is None:
            return
        if not self.tx_enabled:
            self.tx_lost += 1
            return
        try:
            self.sock.sendto(buf, self.remote)
        except OSError:
            self.send_errors += 1

    def receive(self) -> list[tuple[bytes, tuple[str, int]]]:
        """The datagrams waiting, with their senders' addresses (nothing is decided here)."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable from a peer that is not there yet
                return out
            if not self.rx_enabled:
                self.rx_lost += 1
                continue
            out.append((data, addr))

    def remote_alive(self, now_s: float) -> bool:
        return self.remote is not None and now_s - self.remote_heard_s <= self.peer_timeout_s

    def offer(self, addr: tuple[str, int], now_s: float) -> bool:
        """A datagram from ``addr`` that holds only valid MAVLink (CRC ok, nothing truncated) from a
        plausible peer (not the SITL's own sysid/compid, not sysid 0): is ``addr`` the remote now?

        The remote keeps the link while it is alive (valid MAVLink from it within ``peer_timeout_s``
        s, wall clock; the home counts as heard at start). Another address takes over only from a silent
        remote, except the home, which may always take its link back. Garbage never counts."""
        if addr == self.remote:
            self.remote_heard_s = now_s
            return True
        if addr == self.home or not self.remote_alive(now_s):
            self.remote, self.remote_heard_s = addr, now_s
            return True
        return False

    def fall_back(self, now_s: float) -> bool:
        """A udpout link whose remote moved away from home and then went silent returns home."""
        if self.home is None or self.remote == self.home or self.remote_alive(now_s):
            return False
        self.remote, self.remote_heard_s = self.home, now_s
        return True

    def reset_parser(self) -> None:
        """Forget partial bytes: a MAVLink packet never spans UDP datagrams, so a stranger's truncated
        packet cannot swallow the next sender's bytes."""
        m = self.rx
        m.buf, m.buf_index, m.expected_length, m.have_prefix_error = bytearray(), 0, mav.HEADER_LEN_V1 + 2, False

    def pending_bytes(self) -> int:
        return len(self.rx.buf) - self.rx.buf_index

    def close(self) -> None:
        self.sock.close()


@dataclass(frozen=True)
class MavlinkFaults:
    """The faults in effect on the MAVLink side (set by the runner from ``sitl.faults``; empty = none).

    ``rx_down`` / ``tx_down``: endpoint indices that receive nothing (datagrams read and lost) / send nothing;
    ``suppressed``: message names never sent (``imu_dropout``); ``corrupt``: message names sent with every
    float field replaced by ``sitl.faults.nan_value`` (``telemetry_nan``, ``corrupt_values`` its ``values``)."""

    rx_down: frozenset[int] = frozenset()
    tx_down: frozenset[int] = frozenset()
    suppressed: frozenset[str] = frozenset()
    corrupt: frozenset[str] = frozenset()
    corrupt_values: str = "mixed"


#: telemetry_nan leaves these float fields alone (covariances already carry NaN = unknown)
_NOT_CORRUPTED = {"pose_covariance", "velocity_covariance", "repr_offset_q"}
#: telemetry_nan's absurd integers of GLOBAL_POSITION_INT: lat 180 deg, lon -200 deg, 2000 km, 327 m/s, hdg 655 deg
_ABSURD_INTS = {"lat": 1_800_000_000, "lon": -2_000_000_000, "alt": 2_000_000_000, "relative_alt": -2_000_000_000,
                "vx": 32767, "vy": -32767, "vz": 32767, "hdg": 65534}  # fmt: skip


def corrupt_message(msg, n: int, values: str) -> None:
    """Overwrite, in place, every float field of a telemetry message (arrays element-wise; not the covariances)
    with ``nan_value(n, values)`` (signs alternating field by field), and GLOBAL_POSITION_INT's integers with
    absurd values (``_ABSURD_INTS``). Time stamps are kept. The ``telemetry_nan`` fault."""
    k = 0
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes, strict=True):
        if name in _ABSURD_INTS and msg.get_type() == "GLOBAL_POSITION_INT":
            setattr(msg, name, _ABSURD_INTS[name])
        elif ftype == "float" and name not in _NOT_CORRUPTED:
            old = getattr(msg, name)
            if isinstance(old, list):
                setattr(msg, name, [nan_value(n, values, 1 if (k + i) % 2 == 0 else -1) for i in range(len(old))])
                k += len(old)
            else:
                setattr(msg, name, nan_value(n, values, 1 if k % 2 == 0 else -1))
                k += 1


@dataclass
class GimbalControl:
    """Who controls the gimbal (GIMBAL_MANAGER_STATUS); 0 = nobody."""

    primary: tuple[int, int] = (0, 0)
    secondary: tuple[int, int] = (0, 0)


@dataclass
class ServerStats:
    """Counters of what the server received and ignored."""

    counts: Counter = field(default_factory=Counter)

    def __getitem__(self, key: str) -> int:
        return self.counts[key]

    def bump(self, key: str) -> None:
        self.counts[key] += 1


class MavlinkServer:
    """The vehicle side of MAVLink for one ``SimVehicle``. Call ``service()`` often (>= 100 Hz) from the loop
    that steps the vehicle; its clock is the vehicle's simulated time."""

    def __init__(
        self,
        vehicle: SimVehicle,
        endpoints: Iterable[str] = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550"),
        *,
        sysid: int = 1,
        compid: int = 1,
        origin: tuple[float, float, float] = DEFAULT_ORIGIN,
        local_ports: Iterable[int] | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        """``signing_key``: the 32-byte MAVLink 2 signing key (None = unsigned; see the module docstring)."""
        self.v = vehicle
        self.sysid, self.compid = int(sysid), int(compid)
        self.origin = origin
        eps = list(endpoints)
        ports = list(local_ports) if local_ports is not None else [0] * len(eps)
        self.endpoints: list[_Endpoint] = []
        try:
            for spec, lp in zip(eps, ports, strict=True):
                self.endpoints.append(_Endpoint(spec, self.sysid, self.compid, lp))
        except Exception:
            self.close()
            raise
        self.signing = Signing(signing_key) if signing_key is not None else None
        if self.signing is not None:
            for ep in self.endpoints:
                ep.mav.signing = self.signing.state
        self.stats = ServerStats()
        self.gimbal_control = GimbalControl()
        self.faults = MavlinkFaults()
        self.rebooting = False  # autopilot_reboot: the MAVLink side is down (nothing in, nothing out)
        self.boot_t_s = 0.0  # s (simulated), when the autopilot (re)booted: time_boot_ms / time_usec count from it
        self.boots = 1
        self._n_corrupted = 0
        self._events_sent = vehicle.autopilot.event_count
        self._param_names = sorted(vehicle.autopilot.params)
        ap = vehicle.autopilot
        ap.params["MAV_SYS_ID"] = self.sysid
        self._producers = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mav.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mav.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: self._gimbal_manager_information,
            mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION: self._gimbal_device_information,
            mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: self._gimbal_manager_status,
            mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: self._gimbal_device_attitude_status,
            mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
        }
        self._handlers = {
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "GIMBAL_MANAGER_SET_ATTITUDE": self._on_gimbal_manager_set_attitude,
            "GIMBAL_MANAGER_SET_PITCHYAW": self._on_gimbal_manager_set_pitchyaw,
        }

    # ------------------------------------------------------------------ faults
    def set_faults(self, faults: MavlinkFaults) -> None:
        """Put ``faults`` in effect (replacing the previous ones); see ``MavlinkFaults``."""
        self.faults = faults
        self._update_links()

    def _update_links(self) -> None:
        f = self.faults
        for i, ep in enumerate(self.endpoints):
            ep.rx_enabled = not (self.rebooting or i in f.rx_down)
            ep.tx_enabled = not (self.rebooting or i in f.tx_down)

    def reboot_begin(self) -> None:
        """The autopilot's MAVLink side goes down (``autopilot_reboot``): from now on nothing is received (datagrams
        lost) and nothing is sent, until ``reboot_end``."""
        self.rebooting = True
        self._update_links()

    def reboot_end(self) -> None:
        """The autopilot is back with a new boot: time_boot_ms / time_usec / TIMESYNC count from now (0), MAVLink
        sequence numbers from 0, message intervals at their defaults, nobody in gimbal control, the sysid
        from MAV_SYS_ID (PX4 applies it on restart); events of the downtime are never sent."""
        self.rebooting = False
        self.boot_t_s = self.v.t_s
        self.boots += 1
        self.sysid = int(self.v.autopilot.params["MAV_SYS_ID"])
        self.gimbal_control = GimbalControl()
        self._events_sent = self.v.autopilot.event_count
        if self.signing is not None:
            self.signing.new_boot()
        for ep in self.endpoints:
            ep.new_boot(self.sysid, self.compid, self.signing)
        self._update_links()

    # ------------------------------------------------------------------ loop
    def sockets(self) -> list[socket.socket]:
        return [e.sock for e in self.endpoints]

    def service(self) -> None:
        """Handle everything received, then send the telemetry that is due."""
        if self.signing is not None:
            self.signing.follow_clock()
        for ep in self.endpoints:
            for data, addr in ep.receive():
                self._handle_bytes(ep, data, addr)
            if ep.fall_back(time.monotonic()):
                self.stats.bump("remote_switches")
        self._send_events()
        t = self.v.t_s
        for ep in self.endpoints:
            for mid, interval in ep.interval_s.items():
                if interval <= 0.0:
                    continue
                due = ep.next_due_s.get(mid, 0.0)
                if t + 1e-9 >= due:
                    ep.next_due_s[mid] = max(due + interval, t) if due > 0 else t + interval
                    self._send(ep, mid)

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()

    def _handle_bytes(self, ep: _Endpoint, data: bytes, addr: tuple[str, int] | None = None) -> None:
        """Parse one datagram on its own. With signing, messages not correctly signed are dropped (counted);
        messages claiming the SITL's own sysid/compid (or sysid 0) are dropped; a datagram from an address
        other than the remote is handled only if it held nothing else and the endpoint's ``offer`` makes that
        address the remote (otherwise dropped as ``foreign_datagrams``)."""
        self.stats.bump("datagrams")
        ep.reset_parser()
        try:
            parsed = ep.rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some garbage even in robust mode
            parsed, clean = [], False
            self.stats.bump("malformed")
        else:
            clean = ep.pending_bytes() == 0
            if not clean:
                self.stats.bump("malformed")  # truncated
        msgs = []
        for msg in parsed:
            if msg.get_type() == "BAD_DATA":
                self.stats.bump("malformed")
                clean = False
                continue
            verdict = self.signing.verdict(msg) if self.signing is not None else None
            if verdict is not None:
                self.stats.bump("bad_signature")
                self.stats.bump(f"signature_{verdict}")
                clean = False
            elif (msg.get_srcSystem(), msg.get_srcComponent()) == (self.sysid, self.compid) or not msg.get_srcSystem():
                self.stats.bump("own_or_zero_id")  # a loop, or a second "us": never obeyed
                clean = False
            else:
                if self.signing is not None:
                    self.stats.bump("signed_messages")
                msgs.append(msg)
        ep.reset_parser()
        if addr is not None and addr != ep.remote:
            if not (clean and msgs) or not ep.offer(addr, time.monotonic()):
                self.stats.bump("foreign_datagrams")
                return
            self.stats.bump("remote_switches")
        elif addr is not None and msgs:
            ep.offer(addr, time.monotonic())  # the remote is alive
        for msg in msgs:
            name = msg.get_type()
            self.stats.bump("messages")
            handler = self._handlers.get(name)
            if handler is None:
                continue
            try:
                handler(ep, msg)
            except Exception:  # a peer's message must never stop the simulator
                self.stats.bump("handler_errors")
                log.exception("error handling %s", name)

    def _send(self, ep: _Endpoint, mid: int) -> bool:
        producer = self._producers.get(mid)
        if producer is None:
            return False
        f = self.faults
        if f.suppressed and mav.mavlink_map[mid].msgname in f.suppressed:
            return False
        msg = producer()
        if msg is None:
            return False
        if f.corrupt and msg.get_type() in f.corrupt:
            corrupt_message(msg, self._n_corrupted, f.corrupt_values)
            self._n_corrupted += 1
        ep.mav.send(msg)
        return True

    def _broadcast(self, msg) -> None:
        for ep in self.endpoints:
            ep.mav.send(msg)

    def _send_events(self) -> None:
        """Autopilot events as STATUSTEXT to every endpoint."""
        ap = self.v.autopilot
        n_new = min(ap.event_count - self._events_sent, len(ap.events))
        for _, text in ap.events[len(ap.events) - n_new :] if n_new > 0 else []:
            self._broadcast(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, text[:50].encode(), 0, 0))
        self._events_sent = ap.event_count

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.sysid) and (target_component is None or target_component in (0, self.compid))
        if not ok:
            self.stats.bump("not_for_us")
        return ok

    # ------------------------------------------------------------------ time
    @property
    def _t_ms(self) -> int:
        """time_boot_ms: ms since the autopilot booted (the simulated clock, restarted by a reboot)."""
        return int((self.v.t_s - self.boot_t_s) * 1000.0) & 0xFFFFFFFF

    @property
    def _t_us(self) -> int:
        """time_usec: us since boot (as PX4's hrt, which ``time_usec`` carries without GPS time)."""
        return int((self.v.t_s - self.boot_t_s) * 1e6)

    # ------------------------------------------------------------------ telemetry
    def _heartbeat(self):
        ap = self.v.autopilot
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode == "POSCTL":
            base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        elif ap.mode == "OFFBOARD":
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, ap.custom_mode, status, 3
        )

    def _sys_status(self):
        c = self.stats.counts
        errors = min(c["malformed"] + c["handler_errors"], 0xFFFF)
        return mav.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS, 200, 16200, -1, 90, 0, errors, 0, 0, 0, 0, 0, 0, 0
        )

    def _extended_sys_state(self):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, int(self.v.autopilot.landed_state))

    def _q_ned_frd(self) -> np.ndarray:
        """The autopilot's attitude ESTIMATE in NED/FRD (the true attitude when the vehicle has no attitude error)."""
        return quat_enu_flu_to_ned_frd(self.v.q_wb_est)

    def _attitude(self):
        roll, pitch, yaw = matrix_to_euler_zyx(quat_to_rot(self._q_ned_frd()))
        w = flu_to_frd(self.v.x[10:13])
        return mav.MAVLink_attitude_message(self._t_ms, roll, pitch, yaw, w[0], w[1], w[2])

    def _attitude_quaternion(self):
        q = self._q_ned_frd()
        w = flu_to_frd(self.v.x[10:13])
        return mav.MAVLink_attitude_quaternion_message(self._t_ms, *q, w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0])

    def _local_position_ned(self):
        p, v = enu_to_ned(self.v.x[0:3]), enu_to_ned(self.v.x[7:10])
        return mav.MAVLink_local_position_ned_message(self._t_ms, *p, *v)

    def _odometry(self):
        p = enu_to_ned(self.v.x[0:3])
        q = self._q_ned_frd()
        v_frd = flu_to_frd(self.v.R_wb.T @ self.v.x[7:10])  # velocity in the child (body) frame
        w = flu_to_frd(self.v.x[10:13])
        nan21 = [math.nan] + [0.0] * 20
        return mav.MAVLink_odometry_message(
            self._t_us, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *p, list(q), *v_frd, *w,
            nan21, nan21, 0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100,
        )  # fmt: skip

    def _geodetic(self, pos_w_m) -> tuple[int, int, int]:
        lat0, lon0, alt0 = self.origin
        lat = lat0 + math.degrees(pos_w_m[1] / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(pos_w_m[0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((alt0 + pos_w_m[2]) * 1000.0))

    def _global_position_int(self):
        x = self.v.x
        lat, lon, alt = self._geodetic(x[0:3])
        rel = int(round((x[2] - self.v.autopilot.home_pos_w_m[2]) * 1000.0))
        vn = enu_to_ned(x[7:10]) * 100.0
        _, _, yaw = matrix_to_euler_zyx(quat_to_rot(self._q_ned_frd()))
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        vx, vy, vz = (int(round(c)) for c in vn)
        return mav.MAVLink_global_position_int_message(self._t_ms, lat, lon, alt, rel, vx, vy, vz, hdg)

    def _highres_imu(self):
        s = self.v.read_imu()
        acc, gyr = flu_to_frd(s.accel_m_s2), flu_to_frd(s.gyro_rad_s)
        mag_ned = np.array([0.21, 0.015, 0.43])  # gauss, roughly the field at the default origin
        mag = quat_to_rot(quat_enu_flu_to_ned_frd(self.v.x[3:7])).T @ mag_ned  # the sensor sees the true attitude
        alt = self.origin[2] + float(self.v.x[2])
        p_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return mav.MAVLink_highres_imu_message(self._t_us, *acc, *gyr, *mag, p_hpa, 0.0, alt, 25.0, 0x1FFF, 0)

    def _home_position(self):
        home = self.v.autopilot.home_pos_w_m
        lat, lon, alt = self._geodetic(home)
        p = enu_to_ned(home)
        return mav.MAVLink_home_position_message(lat, lon, alt, *p, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._t_us)

    def _autopilot_version(self):
        caps = (
            mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mav.MAV_PROTOCOL_CAPABILITY_COMPONENT_IMPLEMENTS_GIMBAL_MANAGER
        )  # fmt: skip
        return mav.MAVLink_autopilot_version_message(
            caps, PX4_FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid, [0] * 18
        )

    def _attitude_target(self):
        ap = self.v.autopilot
        q = quat_enu_flu_to_ned_frd(ap.last_q_sp)
        r = flu_to_frd(ap.last_rate_sp)
        return mav.MAVLink_attitude_target_message(self._t_ms, 0, list(q), r[0], r[1], r[2], ap.last_thrust_sp)

    # ------------------------------------------------------------------ gimbal (manager + device)
    def _gimbal_limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """MAVLink (pitch_min, pitch_max), (yaw_min, yaw_max) in rad: pitch = -tilt, yaw = -pan."""
        pitch, yaw = (0.0, 0.0), (0.0, 0.0)
        for j in self.v.gimbal.spec.joints:
            if j.axis == "tilt":
                pitch = (-j.max_rad, -j.min_rad)
            else:
                yaw = (-j.max_rad, -j.min_rad)
        return pitch, yaw

    def _gimbal_caps(self, prefix: str) -> int:
        axes = self.v.gimbal.axes
        f = 0
        if "tilt" in axes:
            f |= getattr(mav, f"{prefix}_HAS_PITCH_AXIS") | getattr(mav, f"{prefix}_HAS_PITCH_LOCK")
        if "pan" in axes:
            f |= getattr(mav, f"{prefix}_HAS_YAW_AXIS") | getattr(mav, f"{prefix}_HAS_YAW_FOLLOW")
            f |= getattr(mav, f"{prefix}_HAS_YAW_LOCK")
        return f

    def _gimbal_manager_information(self):
        (p0, p1), (y0, y1) = self._gimbal_limits()
        return mav.MAVLink_gimbal_manager_information_message(
            self._t_ms, self._gimbal_caps("GIMBAL_MANAGER_CAP_FLAGS"), GIMBAL_DEVICE_ID, 0.0, 0.0, p0, p1, y0, y1
        )

    def _gimbal_device_information(self):
        (p0, p1), (y0, y1) = self._gimbal_limits()
        model = ("tilt" if self.v.gimbal.spec.n_g == 1 else "pan-tilt").encode()
        return mav.MAVLink_gimbal_device_information_message(
            self._t_ms, b"slot-sitl", model, b"", 0, 0, 0, self._gimbal_caps("GIMBAL_DEVICE_CAP_FLAGS"), 0,
            0.0, 0.0, p0, p1, y0, y1, GIMBAL_DEVICE_ID, 0,
        )  # fmt: skip

    def _gimbal_manager_status(self):
        gc = self.gimbal_control
        flags = mav.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | mav.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        return mav.MAVLink_gimbal_manager_status_message(
            self._t_ms, flags, GIMBAL_DEVICE_ID, *gc.primary, *gc.secondary
        )

    def _gimbal_device_attitude_status(self):
        g = self.v.gimbal
        q = quat_body_flu_to_frd(matrix_to_quat(g.R_b_c()))
        rates = np.zeros(3)
        for i, axis in enumerate(g.axes):
            rates[1 if axis == "tilt" else 2] = -g.rate_rad_s[i]  # FRD: pitch rate = -tilt rate, yaw = -pan
        flags = (
            mav.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mav.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
            | mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
        )  # fmt: skip
        return mav.MAVLink_gimbal_device_attitude_status_message(
            0, 0, self._t_ms, flags, list(q), *rates, 0, math.nan, math.nan, GIMBAL_DEVICE_ID
        )

    def _gimbal_allowed(self, sysid: int, compid: int) -> bool:
        """Anyone while nobody is in primary control, else the primary controller only (as PX4's gimbal
        manager: the secondary controller is reported, not obeyed)."""
        gc = self.gimbal_control
        if gc.primary in ((0, 0), (sysid, compid)):
            return True
        self.stats.bump("gimbal_not_in_control")
        return False

    def _gimbal_device_ok(self, device_id: float) -> bool:
        return math.isfinite(device_id) and int(device_id) in (0, GIMBAL_DEVICE_ID, self.compid)

    def _set_gimbal(self, pitch_rad: float, yaw_rad: float, pitch_rate: float, yaw_rate: float, flags: int) -> None:
        """Apply MAVLink pitch/yaw (+ rates; NaN = ignore) to the joints: tilt = -pitch, pan = -yaw."""
        g = self.v.gimbal
        n = g.spec.n_g
        angles, rates = np.full(n, math.nan), np.full(n, math.nan)
        it, ip = g.joint_index("tilt"), g.joint_index("pan")
        if it is not None:
            if math.isfinite(pitch_rad):
                angles[it] = -pitch_rad
            elif math.isfinite(pitch_rate):
                rates[it] = -pitch_rate
        if ip is not None:
            if math.isfinite(yaw_rad):
                if flags & mav.GIMBAL_MANAGER_FLAGS_YAW_LOCK or flags & mav.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME:
                    _, _, vehicle_yaw = matrix_to_euler_zyx(quat_to_rot(self._q_ned_frd()))
                    yaw_rad = _wrap_pi(yaw_rad - vehicle_yaw)
                angles[ip] = -yaw_rad
            elif math.isfinite(yaw_rate):
                rates[ip] = -yaw_rate
        for i in range(n):
            if math.isfinite(angles[i]) and not g.lo[i] <= angles[i] <= g.hi[i]:
                self.stats.bump("gimbal_clipped")
        if np.any(np.isfinite(angles)):
            g.set_angle_target(angles)
        if np.any(np.isfinite(rates)):
            g.set_rate_target(rates)

    def _gimbal_message_ok(self, msg) -> bool:
        return (
            self._for_us(msg.target_system, msg.target_component)
            and self._gimbal_device_ok(msg.gimbal_device_id)
            and self._gimbal_allowed(msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _on_gimbal_manager_set_attitude(self, ep: _Endpoint, msg) -> None:
        if not self._gimbal_message_ok(msg):
            return
        q = np.asarray(msg.q, dtype=float)
        rates = (msg.angular_velocity_y, msg.angular_velocity_z)
        if np.all(np.isfinite(q)) and 0.5 < np.linalg.norm(q) < 1.5:
            R = quat_to_rot(q)  # camera in vehicle FRD (or earth-yaw) axes
            _, pitch, yaw = matrix_to_euler_zyx(R)
            self._set_gimbal(pitch, yaw, math.nan, math.nan, msg.flags)
        elif any(math.isfinite(r) for r in rates):
            self._set_gimbal(math.nan, math.nan, rates[0], rates[1], msg.flags)
        else:
            self.stats.bump("bad_values")

    def _on_gimbal_manager_set_pitchyaw(self, ep: _Endpoint, msg) -> None:
        if not self._gimbal_message_ok(msg):
            return
        vals = (msg.pitch, msg.yaw, msg.pitch_rate, msg.yaw_rate)
        if not any(math.isfinite(v) for v in vals):
            self.stats.bump("bad_values")
            return
        self._set_gimbal(*vals, msg.flags)

    # ------------------------------------------------------------------ commands
    def _ack(self, ep: _Endpoint, msg, result: int) -> None:
        ep.mav.send(
            mav.MAVLink_command_ack_message(msg.command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _on_command(self, ep: _Endpoint, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            p += [float(msg.x), float(msg.y), float(msg.z)]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        try:
            result = self._command(ep, msg, msg.command, p)
        except Exception:
            self.stats.bump("handler_errors")
            log.exception("command %s failed", msg.command)
            result = CommandResult.FAILED
        self._ack(ep, msg, result)
        if result == CommandResult.ACCEPTED and msg.command in (
            mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
        ):  # fmt: skip
            mid = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION if msg.command != mav.MAV_CMD_REQUEST_MESSAGE else int(p[0])
            self._send(ep, mid)

    def _command(self, ep: _Endpoint, msg, cmd: int, p: list[float]) -> int:
        ap = self.v.autopilot
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                self.stats.bump("bad_values")
                return CommandResult.DENIED
            force = p[1] == 21196.0
            return ap.arm(force) if p[0] == 1.0 else ap.disarm(force)
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            alt = None
            if math.isfinite(p[6]):  # param7: altitude AMSL
                alt = p[6] - (self.origin[2] + ap.home_pos_w_m[2])
            return ap.takeoff(alt)
        if cmd == mav.MAV_CMD_NAV_LAND:
            return ap.land()
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return CommandResult.UNSUPPORTED
            main = int(p[1]) if math.isfinite(p[1]) else -1
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            mode = mode_from_main_sub(main, sub)
            return CommandResult.UNSUPPORTED if mode is None else ap.set_mode(mode)
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])) or int(p[0]) not in self._producers:
                return CommandResult.UNSUPPORTED
            mid, us = int(p[0]), p[1]
            if us < 0:
                ep.interval_s[mid] = 0.0
            elif us == 0:
                hz = DEFAULT_RATES_HZ.get(mid, 0.0)
                ep.interval_s[mid] = 1.0 / hz if hz > 0 else 0.0
            else:
                ep.interval_s[mid] = max(us * 1e-6, 1e-3)  # at most 1 kHz
            ep.next_due_s[mid] = self.v.t_s
            return CommandResult.ACCEPTED
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            ok = math.isfinite(p[0]) and int(p[0]) in self._producers
            return CommandResult.ACCEPTED if ok else CommandResult.UNSUPPORTED
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return CommandResult.ACCEPTED
        if cmd == mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            return self._gimbal_configure(msg, p)
        if cmd == mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            if not self._gimbal_device_ok(p[6] if math.isfinite(p[6]) else 0.0):
                return CommandResult.DENIED
            if not self._gimbal_allowed(msg.get_srcSystem(), msg.get_srcComponent()):
                return CommandResult.DENIED
            vals = [math.radians(v) if math.isfinite(v) else math.nan for v in p[:4]]
            flags = int(p[4]) if math.isfinite(p[4]) else 0
            self._set_gimbal(*vals, flags)
            return CommandResult.ACCEPTED
        self.stats.bump("unsupported_commands")
        return CommandResult.UNSUPPORTED

    def _gimbal_configure(self, msg, p: list[float]) -> int:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: params 1/2 the primary, 3/4 the secondary controller's
        sysid/compid, per the MAVLink spec: an id pair takes control (anyone may take it over), 0 = no one
        in control, -1 = leave unchanged, -2 = the sender itself, -3 = release if the sender is in
        control (else unchanged); param7 the gimbal device id (0 = all)."""
        if not self._gimbal_device_ok(p[6] if math.isfinite(p[6]) else 0.0):
            return CommandResult.DENIED
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        gc = self.gimbal_control

        def pick(current: tuple[int, int], sysid: float, compid: float) -> tuple[int, int]:
            if not (math.isfinite(sysid) and math.isfinite(compid)) or sysid == -1:
                return current
            if sysid == -2:
                return sender
            if sysid == -3:
                return (0, 0) if current == sender else current
            if 0 <= sysid <= 255 and 0 <= compid <= 255:
                return int(sysid), int(compid)
            self.stats.bump("bad_values")
            return current

        gc.primary = pick(gc.primary, p[0], p[1])
        gc.secondary = pick(gc.secondary, p[2], p[3])
        return CommandResult.ACCEPTED

    # ------------------------------------------------------------------ setpoints
    def _on_set_attitude_target(self, ep: _Endpoint, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        rates_ignored = mask & 0x07
        if mask & (64 | 32):  # throttle ignored / thrust_body: not supported
            self.stats.bump("unsupported_setpoints")
            return
        ap, t = self.v.autopilot, self.v.t_s
        if not mask & 128:
            if rates_ignored not in (7, 3):
                self.stats.bump("unsupported_setpoints")
                return
            q = quat_ned_frd_to_enu_flu(np.asarray(msg.q, dtype=float)) if np.all(np.isfinite(msg.q)) else msg.q
            yaw_ff = -float(msg.body_yaw_rate) if rates_ignored == 3 else 0.0  # FRD yaw rate (down) -> ENU (up)
            ok = ap.set_attitude_setpoint(t, q, float(msg.thrust), yaw_ff)
        else:
            if rates_ignored:
                self.stats.bump("unsupported_setpoints")
                return
            w = flu_to_frd([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
            ok = ap.set_rate_setpoint(t, w, float(msg.thrust))
        if not ok:
            self.stats.bump("bad_values")

    def _on_set_position_target_local_ned(self, ep: _Endpoint, msg) -> None:
        """PX4's reading of the type mask: a group (position, velocity, acceleration) is used only when
        none of its three ignore bits is set; yaw and yaw rate each by their own bit (a NaN yaw = hold).
        Needs a position or a velocity; acceleration is a feed-forward (force, bit 512, unsupported)."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        use_pos, use_vel, use_acc = (not mask & bits for bits in (_PT_POS, _PT_VEL, _PT_ACC))
        frame = int(msg.coordinate_frame)
        if mask & ~0xFFF or (use_acc and mask & _PT_FORCE) or not (use_pos or use_vel) or frame not in _PT_FRAMES:
            self.stats.bump("unsupported_setpoints")
            return
        _, _, heading_ned = matrix_to_euler_zyx(quat_to_rot(self._q_ned_frd()))
        c, s = math.cos(heading_ned), math.sin(heading_ned)
        body = frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)

        def ned(v) -> np.ndarray:  # a NED vector of this frame -> world ENU (body frames: turned by the heading)
            v = np.array(v, dtype=float)
            if body:
                v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
            return enu_to_ned(v)

        pos = vel = acc = None
        if use_pos:
            pos = ned((msg.x, msg.y, msg.z))
            if frame != mav.MAV_FRAME_LOCAL_NED:  # offset and body frames: relative to the vehicle
                pos = pos + self.v.x[0:3]
        if use_vel:
            vel = ned((msg.vx, msg.vy, msg.vz))
        if use_acc:
            acc = ned((msg.afx, msg.afy, msg.afz))
        yaw = None if mask & _PT_YAW_IGNORE or math.isnan(msg.yaw) else _wrap_pi(math.pi / 2 - msg.yaw)
        yaw_rate = None if mask & _PT_YAW_RATE_IGNORE else -float(msg.yaw_rate)  # NED (down) -> ENU (up)
        if not self.v.autopilot.set_trajectory_setpoint(self.v.t_s, pos, vel, acc, yaw, yaw_rate):
            self.stats.bump("bad_values")

    # ------------------------------------------------------------------ parameters / timesync
    def _param_value(self, name: str):
        ap = self.v.autopilot
        t = ap.param_type(name)
        return mav.MAVLink_param_value_message(
            name.encode(), param_encode(ap.params[name], t), _MAV_TYPE_OF[t], len(self._param_names),
            self._param_names.index(name),
        )  # fmt: skip

    def _on_param_request_list(self, ep: _Endpoint, msg) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            for name in self._param_names:
                ep.mav.send(self._param_value(name))

    def _on_param_request_read(self, ep: _Endpoint, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                self.stats.bump("unknown_params")
                return
            name = self._param_names[msg.param_index]
        else:
            name = _text(msg.param_id)
        if name not in self.v.autopilot.params:
            self.stats.bump("unknown_params")
            return
        ep.mav.send(self._param_value(name))

    def _on_param_set(self, ep: _Endpoint, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _text(msg.param_id)
        ap = self.v.autopilot
        t = ap.param_type(name)
        if t is None:
            self.stats.bump("unknown_params")
            return
        if msg.param_type != _MAV_TYPE_OF[t] or not ap.set_param(name, param_decode(msg.param_value, t)):
            self.stats.bump("bad_values")
        ep.mav.send(self._param_value(name))  # the (possibly unchanged) value: the client checks it

    def _on_timesync(self, ep: _Endpoint, msg) -> None:
        if msg.tc1 == 0:
            ep.mav.send(mav.MAVLink_timesync_message(int((self.v.t_s - self.boot_t_s) * 1e9), msg.ts1))


__all__ = [
    "DEFAULT_RATES_HZ",
    "MODES",
    "MavlinkFaults",
    "MavlinkServer",
    "Signing",
    "SigningKeyError",
    "corrupt_message",
    "enu_to_ned",
    "flu_to_frd",
    "load_signing_key",
    "param_decode",
    "param_encode",
    "quat_body_flu_to_frd",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
]
