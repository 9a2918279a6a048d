"""Camera socket server (sitl/camera_server.py) against the protocol of docs/camera-protocol.md."""

from __future__ import annotations

import os
import socket
import struct
import tempfile
import time
import zlib

import numpy as np
import pytest

from sitl.camera_server import CameraServer, encode_frame

# Decoded here from the document, not imported from the server, so the test checks the spec.
HEADER = struct.Struct("<4sHHQqHHI4ffIII")


def _read_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return bytes(buf)


def _read_frame(sock: socket.socket):
    fields = HEADER.unpack(_read_exact(sock, 64))
    magic, version, header_len, seq, t_ns, w, h, flags, fx, fy, cx, cy, unit, rgb_len, depth_len, crc = fields
    assert (magic, version, header_len) == (b"SLCF", 1, 64)
    assert rgb_len == w * h * 3 and depth_len == (w * h * 2 if flags & 1 else 0)
    payload = _read_exact(sock, rgb_len + depth_len)
    assert zlib.crc32(payload) == crc
    rgb = np.frombuffer(payload[:rgb_len], np.uint8).reshape(h, w, 3)
    depth = np.frombuffer(payload[rgb_len:], "<u2").reshape(h, w) if depth_len else None
    return {"seq": seq, "t_ns": t_ns, "K": (fx, fy, cx, cy), "unit": unit, "rgb": rgb, "depth": depth}


def _frame(rng: np.random.Generator, w: int = 64, h: int = 48):
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(0, 9000, (h, w), dtype=np.uint16)
    return rgb, depth


def _wait_clients(server: CameraServer, n: int, timeout_s: float = 2.0) -> None:
    t_end = time.monotonic() + timeout_s
    while server.n_clients < n:
        assert time.monotonic() < t_end, "client not accepted"
        time.sleep(0.005)


def test_clients_receive_valid_frames_over_loopback():
    rng = np.random.default_rng(1)
    with CameraServer(457.0, 456.0, 319.5, 239.5, port=0) as server:
        assert server.port > 0
        clients = [socket.create_connection(("127.0.0.1", server.port), timeout=2.0) for _ in range(2)]
        _wait_clients(server, 2)
        rgb, depth = _frame(rng)
        assert server.publish(1.25, rgb, depth) == 0
        for c in clients:
            f = _read_frame(c)
            assert f["seq"] == 0 and f["t_ns"] == 1_250_000_000
            assert f["K"] == (457.0, 456.0, 319.5, 239.5)
            assert f["unit"] == pytest.approx(0.001)
            np.testing.assert_array_equal(f["rgb"], rgb)
            np.testing.assert_array_equal(f["depth"], depth)
        rgb2, _ = _frame(rng)
        assert server.publish(1.3, rgb2, None) == 1  # depth absent: flag clear, no depth bytes
        f = _read_frame(clients[0])
        assert f["seq"] == 1 and f["depth"] is None
        np.testing.assert_array_equal(f["rgb"], rgb2)
        for c in clients:
            c.close()


def test_unix_socket_transport():
    rng = np.random.default_rng(2)
    path = os.path.join(tempfile.mkdtemp(), "cam.sock")
    with CameraServer(400.0, 400.0, 31.5, 23.5, unix_path=path) as server:
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.settimeout(2.0)
        c.connect(path)
        _wait_clients(server, 1)
        rgb, depth = _frame(rng)
        server.publish(0.0, rgb, depth)
        np.testing.assert_array_equal(_read_frame(c)["depth"], depth)
        c.close()
    assert not os.path.exists(path)


def test_stalled_client_does_not_block_publish_and_drops_frames():
    rng = np.random.default_rng(3)
    rgb, depth = _frame(rng, 640, 480)
    with CameraServer(457.0, 457.0, 319.5, 239.5, port=0) as server:
        stalled = socket.create_connection(("127.0.0.1", server.port), timeout=2.0)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # and never read
        live = socket.create_connection(("127.0.0.1", server.port), timeout=2.0)
        _wait_clients(server, 2)
        t0 = time.perf_counter()
        for i in range(60):  # 60 x 1.5 MB: far beyond any socket buffer
            server.publish(i / 30.0, rgb, depth)
        assert time.perf_counter() - t0 < 2.0  # publish never waited for the stalled client
        stats = server.stats()
        assert stats["published"] == 60
        assert max(c["dropped"] for c in stats["clients"]) > 0
        # the live client still gets complete, valid frames, newest last
        seqs = []
        live.settimeout(2.0)
        while not seqs or seqs[-1] < 59:
            seqs.append(_read_frame(live)["seq"])
        assert seqs == sorted(seqs)
        stalled.close()
        live.close()


def test_closed_client_is_removed_and_free_port_binding():
    rng = np.random.default_rng(4)
    with CameraServer(457.0, 457.0, 319.5, 239.5, port=0) as a, CameraServer(457.0, 457.0, 319.5, 239.5, port=0) as b:
        assert a.port != b.port
        with pytest.raises(OSError):
            CameraServer(457.0, 457.0, 319.5, 239.5, port=a.port).start()  # taken
        c = socket.create_connection(("127.0.0.1", a.port), timeout=2.0)
        _wait_clients(a, 1)
        c.close()
        rgb, depth = _frame(rng)
        t_end = time.monotonic() + 3.0
        while a.n_clients and time.monotonic() < t_end:
            a.publish(0.0, rgb, depth)
            time.sleep(0.01)
        assert a.n_clients == 0


def test_malformed_frames_are_rejected():
    rgb = np.zeros((4, 4, 3), np.uint8)
    K = (1.0, 1.0, 1.5, 1.5)
    with pytest.raises(ValueError, match="rgb"):
        encode_frame(0, 0.0, rgb[..., 0], None, K)
    with pytest.raises(ValueError, match="depth"):
        encode_frame(0, 0.0, rgb, np.zeros((4, 4), np.float32), K)
    with pytest.raises(ValueError, match="finite"):
        encode_frame(0, float("nan"), rgb, None, K)
    with pytest.raises(ValueError, match="intrinsics"):
        CameraServer(float("nan"), 1.0, 0.0, 0.0)
    server = CameraServer(1.0, 1.0, 1.5, 1.5)  # no client connected: still validated
    with pytest.raises(ValueError, match="depth"):
        server.publish(0.0, rgb, np.zeros((3, 4), np.uint16))
    assert server.publish(0.0, rgb, np.zeros((4, 4), np.uint16)) == 0
