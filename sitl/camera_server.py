"""Camera frame server: rendered RGB-D frames to the companion over a local stream socket.

Protocol: ``docs/camera-protocol.md`` (64-byte little-endian header with magic, version,
sequence, timestamp, size, intrinsics, payload lengths and CRC-32, then RGB8 and uint16 depth in
mm; no pose).

Entry point for the runner::

    server = CameraServer(fx_px=457.0, fy_px=457.0, cx_px=319.5, cy_px=239.5, port=5600)
    # or CameraServer.for_camera(scenario.camera, port=5600)
    server.start()                      # binds (TCP 127.0.0.1:port, or unix_path) and accepts
    server.publish(t_s, rgb, depth_mm)  # at the camera rate; never blocks on a client
    server.close()

``publish(..., corrupt=MODE, rng=rng)`` sends a frame corrupted as ``corrupt_frame`` describes (the
``camera_corrupt`` fault). ``port=0`` picks a free port (read it back from ``server.port``). ``publish``
encodes the frame once and hands it to every client's one-frame slot; a sender thread per client writes it out. A
slow client therefore only loses frames (counted in ``stats()``), it never stalls the caller;
a client that takes no bytes for ``send_timeout_s`` is dropped.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import stat
import struct
import threading
import zlib

import numpy as np

MAGIC = b"SLCF"
VERSION = 1
#: header layout, see docs/camera-protocol.md: magic, version, header_len, sequence, timestamp_ns,
#: width, height, flags, fx, fy, cx, cy, depth_unit_m, rgb_len, depth_len, crc32
HEADER = struct.Struct("<4sHHQqHHI4ffIII")
FLAG_DEPTH = 1
DEPTH_UNIT_M = 0.001
DEFAULT_PORT = 5600


def check_frame(t_s: float, rgb: np.ndarray, depth_mm: np.ndarray | None) -> None:
    """ValueError unless rgb is non-empty uint8 (H, W, 3), depth uint16 (H, W) or None, t_s finite."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise ValueError(f"rgb must be a non-empty uint8 (H, W, 3) array, got {getattr(rgb, 'dtype', type(rgb))} "
                         f"{getattr(rgb, 'shape', '')}")  # fmt: skip
    h, w = rgb.shape[:2]
    if h > 65535 or w > 65535:
        raise ValueError(f"image {w}x{h} too large for the protocol")
    if depth_mm is not None and (
        not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.uint16 or depth_mm.shape != (h, w)
    ):
        raise ValueError(f"depth must be uint16 ({h}, {w}), got {getattr(depth_mm, 'dtype', type(depth_mm))} "
                         f"{getattr(depth_mm, 'shape', '')}")  # fmt: skip
    if not math.isfinite(t_s):
        raise ValueError(f"timestamp must be finite, got {t_s}")


def encode_frame(
    sequence: int,
    t_s: float,
    rgb: np.ndarray,
    depth_mm: np.ndarray | None,
    intrinsics_px: tuple[float, float, float, float],
) -> bytes:
    """One wire frame (header + payload) of an RGB8 (H, W, 3) image and optional uint16 mm depth (H, W)."""
    check_frame(t_s, rgb, depth_mm)
    h, w = rgb.shape[:2]
    rgb_b = np.ascontiguousarray(rgb).tobytes()
    if depth_mm is None:
        depth_b, flags = b"", 0
    else:
        depth_b, flags = np.ascontiguousarray(depth_mm, dtype="<u2").tobytes(), FLAG_DEPTH
    crc = zlib.crc32(depth_b, zlib.crc32(rgb_b))
    fx, fy, cx, cy = intrinsics_px
    header = HEADER.pack(
        MAGIC, VERSION, HEADER.size, sequence, round(t_s * 1e9), w, h, flags,
        fx, fy, cx, cy, DEPTH_UNIT_M, len(rgb_b), len(depth_b), crc,
    )  # fmt: skip
    return b"".join((header, rgb_b, depth_b))


def corrupt_frame(frame: bytes, mode: str, rng: np.random.Generator) -> bytes:
    """A wire frame (``encode_frame``) corrupted as a faulty camera link would deliver it (``camera_corrupt``
    fault), within what the protocol lets a client detect or not:

    - ``noise``: the payload replaced by random bytes, the CRC recomputed: a valid frame of garbage
      (undetectable by the protocol; RGB noise, depth mostly beyond the 9 m range);
    - ``crc``: a run of 64-4096 payload bytes overwritten with random bytes, the header's CRC that of the
      original (validation step 3 fails);
    - ``size``: the header's width one more than the image's, lengths unchanged (``rgb_len != width * height * 3``:
      validation step 2 fails; the stream stays in step);
    - ``truncated``: the header unchanged but only the first half of the payload sent; the next frame follows
      at once, so a client reads into it (CRC mismatch: out of step, reconnect).
    Random bytes from ``rng`` (the caller seeds it)."""
    header, payload = frame[: HEADER.size], frame[HEADER.size :]
    if mode == "noise":
        payload = rng.bytes(len(payload))
        fields = list(HEADER.unpack(header))
        fields[-1] = zlib.crc32(payload)
        return HEADER.pack(*fields) + payload
    if mode == "crc":
        n = int(rng.integers(64, 4097))
        n = min(n, len(payload))
        at = int(rng.integers(0, len(payload) - n + 1))
        return header + payload[:at] + rng.bytes(n) + payload[at + n :]
    if mode == "size":
        fields = list(HEADER.unpack(header))
        fields[5] = (fields[5] + 1) & 0xFFFF  # width
        return HEADER.pack(*fields) + payload
    if mode == "truncated":
        return header + payload[: len(payload) // 2]
    raise ValueError(f"unknown corruption {mode!r}; expected noise, crc, size or truncated")


#: B, each client socket's send buffer (Linux doubles it), below one frame: a client slower than the camera
#: blocks the sender, and its one-frame slot keeps the newest frame (``dropped`` counts the others), as a camera
#: driver's latest-frame queue does; autotuned to 4 MB the kernel queued 2-3 frames behind it
SEND_BUFFER_B = 1 << 18


class _Client:
    """One connected client: a one-frame slot and a sender thread."""

    def __init__(self, sock: socket.socket, name: str, send_timeout_s: float, on_exit) -> None:
        self.sock = sock
        self.name = name
        self.sent = 0
        self.dropped = 0
        self._pending: bytes | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._on_exit = on_exit
        sock.settimeout(send_timeout_s)
        self._thread = threading.Thread(target=self._run, name=f"camera-client {name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def offer(self, frame: bytes) -> None:
        with self._cond:
            if self._pending is not None:
                self.dropped += 1
            self._pending = frame
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    while self._pending is None and not self._closed:
                        self._cond.wait()
                    if self._closed:
                        return
                    frame, self._pending = self._pending, None
                self.sock.sendall(frame)  # a timeout or a closed peer ends this client
                self.sent += 1
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                self.sock.close()
            self._on_exit(self)


class CameraServer:
    """Serves published frames to every connected client (TCP on ``host:port`` or a Unix socket)."""

    def __init__(
        self,
        fx_px: float,
        fy_px: float,
        cx_px: float,
        cy_px: float,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        unix_path: str | None = None,
        send_timeout_s: float = 5.0,
    ) -> None:
        self.intrinsics_px = (float(fx_px), float(fy_px), float(cx_px), float(cy_px))
        if not all(math.isfinite(v) for v in self.intrinsics_px) or fx_px <= 0 or fy_px <= 0:
            raise ValueError(f"camera intrinsics must be finite with fx, fy > 0, got {self.intrinsics_px}")
        if send_timeout_s <= 0:
            raise ValueError(f"send_timeout_s must be > 0, got {send_timeout_s}")
        self.host, self.unix_path, self.send_timeout_s = host, unix_path, send_timeout_s
        self._port = int(port)
        self._listener: socket.socket | None = None
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._accept_thread: threading.Thread | None = None
        self._sequence = 0

    @classmethod
    def for_camera(cls, spec, **kwargs) -> CameraServer:
        """A server for frames of ``spec`` (a ``sitl.camera.CameraSpec``); kwargs as for the constructor."""
        return cls(spec.fx_px, spec.fy_px, spec.cx_px, spec.cy_px, **kwargs)

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> CameraServer:
        """Bind, listen and start accepting clients; returns self. Raises OSError if the address is taken."""
        if self._listener is not None:
            return self
        if self.unix_path is not None:
            with contextlib.suppress(FileNotFoundError):
                if stat.S_ISSOCK(os.stat(self.unix_path).st_mode):
                    os.unlink(self.unix_path)  # stale socket of an earlier run
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.bind(self.unix_path)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, self._port))
            self._port = sock.getsockname()[1]
        sock.listen(8)
        sock.settimeout(0.1)
        self._listener = sock
        self._stop.clear()
        self._accept_thread = threading.Thread(target=self._accept_loop, name="camera-accept", daemon=True)
        self._accept_thread.start()
        return self

    def close(self) -> None:
        """Stop accepting, disconnect every client, release the address. Idempotent."""
        self._stop.set()
        if self._accept_thread is not None:
            self._accept_thread.join(2.0)
            self._accept_thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            if self.unix_path is not None:
                with contextlib.suppress(OSError):
                    os.unlink(self.unix_path)
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            c.close()
        for c in clients:
            c.join(1.0)

    def __enter__(self) -> CameraServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The bound TCP port (the free port chosen when constructed with ``port=0``)."""
        return self._port

    # -- frames ------------------------------------------------------------------------------

    def publish(
        self, t_s: float, rgb: np.ndarray, depth_mm: np.ndarray | None, *, corrupt: str | None = None,
        rng: np.random.Generator | None = None,
    ) -> int:  # fmt: skip
        """Send one frame (RGB8 (H, W, 3) in R, G, B order; uint16 depth in mm, 0 = invalid) to all clients.

        Never blocks on a client. Returns the frame's sequence number. Raises ValueError on a
        malformed image (wrong dtype / shape) or a non-finite time. ``corrupt`` (a fault): send it
        corrupted by ``corrupt_frame`` (noise, crc, size, truncated) with random bytes from ``rng``.
        """
        seq = self._sequence
        with self._lock:
            clients = list(self._clients)
        if clients:
            frame = encode_frame(seq, t_s, rgb, depth_mm, self.intrinsics_px)
            if corrupt is not None:
                frame = corrupt_frame(frame, corrupt, rng if rng is not None else np.random.default_rng(seq))
            for c in clients:
                c.offer(frame)
        else:
            check_frame(t_s, rgb, depth_mm)  # the same errors with or without a client
        self._sequence += 1
        return seq

    def stats(self) -> dict:
        """Frames published; per connected client: frames sent and dropped (slow client)."""
        with self._lock:
            clients = list(self._clients)
        return {
            "published": self._sequence,
            "clients": [{"peer": c.name, "sent": c.sent, "dropped": c.dropped} for c in clients],
        }

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    # -- internals ---------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            listener = self._listener
            if listener is None:
                return
            try:
                conn, addr = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if conn.family == socket.AF_INET:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_B)
            name = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else (addr or "unix")
            client = _Client(conn, name, self.send_timeout_s, self._remove)
            with self._lock:
                self._clients.append(client)
            client.start()

    def _remove(self, client: _Client) -> None:
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)
