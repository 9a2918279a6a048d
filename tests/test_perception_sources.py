"""Frame sources: SITL camera socket client (against the real server), folder record / replay, OpenCV device."""

from __future__ import annotations

import socket
import struct
import threading
import time
import zlib

import numpy as np
import pytest

from slot_companion.perception.frames import (
    Frame,
    FrameCorrupt,
    FrameSourceClosed,
    FrameStalled,
    Intrinsics,
)
from slot_companion.perception.sources import (
    FolderFrameSource,
    FrameRecorder,
    OpenCVFrameSource,
    SitlCameraSource,
    open_frame_source,
)

INTR = Intrinsics(457.0, 457.0, 319.5, 239.5, 640, 480)


def _image(rng: np.random.Generator, h: int = 480, w: int = 640):
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(0, 9000, (h, w), dtype=np.uint16)
    return rgb, depth


def _wait_clients(server, n: int = 1, timeout_s: float = 2.0) -> None:
    t_end = time.monotonic() + timeout_s
    while server.n_clients < n and time.monotonic() < t_end:
        time.sleep(0.005)
    assert server.n_clients >= n


def test_socket_client_receives_frames_with_intrinsics_and_detects_a_stall():
    from sitl.camera_server import CameraServer

    rng = np.random.default_rng(0)
    rgb, depth = _image(rng)
    with CameraServer(457.0, 458.0, 319.5, 239.5, port=0) as server:
        src = SitlCameraSource(port=server.port, timeout_s=0.5)
        with pytest.raises(FrameStalled):  # connected, nothing published yet
            src.read(timeout_s=0.1)
        _wait_clients(server)
        for k in range(3):
            server.publish(1.5 + k / 30, rgb, depth if k != 1 else None)
            f = src.read()
            assert f.t_s == pytest.approx(1.5 + k / 30, abs=1e-9)
            assert f.intrinsics == Intrinsics(457.0, 458.0, 319.5, 239.5, 640, 480)
            assert np.array_equal(f.rgb, rgb)
            assert (f.depth_mm is None) if k == 1 else np.array_equal(f.depth_mm, depth)
        t0 = time.monotonic()
        with pytest.raises(FrameStalled):
            src.read(timeout_s=0.2)
        assert 0.15 < time.monotonic() - t0 < 1.0
        server.publish(2.0, rgb, depth)  # the source recovers after a stall
        assert src.read().t_s == pytest.approx(2.0)
        src.close()
        with pytest.raises(FrameSourceClosed):
            src.read()


def test_socket_client_reports_a_closed_server_and_reconnects():
    from sitl.camera_server import CameraServer

    rgb, depth = _image(np.random.default_rng(1), 48, 64)
    server = CameraServer(50.0, 50.0, 31.5, 23.5, port=0).start()
    port = server.port
    src = SitlCameraSource(port=port, timeout_s=1.0)
    with pytest.raises(FrameStalled):
        src.read(timeout_s=0.05)
    server.close()
    with pytest.raises(FrameSourceClosed):
        src.read()
    with pytest.raises(FrameSourceClosed, match="not reachable"):
        src.read()  # reconnect attempt: nobody listening
    with CameraServer(50.0, 50.0, 31.5, 23.5, port=port) as server2:
        with pytest.raises(FrameStalled):
            src.read(timeout_s=0.05)  # reconnected
        _wait_clients(server2)
        server2.publish(3.0, rgb, depth)
        assert src.read().t_s == pytest.approx(3.0)
        assert src.reconnects == 1


def _serve_bytes(payloads: list[bytes]) -> tuple[socket.socket, threading.Thread]:
    """A one-shot TCP server that sends the given byte strings to its first client, then keeps it open."""
    lst = socket.create_server(("127.0.0.1", 0))
    done = threading.Event()

    def run():
        conn, _ = lst.accept()
        for p in payloads:
            conn.sendall(p)
        done.wait(2.0)
        conn.close()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return lst, th


def _wire(rgb: np.ndarray, depth: np.ndarray | None, seq: int = 0, t_s: float = 0.0, crc_delta: int = 0) -> bytes:
    """A frame encoded from docs/camera-protocol.md (not from the server's code)."""
    h, w = rgb.shape[:2]
    rb = rgb.tobytes()
    db = b"" if depth is None else depth.astype("<u2").tobytes()
    crc = (zlib.crc32(rb + db) + crc_delta) & 0xFFFFFFFF
    head = struct.pack("<4sHHQqHHI4ffIII", b"SLCF", 1, 64, seq, round(t_s * 1e9), w, h, int(depth is not None),
                       50.0, 50.0, 31.5, 23.5, 0.001, len(rb), len(db), crc)  # fmt: skip
    return head + rb + db


def test_socket_client_detects_corrupt_crc_and_bad_header():
    rgb, depth = _image(np.random.default_rng(2), 48, 64)
    lst, th = _serve_bytes([_wire(rgb, depth, 0, 0.0), _wire(rgb, depth, 1, 0.1, crc_delta=1)])
    src = SitlCameraSource(port=lst.getsockname()[1], timeout_s=1.0, reconnect=False)
    assert src.read().t_s == 0.0
    with pytest.raises(FrameCorrupt, match="CRC"):
        src.read()
    with pytest.raises(FrameSourceClosed):  # a corrupt stream is dropped; no reconnect here
        src.read()
    lst.close()

    bad = bytearray(_wire(rgb, depth))
    bad[0:4] = b"XXXX"
    lst, th = _serve_bytes([bytes(bad)])
    src = SitlCameraSource(port=lst.getsockname()[1], timeout_s=1.0, reconnect=False)
    with pytest.raises(FrameCorrupt, match="magic"):
        src.read()
    lst.close()

    lying = bytearray(_wire(rgb, depth))
    struct.pack_into("<I", lying, 52, 123)  # rgb_len inconsistent with the size
    lst, th = _serve_bytes([bytes(lying)])
    src = SitlCameraSource(port=lst.getsockname()[1], timeout_s=1.0, reconnect=False)
    with pytest.raises(FrameCorrupt, match="inconsistent"):
        src.read()
    lst.close()


def test_socket_client_counts_dropped_frames_and_converts_depth_units():
    rgb, depth = _image(np.random.default_rng(3), 48, 64)
    wire = bytearray(_wire(rgb, depth, 5, 1.0))
    struct.pack_into("<f", wire, 48, 0.002)  # 2 mm per count
    lst, th = _serve_bytes([_wire(rgb, depth, 2, 0.9), bytes(wire)])
    src = SitlCameraSource(port=lst.getsockname()[1], timeout_s=1.0)
    src.read()
    f = src.read()
    assert src.dropped == 2
    assert np.array_equal(f.depth_mm, np.clip(depth.astype(np.int64) * 2, 0, 65535).astype(np.uint16))
    src.close()
    lst.close()


def test_folder_record_replay_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    frames = []
    for k in range(4):
        rgb, depth = _image(rng, 48, 64)
        frames.append(Frame(0.1 * k + 1e-7, Intrinsics(50.0, 51.0, 31.5, 23.5, 64, 48), rgb, depth if k != 2 else None))
    with FrameRecorder(tmp_path / "rec") as rec:
        for f in frames:
            rec.write(f)
        with pytest.raises(ValueError, match="increase"):
            rec.write(frames[0])
    with pytest.raises(FileExistsError):
        FrameRecorder(tmp_path / "rec")
    src = FolderFrameSource(tmp_path / "rec")
    assert len(src) == 4
    out = list(src)  # iteration ends at the end of the recording
    assert len(out) == 4
    for a, b in zip(frames, out):
        assert a.t_s == b.t_s and a.intrinsics == b.intrinsics
        assert np.array_equal(a.rgb, b.rgb)
        assert (b.depth_mm is None) if a.depth_mm is None else np.array_equal(a.depth_mm, b.depth_mm)
    with pytest.raises(FrameSourceClosed, match="end of recording"):
        src.read()
    # a damaged recording: the bad frame is reported and skipped, the rest replays
    (tmp_path / "rec" / "rgb" / "000001.png").write_bytes(b"not a png")
    src = FolderFrameSource(f"{tmp_path / 'rec'}")
    src.read()
    with pytest.raises(FrameCorrupt, match="000001"):
        src.read()
    assert src.read().t_s == pytest.approx(0.2 + 1e-7)
    with pytest.raises(FrameSourceClosed, match="not a readable recording"):
        FolderFrameSource(tmp_path / "nothing-here")


def test_device_source_on_a_missing_device_is_a_clear_error():
    src = OpenCVFrameSource(97, INTR)
    with pytest.raises(FrameSourceClosed, match="cannot open camera device 97"):
        src.read()
    with pytest.raises(ValueError, match="no such video file"):
        open_frame_source("/nonexistent/video.mp4", INTR)
    with pytest.raises(ValueError, match="unknown scheme 'bogus'"):
        open_frame_source("bogus://x", INTR)
    bad = open_frame_source(__file__, INTR)  # exists, but is not a video: the first read says so
    with pytest.raises(FrameSourceClosed, match="cannot open video source"):
        bad.read()


def test_factory():
    assert isinstance(open_frame_source("sitl://127.0.0.1:5611", INTR), SitlCameraSource)
    assert open_frame_source("sitl+unix:///tmp/cam.sock", INTR).unix_path == "/tmp/cam.sock"
    assert isinstance(open_frame_source("device:0", INTR), OpenCVFrameSource)
    with pytest.raises(ValueError, match="HOST:PORT"):
        open_frame_source("sitl://nohost", INTR)


def test_frame_validates_its_arrays():
    rgb, depth = _image(np.random.default_rng(5), 48, 64)
    k = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    with pytest.raises(ValueError, match="rgb"):
        Frame(0.0, k, rgb[:, :, 0])
    with pytest.raises(ValueError, match="depth"):
        Frame(0.0, k, rgb, depth.astype(np.float32))
    with pytest.raises(ValueError, match="finite"):
        Frame(float("nan"), k, rgb)
    with pytest.raises(ValueError):
        Intrinsics(-1.0, 50.0, 31.5, 23.5, 64, 48)
    f = Frame(0.0, k, rgb, depth)
    d = f.depth_m()
    assert np.isnan(d[depth == 0]).all() and np.allclose(d[depth > 0], depth[depth > 0] * 1e-3)


def test_rendered_frame_through_the_socket_measures_like_the_direct_frame():
    import math

    from sitl.camera_server import CameraServer
    from sitl.scenario import load_scenario
    from slot_companion.config import load_config
    from slot_companion.geometry import rot_y
    from slot_companion.perception.object_detector import ObjectPerception

    cfg = load_config([])
    cam = load_scenario("textured").make_camera(np.random.default_rng(0))
    R = rot_y(math.atan2(1.3, 1.6))
    rgb, depth = cam.render(np.array([-1.6, 0.0, 1.4]), R, 0.0)
    with CameraServer(cfg.camera.fx_px, cfg.camera.fy_px, cfg.camera.cx_px, cfg.camera.cy_px, port=0) as server:
        src = open_frame_source(f"sitl://127.0.0.1:{server.port}", INTR, timeout_s=1.0)
        with pytest.raises(FrameStalled):
            src.read(timeout_s=0.05)
        _wait_clients(server)
        server.publish(0.5, rgb, depth)
        f = src.read()
        src.close()
    direct = ObjectPerception.from_config(cfg).measure(Frame(0.5, INTR, rgb, depth), R)
    via_socket = ObjectPerception.from_config(cfg).measure(f, R)
    assert f.intrinsics == INTR
    assert direct is not None and via_socket is not None
    assert np.array_equal(direct.z_c_m, via_socket.z_c_m)


def test_opencv_source_reads_a_video_file_as_rgb_without_depth(tmp_path):
    import cv2

    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    if not writer.isOpened():
        pytest.skip("no MJPG encoder in this OpenCV build")
    img = np.zeros((240, 320, 3), np.uint8)
    img[:, :, 2] = 200  # red in BGR
    for _ in range(3):
        writer.write(img)
    writer.release()
    clock = iter([10.0, 10.1, 10.2, 10.3, 10.4, 10.5, 10.6, 10.7]).__next__
    src = OpenCVFrameSource(path, INTR, clock=clock, max_failures=1)
    frames = []
    with pytest.raises(FrameSourceClosed, match="end of video"):
        for _ in range(10):
            frames.append(src.read())
    assert len(frames) == 3
    f = frames[0]
    assert f.depth_mm is None and f.rgb.shape == (240, 320, 3)
    assert f.rgb[..., 0].mean() > 150 and f.rgb[..., 2].mean() < 50  # RGB order, not BGR
    assert f.intrinsics.width_px == 320 and f.intrinsics.fx_px == pytest.approx(228.5)
    assert f.intrinsics.cx_px == pytest.approx(159.5)
    assert [fr.t_s for fr in frames] == [10.0, 10.1, 10.2]
    src.close()
