"""Frame sources: the SITL camera socket, an OpenCV device or URL, and a recorded folder.

All three implement :class:`~slot_companion.perception.frames.FrameSource` and report failures
as ``FrameStalled`` / ``FrameSourceClosed`` / ``FrameCorrupt``. These are thin I/O shells: the
wall clock appears only where a real camera gives no capture time (the OpenCV source).

Folder layout written by :class:`FrameRecorder` and read by :class:`FolderFrameSource`::

    <dir>/intrinsics.json   {"fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px"}
    <dir>/frames.csv        index,t_s,rgb,depth   (depth empty for an RGB-only frame)
    <dir>/rgb/000000.png    8-bit colour PNG
    <dir>/depth/000000.png  16-bit single-channel PNG, depth in mm, 0 = invalid
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import socket
import struct
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .frames import Frame, FrameCorrupt, FrameSource, FrameSourceClosed, FrameStalled, Intrinsics

# --------------------------------------------------------------------------- SITL camera socket
#: v1 header of docs/camera-protocol.md: magic, version, header_len, sequence, timestamp_ns,
#: width, height, flags, fx, fy, cx, cy, depth_unit_m, rgb_len, depth_len, crc32.
_HEADER = struct.Struct("<4sHHQqHHI4ffIII")
_MAGIC = b"SLCF"
_VERSION = 1
_FLAG_DEPTH = 1
_MAX_PAYLOAD_B = 64 * 1024 * 1024


#: B, the camera socket's receive buffer (Linux doubles it: room for about one 640x480 RGB-D frame of 1.5 MB), so
#: that a reader slower than the camera gets the server's newest frame rather than a queue: autotuned to 32 MB
#: here, the buffer held up to 20 frames and the perception process ran 0.7 s behind its camera
RECV_BUFFER_B = 1 << 20


class SitlCameraSource(FrameSource):
    """Client of the SITL camera server (protocol v1, ``docs/camera-protocol.md``).

    Connects on the first :meth:`read` (TCP ``host:port`` or the Unix socket ``unix_path``).
    A read that gets no complete frame within ``timeout_s`` raises ``FrameStalled`` and keeps
    the bytes received so far, so the next read continues the same frame. A bad header or CRC
    raises ``FrameCorrupt`` and drops the connection (the stream has no resync marker); a closed
    or refused connection raises ``FrameSourceClosed``. With ``reconnect`` the next read after
    either connects again. ``dropped`` counts frames the server skipped for us (sequence gaps).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 5600,
        unix_path: str | None = None,
        timeout_s: float = 1.0,
        reconnect: bool = True,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.host, self.port, self.unix_path = host, int(port), unix_path
        self.timeout_s = float(timeout_s)
        self.reconnect = reconnect
        self.dropped = 0
        self.reconnects = 0
        self.last_sequence: int | None = None
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._closed = False
        self._ever_connected = False

    @property
    def address(self) -> str:
        return f"unix:{self.unix_path}" if self.unix_path else f"tcp:{self.host}:{self.port}"

    def close(self) -> None:
        self._closed = True
        self._drop_connection()

    def read(self, timeout_s: float | None = None) -> Frame:
        if self._closed:
            raise FrameSourceClosed(f"camera source {self.address} was closed")
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else float(timeout_s))
        if self._sock is None:
            if self._ever_connected and not self.reconnect:
                raise FrameSourceClosed(f"camera server {self.address} disconnected (reconnect disabled)")
            self._connect(deadline)
        header = self._take(_HEADER.size, deadline, peek=True)
        (magic, version, header_len, seq, t_ns, w, h, flags,
         fx, fy, cx, cy, depth_unit_m, rgb_len, depth_len, crc) = _HEADER.unpack(header)  # fmt: skip
        self._check_header(magic, version, header_len, w, h, flags, rgb_len, depth_len, depth_unit_m)
        payload = self._take(_HEADER.size + rgb_len + depth_len, deadline, peek=False)[_HEADER.size :]
        if zlib.crc32(payload) != crc:
            self._corrupt(f"CRC mismatch in frame {seq}")
        try:
            intr = Intrinsics(float(fx), float(fy), float(cx), float(cy), int(w), int(h))
        except ValueError as exc:
            self._corrupt(f"frame {seq}: {exc}")
        rgb = np.frombuffer(payload, np.uint8, count=rgb_len).reshape(h, w, 3)
        depth_mm = None
        if depth_len:
            depth = np.frombuffer(payload, "<u2", offset=rgb_len).reshape(h, w)
            if abs(depth_unit_m - 1e-3) < 1e-9:
                depth_mm = depth.astype(np.uint16)
            else:  # convert any other unit to mm
                depth_mm = np.clip(np.rint(depth * (depth_unit_m * 1e3)), 0, 65535).astype(np.uint16)
        if self.last_sequence is not None and seq > self.last_sequence + 1:
            self.dropped += seq - self.last_sequence - 1
        self.last_sequence = seq
        return Frame(t_s=t_ns * 1e-9, intrinsics=intr, rgb=rgb, depth_mm=depth_mm)

    # -- internals ---------------------------------------------------------------------------

    def _check_header(self, magic, version, header_len, w, h, flags, rgb_len, depth_len, unit) -> None:
        if magic != _MAGIC:
            self._corrupt(f"bad magic {magic!r} (expected {_MAGIC!r})")
        if version != _VERSION or header_len != _HEADER.size:
            self._corrupt(f"unsupported protocol version {version} / header length {header_len}")
        has_depth = bool(flags & _FLAG_DEPTH)
        ok = (
            w > 0 and h > 0 and rgb_len == w * h * 3
            and depth_len == (w * h * 2 if has_depth else 0)
            and rgb_len + depth_len <= _MAX_PAYLOAD_B
            and (not has_depth or (math.isfinite(unit) and unit > 0))
        )  # fmt: skip
        if not ok:
            self._corrupt(f"inconsistent header: {w}x{h}, flags {flags}, rgb {rgb_len} B, depth {depth_len} B")

    def _corrupt(self, why: str) -> None:
        self._drop_connection()
        raise FrameCorrupt(f"camera stream {self.address}: {why}; connection dropped")

    def _connect(self, deadline: float) -> None:
        wait_s = max(deadline - time.monotonic(), 1e-3)
        try:
            if self.unix_path:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(wait_s)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_B)
                sock.connect(self.unix_path)
            else:
                family, kind, proto, _, addr = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)[0]
                sock = socket.socket(family, kind, proto)
                sock.settimeout(wait_s)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_B)  # before connect: the window
                sock.connect(addr)
        except TimeoutError:
            raise FrameStalled(f"camera server {self.address}: connect timed out") from None
        except OSError as exc:
            raise FrameSourceClosed(f"camera server {self.address} not reachable: {exc.strerror or exc}") from None
        if self._ever_connected:
            self.reconnects += 1
        self._ever_connected = True
        self._sock = sock
        self._buf.clear()
        self.last_sequence = None

    def _take(self, n: int, deadline: float, peek: bool) -> bytes:
        """First n buffered bytes (receiving as needed); removed from the buffer unless ``peek``."""
        while len(self._buf) < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FrameStalled(f"camera server {self.address}: no complete frame within the timeout")
            assert self._sock is not None
            self._sock.settimeout(remaining)
            try:
                chunk = self._sock.recv(max(n - len(self._buf), 65536))
            except TimeoutError:
                continue
            except OSError as exc:
                self._drop_connection()
                raise FrameSourceClosed(f"camera server {self.address}: {exc.strerror or exc}") from None
            if not chunk:
                self._drop_connection()
                raise FrameSourceClosed(f"camera server {self.address} closed the connection")
            self._buf += chunk
        out = bytes(self._buf[:n])
        if not peek:
            del self._buf[:n]
        return out

    def _drop_connection(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self._sock = None
        self._buf.clear()


# --------------------------------------------------------------------------- OpenCV device / URL
class OpenCVFrameSource(FrameSource):
    """RGB frames from ``cv2.VideoCapture`` (a device index such as 0, or a file / stream URL).

    Frames carry no depth (``depth_mm = None``). ``intrinsics`` describe the calibrated image
    size; a device delivering another size gets them scaled. The capture time is ``clock()``
    when the frame was grabbed (a monotonic clock by default). The device is opened on the first
    read; a device that cannot be opened raises ``FrameSourceClosed`` naming it. A failed grab is
    ``FrameStalled``; after ``max_failures`` in a row the capture is reopened once (a camera or a
    stream that dropped), and if that fails too the source counts as closed. A video file that
    ends is closed.
    """

    def __init__(
        self,
        device: int | str,
        intrinsics: Intrinsics,
        clock: Callable[[], float] = time.monotonic,
        max_failures: int = 5,
        open_timeout_s: float = 5.0,
    ) -> None:
        self.device = device
        self.intrinsics = intrinsics
        self.clock = clock
        self.max_failures = int(max_failures)
        self.open_timeout_s = float(open_timeout_s)
        self._cap: cv2.VideoCapture | None = None
        self._failures = 0
        self._closed = False

    def _open(self) -> None:
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(self.open_timeout_s * 1e3),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self.open_timeout_s * 1e3),
        ]  # fmt: skip
        cap = cv2.VideoCapture(self.device, cv2.CAP_ANY, params)
        if not cap.isOpened():
            cap.release()
            kind = "camera device" if isinstance(self.device, int) else "video source"
            raise FrameSourceClosed(f"cannot open {kind} {self.device!r} (missing, busy or unsupported)")
        self._cap = cap
        self._failures = 0

    def read(self, timeout_s: float | None = None) -> Frame:
        if self._closed:
            raise FrameSourceClosed(f"video source {self.device!r} was closed")
        if self._cap is None:
            self._open()
        assert self._cap is not None
        ok, bgr = self._cap.read()
        t_s = float(self.clock())
        if not ok or bgr is None:
            self._failures += 1
            if isinstance(self.device, str) and Path(self.device).is_file():  # a video file has ended
                self.close()
                raise FrameSourceClosed(f"end of video file {self.device!r}")
            if self._failures >= self.max_failures:
                self._cap.release()
                self._cap = None
                try:
                    self._open()
                except FrameSourceClosed:
                    self._closed = True
                    raise FrameSourceClosed(f"video source {self.device!r} stopped delivering frames") from None
            raise FrameStalled(f"video source {self.device!r}: no frame ({self._failures} failed grabs)")
        self._failures = 0
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
            raise FrameCorrupt(f"video source {self.device!r}: unsupported image {bgr.dtype} {bgr.shape}")
        h, w = bgr.shape[:2]
        return Frame(t_s, self._scaled_intrinsics(w, h), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None)

    def _scaled_intrinsics(self, w: int, h: int) -> Intrinsics:
        k = self.intrinsics
        if (w, h) == (k.width_px, k.height_px):
            return k
        sx, sy = w / k.width_px, h / k.height_px
        # pixel centres at integers: scale about the image corner at (-0.5, -0.5)
        return Intrinsics(k.fx_px * sx, k.fy_px * sy, (k.cx_px + 0.5) * sx - 0.5, (k.cy_px + 0.5) * sy - 0.5, w, h)

    def close(self) -> None:
        self._closed = True
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# --------------------------------------------------------------------------- recorded folder
_INDEX = "frames.csv"
_INTRINSICS = "intrinsics.json"
_COLUMNS = ["index", "t_s", "rgb", "depth"]


class FrameRecorder:
    """Writes frames to a folder that :class:`FolderFrameSource` replays (layout: module docstring).

    The index is flushed after every frame, so a recording cut short by a crash stays readable.
    Refuses a folder that already holds a recording. Frames must share one set of intrinsics.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if (self.folder / _INDEX).exists():
            raise FileExistsError(f"{self.folder} already holds a recording")
        (self.folder / "rgb").mkdir(parents=True, exist_ok=True)
        (self.folder / "depth").mkdir(exist_ok=True)
        self._index = open(self.folder / _INDEX, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._index)
        self._writer.writerow(_COLUMNS)
        self._intrinsics: Intrinsics | None = None
        self._last_t_s = -math.inf
        self.n = 0

    def write(self, frame: Frame) -> None:
        if self._index.closed:
            raise ValueError("recorder is closed")
        if self._intrinsics is None:
            self._intrinsics = frame.intrinsics
            (self.folder / _INTRINSICS).write_text(json.dumps(frame.intrinsics.as_dict(), indent=1), encoding="utf-8")
        elif frame.intrinsics != self._intrinsics:
            raise ValueError("frame intrinsics changed during the recording")
        if not frame.t_s > self._last_t_s:
            raise ValueError(f"frame time {frame.t_s} s does not increase (last {self._last_t_s} s)")
        name = f"{self.n:06d}.png"
        if not cv2.imwrite(str(self.folder / "rgb" / name), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {self.folder / 'rgb' / name}")
        depth_name = ""
        if frame.depth_mm is not None:
            depth_name = f"depth/{name}"
            if not cv2.imwrite(str(self.folder / depth_name), frame.depth_mm):
                raise OSError(f"cannot write {self.folder / depth_name}")
        self._writer.writerow([self.n, repr(float(frame.t_s)), f"rgb/{name}", depth_name])
        self._index.flush()
        self._last_t_s = frame.t_s
        self.n += 1

    def close(self) -> None:
        self._index.close()

    def __enter__(self) -> FrameRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FolderFrameSource(FrameSource):
    """Replays a folder written by :class:`FrameRecorder`, frame after frame, as fast as asked.

    A missing or malformed index raises ``FrameSourceClosed`` when the source is built. A frame
    whose image is missing or unreadable raises ``FrameCorrupt`` and is skipped; the end of the
    recording raises ``FrameSourceClosed``. Timestamps are the recorded ones.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        try:
            k = json.loads((self.folder / _INTRINSICS).read_text(encoding="utf-8"))
            self.intrinsics = Intrinsics(
                float(k["fx_px"]), float(k["fy_px"]), float(k["cx_px"]), float(k["cy_px"]),
                int(k["width_px"]), int(k["height_px"]),
            )  # fmt: skip
            with open(self.folder / _INDEX, newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames != _COLUMNS:
                    raise ValueError(f"columns {reader.fieldnames}, expected {_COLUMNS}")
                self._rows = [(float(r["t_s"]), r["rgb"], r["depth"]) for r in reader]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise FrameSourceClosed(f"{self.folder} is not a readable recording: {exc}") from None
        times = [r[0] for r in self._rows]
        if any(not math.isfinite(t) for t in times) or any(b <= a for a, b in zip(times, times[1:])):
            raise FrameSourceClosed(f"{self.folder}/{_INDEX}: timestamps must be finite and increasing")
        self._next = 0
        self._closed = False

    def __len__(self) -> int:
        return len(self._rows)

    def read(self, timeout_s: float | None = None) -> Frame:
        if self._closed or self._next >= len(self._rows):
            raise FrameSourceClosed(f"end of recording {self.folder}")
        i = self._next
        self._next += 1
        t_s, rgb_name, depth_name = self._rows[i]
        bgr = cv2.imread(str(self.folder / rgb_name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FrameCorrupt(f"{self.folder / rgb_name}: missing or not an image (frame {i} skipped)")
        depth = None
        if depth_name:
            depth = cv2.imread(str(self.folder / depth_name), cv2.IMREAD_UNCHANGED)
            if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
                raise FrameCorrupt(f"{self.folder / depth_name}: missing or not 16-bit depth (frame {i} skipped)")
        try:
            return Frame(t_s, self.intrinsics, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth)
        except ValueError as exc:
            raise FrameCorrupt(f"{self.folder}: frame {i}: {exc}") from None

    def close(self) -> None:
        self._closed = True


# --------------------------------------------------------------------------- factory
def open_frame_source(url: str, intrinsics: Intrinsics, timeout_s: float = 1.0) -> FrameSource:
    """Build a source from a URL-like string.

    ``sitl://HOST:PORT`` or ``sitl+unix:///path/to/socket`` (SITL camera server),
    ``folder:///path/to/recording`` (replay), ``device:N`` (OpenCV device index N), a stream of
    ``STREAM_SCHEMES`` (``rtsp://...``) or an existing video file goes to OpenCV as is; anything else
    is a ValueError naming the URL.
    """
    if url.startswith("sitl+unix://"):
        return SitlCameraSource(unix_path=url[len("sitl+unix://") :], timeout_s=timeout_s)
    if url.startswith("sitl://"):
        host, _, port = url[len("sitl://") :].rpartition(":")
        if not port.isdigit():
            raise ValueError(f"camera URL {url!r}: expected sitl://HOST:PORT")
        return SitlCameraSource(host=host or "127.0.0.1", port=int(port), timeout_s=timeout_s)
    if url.startswith("folder://"):
        return FolderFrameSource(url[len("folder://") :])
    if url.startswith("device:"):
        index = url[len("device:") :]
        if not index.isdigit():
            raise ValueError(f"camera URL {url!r}: expected device:N")
        return OpenCVFrameSource(int(index), intrinsics)
    scheme, sep, _ = url.partition("://")
    if sep and scheme.lower() not in STREAM_SCHEMES:
        raise ValueError(f"camera URL {url!r}: unknown scheme {scheme!r} (expected sitl://HOST:PORT, sitl+unix://PATH, "
                         f"folder://PATH, device:N, {'/'.join(sorted(STREAM_SCHEMES))}:// or a video file)")
    if not sep and not Path(url).exists():  # a video file or a device node (/dev/video0)
        raise ValueError(f"camera URL {url!r}: no such video file (or give sitl://, folder://, device:N, a stream)")
    return OpenCVFrameSource(url, intrinsics)


#: URL schemes handed to OpenCV (FFmpeg / GStreamer) as streams
STREAM_SCHEMES = frozenset({"rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt", "file"})
