"""The perception stage in its own process: it reads the camera itself and perceives each frame beside the
control cycle, on the other core, without sharing the control process's interpreter lock.

Measured here (2 cores, the machine loaded by other work, load average ~2): with perception in a thread
of the control process the control cycle took median 5.6 ms, p99 10.4 ms (perception 13.0 ms median);
with perception in a process, 4.5 ms, p99 8.1 ms (perception 8.5 ms); 4.4 ms, p99 5.8 ms without
perception (docs/results/realtime.md).

The parent shares the vehicle state (position, attitude, gimbal angles, velocity, rates; world ENU, body FLU)
in a shared ring of the recent states stamped on the frames' clock (:class:`StateRing`), from which the child
takes the state at each frame's own time, and with ``runtime.vision_estimator: vio`` the autopilot's IMU readings in a
shared ring (:class:`ImuRing`, on the frames' clock; the parent never blocks on it). The child (``_main``)
builds a :class:`~.perception_stage.PerceptionStage` from the configuration, opens the camera URL, and for
each frame (with the IMU readings up to its time) sends ``("snapshot", PerceptionSnapshot)`` through a pipe,
or ``("stalled" | "corrupt" | "closed", text)``; with a frame stride k > 1 (overload) it perceives every
k-th frame only and says ``("shed", "")`` for the others. Snapshots carry the frame's own clock; the parent
maps them to its own (:meth:`ControlLoop.camera`).
"""

from __future__ import annotations

import gc
import math
import multiprocessing as mp
import time

import numpy as np

from ..geometry import quat_turned_by_body_rate
from ..mavlink.convert import ImuReading

STATE_WAIT_S = 0.05  # s the child waits for a first vehicle state before dropping a frame
IMU_RING = 1024  # IMU readings (4 s at 250 Hz) the child may fall behind before the oldest are lost
IMU_PENDING_MAX = 2 * IMU_RING  # readings kept for frames to come (a stalled camera): the oldest go first
STATE_RING = 512  # vehicle states kept for the frames to come: 5 s of control ticks at 100 Hz
FRAME_STATE_MAX_DT_S = 0.1  # s: the state's attitude and gimbal are carried to its frame's time over at most this
# s the child waits for the IMU readings up to a frame's time before it gives the frame to the VIO, which would
# otherwise hold the last reading over the rest (the readings come through the parent's event loop, the frames
# straight from the camera: a held gyro over 0.12 s at a manoeuvre's start put a daemon VIO 0.1 rad off in tilt,
# its position 2.7 m off after 1.6 s of coasting)
IMU_WAIT_S = 0.1
IMU_STREAMING_S = 1.0  # s: the child waits only while it has had a reading this close to the frame


def stale_frame(frame_t_s: float, state_t_s: float | None) -> bool:
    """Whether a frame is more than FRAME_STATE_MAX_DT_S (s) from the newest vehicle state (counted
    ``frames_stale``): a perception process that far behind its camera gives the object filter, which takes a
    measurement as current, one too late (and a frame that far ahead of the state has no known pose). It is not
    perceived, so that such a process skips to the fresh frames; with the VIO, which must track every frame
    (skipping them left a CI run's VIO lost to vision in 369 of 567 cycles), it is tracked (with the state at its
    time, :meth:`StateRing.at`) but gives no object measurement and no map points. In a starved CI flight the
    frames were 100-455 ms old when fused and took 20-70 ms each to perceive (9 ms on a quiet machine). Unknown
    state time (None): not stale."""
    return state_t_s is not None and abs(float(frame_t_s) - float(state_t_s)) > FRAME_STATE_MAX_DT_S


def attitude_at_frame(q_wb, gimbal_rad, omega_b_rad_s, gimbal_rate_rad_s, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The attitude q_wb and gimbal angles (rad) carried by ``dt_s`` (s, frame time - state time, either sign,
    clipped to +-FRAME_STATE_MAX_DT_S; 0 when not finite) at the body rates (FLU, rad/s) and gimbal rates: the
    camera's rotation at the frame, which the state, stamped at another time, is not while the gimbal sweeps
    (up to 2 rad/s: 0.06 rad in 30 ms, beyond the VIO's gate). The position is carried in the perception stage
    (by the velocity, for the object measurement, the map and the VO's start; the VIO starts at the state's time)."""
    dt = float(np.clip(dt_s, -FRAME_STATE_MAX_DT_S, FRAME_STATE_MAX_DT_S)) if math.isfinite(dt_s) else 0.0
    q = quat_turned_by_body_rate(np.asarray(q_wb, float), omega_b_rad_s, dt)
    return q, np.asarray(gimbal_rad, float) + np.asarray(gimbal_rate_rad_s, float) * dt


class ImuRing:
    """IMU readings from the parent to the perception process: a shared ring of ``size`` rows
    [t_s, gyro FLU (3), specific force FLU (3)] and the count of rows ever written. The writer never waits
    for the reader; a reader more than ``size`` rows behind loses the oldest (counted by :meth:`read`)."""

    WIDTH = 7

    def __init__(self, ctx, size: int = IMU_RING) -> None:
        self.size = int(size)
        self._rows = ctx.Array("d", self.size * self.WIDTH, lock=False)
        self._count = ctx.Value("q", 0)

    def push(self, reading: ImuReading) -> None:
        row = [float(reading.t_s), *map(float, reading.gyro_rad_s), *map(float, reading.accel_m_s2)]
        with self._count.get_lock():
            i = (self._count.value % self.size) * self.WIDTH
            self._rows[i:i + self.WIDTH] = row
            self._count.value += 1

    def read(self, since: int) -> tuple[list[ImuReading], int, int]:
        """The readings written after the first ``since``: (readings oldest first, the new count, readings lost)."""
        with self._count.get_lock():
            n = self._count.value
            first = max(since, n - self.size)
            rows = [self._rows[(k % self.size) * self.WIDTH:(k % self.size + 1) * self.WIDTH] for k in range(first, n)]
        out = [ImuReading(r[0], np.array(r[1:4]), np.array(r[4:7])) for r in rows]
        return out, n, first - since


class StateRing:
    """The vehicle states from the parent to the perception process: a shared ring of ``size`` rows [t_s (the
    frames' clock, NaN: unknown), pos (3), q_wb (4), gimbal angles (n_g), vel (3), body rates (3), gimbal
    rates (n_g)] and the count of rows ever written. The writer never waits for the reader.

    :meth:`at` gives the state at a frame's time: interpolated between the two states around it, so that a
    perception process behind its camera (frames 0.2-0.6 s old in a starved CI flight) perceives each frame with
    the camera's rotation at it. Extrapolated from the newest state, clipped at FRAME_STATE_MAX_DT_S, the gimbal
    (sweeping ~0.5 rad/s) was 0.1-0.2 rad off at those frames, which the VIO took for a body tilt: its velocity
    ran 0.35 m/s off, its gate refused every later frame, and it coasted 1.6 s into a 0.45 m error."""

    def __init__(self, ctx, n_g: int, size: int = STATE_RING) -> None:
        self.n_g, self.size = int(n_g), int(size)
        self.width = 1 + 3 + 4 + self.n_g + 3 + 3 + self.n_g
        self._rows = ctx.Array("d", self.size * self.width, lock=False)
        self._count = ctx.Value("q", 0)

    def push(self, row: np.ndarray) -> None:
        """One state row (the layout above); the caller checks that all but its time are finite."""
        with self._count.get_lock():
            i = (self._count.value % self.size) * self.width
            self._rows[i:i + self.width] = row.tolist()
            self._count.value += 1

    def _snapshot(self) -> np.ndarray:
        """The rows written so far, oldest first (n, width)."""
        with self._count.get_lock():
            n = self._count.value
            flat = np.frombuffer(self._rows, dtype=float).copy()
        rows = flat.reshape(self.size, self.width)
        if n <= self.size:
            return rows[:n]
        k = n % self.size
        return np.concatenate([rows[k:], rows[:k]])

    def newest_t(self) -> float | None:
        """The newest state's time (s, frames' clock; None before any state or when unknown)."""
        with self._count.get_lock():
            n = self._count.value
            t = self._rows[((n - 1) % self.size) * self.width] if n else math.nan
        return t if math.isfinite(t) else None

    def at(self, t_s: float) -> tuple[np.ndarray, float | None] | None:
        """(row, its time) of the state at ``t_s`` (s, frames' clock): the two states around it interpolated
        (time = ``t_s``), else the newest state (time: its own, None when unknown). None before any state."""
        rows = self._snapshot()
        if not len(rows):
            return None
        newest = rows[-1]
        t = rows[:, 0]
        if not (math.isfinite(t_s) and np.all(np.isfinite(t))) or not t[0] <= t_s <= t[-1]:
            return newest, float(newest[0]) if math.isfinite(newest[0]) else None
        order = np.argsort(t, kind="stable")
        rows, t = rows[order], t[order]
        j = int(np.searchsorted(t, t_s, side="right"))  # t[j-1] <= t_s < t[j] (or t_s == the last)
        a, b = rows[max(j - 1, 0)], rows[min(j, len(rows) - 1)]
        span = b[0] - a[0]
        w = 0.0 if span <= 0.0 else (t_s - a[0]) / span
        out = a + w * (b - a)
        qa, qb = a[4:8], b[4:8] * (1.0 if float(a[4:8] @ b[4:8]) >= 0.0 else -1.0)  # the shorter way round
        q = qa + w * (qb - qa)
        out[4:8] = q / np.linalg.norm(q)
        out[0] = t_s
        return out, float(t_s)


class PerceptionProcess:
    def __init__(self, config, camera_url: str, cpus: set[int] | None = None) -> None:
        """``cpus``: the CPUs the child pins itself to (None: where the OS puts it; :mod:`.cpu_scheduling`)."""
        ctx = mp.get_context("spawn")  # a fresh interpreter: no threads or sockets of the parent inherited
        self.n_g = config.gimbal.n_g
        self.states = StateRing(ctx, self.n_g)
        self.imu = ImuRing(ctx)
        self._recv, send = ctx.Pipe(duplex=False)
        self._stop = ctx.Event()
        self._stride = ctx.Value("i", 1)  # perceive every k-th frame (k > 1 while overloaded)
        self.proc = ctx.Process(target=_main, name="slot-perception", daemon=True,
                                args=(config, camera_url, self.states, send, self._stop, self._stride, self.imu, cpus))
        self._send_end = send

    def start(self) -> None:
        self.proc.start()
        self._send_end.close()  # the child holds it; a dead child then shows as EOF here

    def fileno(self) -> int:
        return self._recv.fileno()

    def set_state(self, pos_w_m, q_wb, gimbal_rad, vel_w_m_s=(0.0, 0.0, 0.0), t_s: float = math.nan,
                  omega_b_rad_s=(0.0, 0.0, 0.0), gimbal_rate_rad_s=None) -> None:  # fmt: skip
        """A vehicle state (ignored unless finite) at ``t_s`` on the frames' clock (NaN when unknown), with its rates
        (body FLU, gimbal joints), into the ring the child takes each frame's state from (:meth:`StateRing.at`;
        beyond the newest state, it carries the attitude to the frame's time: :func:`attitude_at_frame`)."""
        rates = np.zeros(self.n_g) if gimbal_rate_rad_s is None else gimbal_rate_rad_s
        v = np.concatenate([[t_s], pos_w_m, q_wb, gimbal_rad, vel_w_m_s, omega_b_rad_s, rates]).astype(float)
        if v.shape[0] != self.states.width or not np.all(np.isfinite(v[1:])):
            return
        self.states.push(v)

    def set_frame_stride(self, k: int) -> None:
        """Perceive every ``k``-th frame from now on (1: all of them)."""
        self._stride.value = max(1, int(k))

    def poll(self) -> bool:
        return self._recv.poll()

    def recv(self):
        """The next message (``EOFError`` when the child is gone)."""
        return self._recv.recv()

    def close(self) -> None:
        self._stop.set()
        self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2.0)
        self._recv.close()


def _main(config, camera_url: str, states: StateRing, send, stop, stride, imu: ImuRing,
          cpus: set[int] | None = None) -> None:  # fmt: skip
    """The child: camera -> perception stage -> snapshots to the parent, until ``stop`` or the parent is gone."""
    from .cpu_scheduling import pin

    pin(cpus)  # before any thread of OpenCV's starts: they inherit it
    from ..perception.frames import FrameCorrupt, FrameSourceClosed, FrameStalled, Intrinsics
    from ..perception.sources import open_frame_source
    from .perception_stage import PerceptionStage

    n_g = config.gimbal.n_g
    stage = PerceptionStage(config)
    source = open_frame_source(camera_url, Intrinsics.from_config(config.camera),
                               timeout_s=config.perception.frame_timeout_s)  # fmt: skip
    gc.collect()
    gc.freeze()  # the stage and the source, built once, out of the garbage collector's way (as the daemon's)
    n_read = imu_seen = imu_lost = 0
    pending: list[ImuReading] = []  # IMU readings for the frames to come
    imu_newest_t = -math.inf  # the newest IMU reading's time (frames' clock)
    try:
        while not stop.is_set():
            try:
                frame = source.read(config.perception.frame_timeout_s)
            except FrameStalled as exc:
                send.send(("stalled", str(exc)))
                continue
            except FrameCorrupt as exc:
                send.send(("corrupt", str(exc)))
                continue
            except FrameSourceClosed as exc:
                send.send(("closed", str(exc)))
                stop.wait(1.0)
                continue
            n_read += 1
            if n_read % stride.value:
                send.send(("shed", ""))
                continue
            got = states.at(frame.t_s)
            t_wait = time.monotonic() + STATE_WAIT_S
            while got is None and time.monotonic() < t_wait and not stop.is_set():
                time.sleep(0.005)
                got = states.at(frame.t_s)
            if got is None or not math.isfinite(frame.t_s):
                send.send(("no_state", ""))
                continue
            s, state_t = got
            newest_t = states.newest_t()  # how far perception is behind the vehicle
            # an object measurement from a frame this far behind the newest state is late for the filter
            stale = stale_frame(frame.t_s, newest_t)
            if stale and stage.vio is None:  # not perceived: skip to the fresh frames (the VIO tracks every one)
                send.send(("stale", f"{frame.t_s - newest_t:+.3f} s"))
                continue
            new, imu_seen, lost = imu.read(imu_seen)
            pending += new
            t_wait = time.monotonic() + IMU_WAIT_S
            waited = False
            if pending:
                imu_newest_t = pending[-1].t_s
            streaming = frame.t_s - imu_newest_t <= IMU_STREAMING_S  # no wait for an IMU that is not there
            while (stage.vio is not None and streaming and (not pending or pending[-1].t_s < frame.t_s)
                   and time.monotonic() < t_wait and not stop.is_set()):  # fmt: skip
                time.sleep(0.002)
                new, imu_seen, more_lost = imu.read(imu_seen)
                pending += new
                lost += more_lost
                waited = True
            if pending:
                imu_newest_t = pending[-1].t_s
            imu_lost += lost + max(0, len(pending) - IMU_PENDING_MAX)
            pending = pending[-IMU_PENDING_MAX:]
            k = next((i for i, r in enumerate(pending) if r.t_s > frame.t_s), len(pending))
            upto, pending = pending[:k], pending[k:]
            started = stage.vio is not None and stage.vio.initialized
            q, gimbal = attitude_at_frame(s[4:8], s[8:8 + n_g], s[11 + n_g:14 + n_g], s[14 + n_g:14 + 2 * n_g],
                                          frame.t_s - (math.nan if state_t is None else state_t))  # fmt: skip
            snap = stage.process(frame, s[1:4], q, gimbal, imu=upto, vel_w_m_s=s[8 + n_g:11 + n_g],
                                 state_t_s=state_t, pose_known=not stale)  # fmt: skip
            if stage.vio is not None and not started and stage.vio.initialized and state_t is not None:
                pending = [r for r in pending if r.t_s > state_t]  # before the VIO's start
            if stage.vio is not None:
                # imu_gap_ms: the frame's time after its newest IMU reading, which the VIO holds over that time
                snap.info.update(imu_samples=len(upto), imu_lost=imu_lost, imu_waited=waited,
                                 imu_gap_ms=round((frame.t_s - upto[-1].t_s) * 1e3, 2) if upto else None)  # fmt: skip
            send.send(("snapshot", snap))
    except (BrokenPipeError, EOFError, KeyboardInterrupt):
        pass  # the parent is gone or stopping
    finally:
        source.close()
