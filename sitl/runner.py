"""Real-time SITL loop: vehicle physics + autopilot, MAVLink server, camera server, ground-truth log.

``SitlRunner(options).run(stop_event)`` advances the simulated clock at ``speed`` times the wall
clock, in control steps of the vehicle (4 ms), services MAVLink after every step, renders camera
frames at the scenario's camera rate (from the true camera pose at the capture time, stamped with
it) and publishes each once its latency has passed (``camera_errors.latency``; at once without),
and writes ground truth. With ``camera_errors.attitude`` the vehicle's autopilot flies on, and
MAVLink reports, an attitude estimate with a slowly varying error (``SimVehicle.q_wb_est``). It returns when the
duration is reached or ``stop_event`` is set; ``close()`` releases every socket and file.

Ground-truth log: JSON Lines, one object per sample (``log_rate_hz``), world ENU / body FLU:
``{"t_s", "pos_w_m", "q_wb", "vel_w_m_s", "omega_b_rad_s", "gimbal_rad", "cam_pos_w_m", "R_w_c",
"object_pos_w_m", "mode", "armed", "landed_state"}``; the first line is a header
``{"header": {...}}`` naming the scenario, airframe, gimbal axes and seed (and ``"mavlink_signing": true``
when MAVLink 2 signing is on, ``options.signing_key``; never the key). ``object_pos_w_m`` is null without a
scenario.

Faults (``sitl.faults``: the scenario's ``faults`` then ``options.faults``; none by default) are applied
on the simulated clock, checked after every control step: a fault starts at the first step with
t >= t_s and ends at the first with t >= t_s + duration_s. With faults, the header lists them
(``"faults"``), every sample carries ``"faults_active"`` (the kinds in effect), and each start and end is
a line ``{"fault": {"event": "start" | "end", "t_s", "kind", "scheduled_t_s", "duration_s", "params"}}``
(``t_s`` when it took effect; ``gcs_mode_switch`` adds ``"mode"`` and ``"result"``, the autopilot's
answer). A fault still running when the run stops has no end line. What each kind does is in
``docs/sitl.md``; in short: link faults and ``imu_dropout`` / ``telemetry_nan`` through
``MavlinkServer.set_faults``, ``autopilot_reboot`` through ``Autopilot.reboot`` and
``MavlinkServer.reboot_begin`` / ``reboot_end``, ``gcs_mode_switch`` through ``Autopilot.set_mode``,
camera faults at delivery (a stalled frame is lost, a corrupted one goes through
``CameraServer.publish(corrupt=...)``), ``object_occluded`` at capture (the object is left out of the
render), ``object_leaves`` as ``sitl.objects.Dash`` excursions of the scenario's robot (rendered and in
the ground truth).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import select
import threading
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from sitl.airframe import load_airframe
from sitl.faults import CAMERA_KINDS, LINK_KINDS, OBJECT_KINDS, Fault, FaultError, FaultSchedule, corrupt_mode
from sitl.mavlink_server import MavlinkFaults, MavlinkServer
from sitl.objects import Dash, with_dashes
from sitl.vehicle import SimVehicle

log = logging.getLogger(__name__)

DEFAULT_ENDPOINTS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")
MAX_LAG_S = 0.25  # s of simulated time behind the wall clock before the loop slips instead of catching up


class RunStatus(Enum):
    DURATION = "duration reached"
    STOPPED = "stopped"


@dataclass
class RunnerOptions:
    """Everything the runner needs; defaults are PX4 SITL's ports and real time."""

    scenario: str | None = "ellipse"  # bundled name or file path; None = no world, object or camera
    airframe: str | None = None  # airframe YAML path or bundled name (sitl/airframes/<name>.yaml); None = default
    endpoints: tuple[str, ...] = DEFAULT_ENDPOINTS
    speed: float = 1.0  # simulated seconds per wall-clock second
    duration_s: float | None = None  # None = the scenario's duration (or until stopped without a scenario)
    log_path: Path | None = None
    log_rate_hz: float = 50.0
    seed: int | None = None  # None = the scenario's seed (0 without one)
    camera: bool = True
    camera_port: int = 5600
    camera_unix_path: str | None = None
    sysid: int = 1
    faults: tuple[Fault, ...] = ()  # timed faults (sitl.faults) added to the scenario's
    signing_key: bytes | None = dataclasses.field(default=None, repr=False)  # MAVLink 2 signing (32 bytes); None = off


class SitlRunner:
    def __init__(self, options: RunnerOptions) -> None:
        if not options.speed > 0:
            raise ValueError(f"speed must be > 0, got {options.speed}")
        self.opt = options
        self.scenario = None
        if options.scenario is not None:
            from sitl.scenario import load_scenario

            self.scenario = load_scenario(options.scenario)
        self.airframe = load_airframe(options.airframe)
        seed = options.seed if options.seed is not None else (self.scenario.seed if self.scenario else 0)
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        start, yaw = (0.0, 0.0, 0.0), 0.0
        if self.scenario is not None:
            start, yaw = self.scenario.vehicle_position_w_m, self.scenario.vehicle_yaw_rad
        in_air = start[2] > self.airframe.ground_clearance_m + 0.05
        att_err = self.scenario.attitude_error(np.random.default_rng([self.seed, 3])) if self.scenario else None
        self.vehicle = SimVehicle(self.airframe, rng=rng, start_pos_w_m=start, start_yaw_rad=yaw, in_air=in_air,
                                  attitude_error=att_err)  # fmt: skip
        self.duration_s = options.duration_s
        if self.duration_s is None and self.scenario is not None:
            self.duration_s = self.scenario.duration_s
        self.faults = self._fault_schedule(options)
        self.camera = self.camera_server = None
        self.mavlink: MavlinkServer | None = None
        self._log = None
        try:
            self.mavlink = MavlinkServer(self.vehicle, options.endpoints, sysid=options.sysid,
                                         signing_key=options.signing_key)  # fmt: skip
            if self.scenario is not None and options.camera:
                from sitl.camera_server import CameraServer

                self.camera = self.scenario.make_camera(np.random.default_rng(self.seed + 1))
                spec = self.camera.spec
                self.camera_server = CameraServer(
                    spec.fx_px, spec.fy_px, spec.cx_px, spec.cy_px,
                    port=options.camera_port, unix_path=options.camera_unix_path,
                ).start()  # fmt: skip
            if options.log_path is not None:
                Path(options.log_path).parent.mkdir(parents=True, exist_ok=True)
                self._log = open(options.log_path, "w")  # noqa: SIM115 - closed in close()
                self._write_header()
        except Exception:
            self.close()
            raise
        self.overruns = 0
        self.slipped_s = 0.0  # simulated s the clock slipped (MAX_LAG_S): wall time the simulation never ran
        self.frames = 0
        self.frames_lost = 0  # frames a camera_stall fault swallowed
        self._fault_state = [0] * len(self.faults.faults)  # per fault: 0 pending, 1 running, 2 ended
        self._fault_restore: dict[int, str] = {}  # gcs_mode_switch with restore: the mode to set back
        self._fault_frames: dict[int, int] = {}  # camera_corrupt: frames corrupted so far, per fault
        self._camera_stalled = False
        self._camera_corrupt: tuple[int, Fault] | None = None
        self._object_hidden = False
        self._camera_objects = list(self.camera._boxes) if self.camera is not None else []

    # ------------------------------------------------------------------ faults
    def _fault_schedule(self, options: RunnerOptions) -> FaultSchedule:
        """The run's faults (scenario's, then the options'), checked against what this run has; ``object_leaves``
        faults become Dash excursions of the scenario's robot (heading defaulting to the path's at t_s)."""
        faults = list(self.scenario.faults if self.scenario is not None else ()) + list(options.faults)
        schedule = FaultSchedule(faults)
        n_ep = len(options.endpoints)
        resolved = []
        for f in schedule:
            what = f"fault {f.kind}@{f.t_s:g}"
            if f.kind in OBJECT_KINDS and self.scenario is None:
                raise FaultError(f"{what} needs an object (a scenario, not 'none')")
            if f.kind in CAMERA_KINDS and (self.scenario is None or not options.camera):
                raise FaultError(f"{what} needs the camera (a scenario and no --no-camera)")
            if f.kind in LINK_KINDS and f.params["endpoint"] is not None and f.params["endpoint"] >= n_ep:
                raise FaultError(f"{what}: endpoint {f.params['endpoint']} does not exist (0..{n_ep - 1})")
            if f.kind == "object_leaves" and f.params["heading_rad"] is None:
                f = Fault(f.kind, f.t_s, f.duration_s, {**f.params, "heading_rad": self.scenario.robot.yaw_rad(f.t_s)})
            resolved.append(f)
        schedule = FaultSchedule(resolved)
        dashes = [Dash(f.t_s, f.end_s, f.params["heading_rad"], f.params["distance_m"], f.params["speed_m_s"])
                  for f in schedule.of_kind("object_leaves")]  # fmt: skip
        if dashes:
            self.scenario = dataclasses.replace(self.scenario, robot=with_dashes(self.scenario.robot, dashes))
        return schedule

    def _fault_event(self, event: str, f: Fault, **extra) -> None:
        rec = {"event": event, "t_s": round(self.vehicle.t_s, 6), "kind": f.kind, "scheduled_t_s": f.t_s,
               "duration_s": f.duration_s, "params": f.describe()["params"], **extra}  # fmt: skip
        log.info("fault %s %s at t = %.3f s%s", f.kind, event, self.vehicle.t_s, f" {extra}" if extra else "")
        if self._log is not None:
            self._log.write(json.dumps({"fault": rec}) + "\n")

    def _apply_faults(self) -> None:
        """Start and end the faults due by now (simulated clock), then put the running ones in effect."""
        if not self.faults:
            return
        t, ap = self.vehicle.t_s, self.vehicle.autopilot
        for i, f in enumerate(self.faults.faults):
            if self._fault_state[i] == 0 and t + 1e-9 >= f.t_s:
                self._fault_state[i] = 1
                extra = {}
                if f.kind == "autopilot_reboot":
                    ap.reboot()
                    self.mavlink.reboot_begin()
                elif f.kind == "gcs_mode_switch":
                    before = ap.mode
                    result = ap.set_mode(f.params["mode"])
                    extra = {"mode": f.params["mode"], "result": result.name}
                    if f.params["restore"]:
                        self._fault_restore[i] = before
                self._fault_event("start", f, **extra)
            if self._fault_state[i] == 1 and t + 1e-9 >= f.end_s:
                self._fault_state[i] = 2
                extra = {}
                if f.kind == "autopilot_reboot":
                    self.mavlink.reboot_end()
                elif f.kind == "gcs_mode_switch" and i in self._fault_restore:
                    mode = self._fault_restore.pop(i)
                    extra = {"mode": mode, "result": ap.set_mode(mode).name}
                self._fault_event("end", f, **extra)
        running = [(i, f) for i, f in enumerate(self.faults.faults) if self._fault_state[i] == 1]
        self._set_mavlink_faults([f for _, f in running])
        kinds = {f.kind for _, f in running}
        self._camera_stalled = "camera_stall" in kinds
        self._camera_corrupt = next(((i, f) for i, f in running if f.kind == "camera_corrupt"), None)
        self._object_hidden = "object_occluded" in kinds

    def _set_mavlink_faults(self, running: list[Fault]) -> None:
        all_eps = frozenset(range(len(self.mavlink.endpoints)))

        def eps(f: Fault) -> frozenset[int]:
            return all_eps if f.params["endpoint"] is None else frozenset([f.params["endpoint"]])

        rx, tx, suppressed, corrupt, values = set(), set(), set(), set(), "mixed"
        for f in running:
            if f.kind == "link_drop":
                rx |= eps(f)
                tx |= eps(f)
            elif f.kind == "telemetry_loss":
                tx |= eps(f)
            elif f.kind == "imu_dropout":
                suppressed.add("HIGHRES_IMU")
            elif f.kind == "telemetry_nan":
                corrupt |= set(f.params["messages"])
                values = f.params["values"]
        state = MavlinkFaults(frozenset(rx), frozenset(tx), frozenset(suppressed), frozenset(corrupt), values)
        if state != self.mavlink.faults:
            self.mavlink.set_faults(state)

    def _publish(self, frame) -> None:
        """Serve one delivered camera frame, unless a camera fault swallows or corrupts it."""
        if self._camera_stalled:
            self.frames_lost += 1
            return
        if self._camera_corrupt is None:
            self.camera_server.publish(frame.t_capture_s, frame.rgb, frame.depth_mm)
        else:
            i, f = self._camera_corrupt
            n = self._fault_frames.get(i, 0)
            self._fault_frames[i] = n + 1
            rng = np.random.default_rng([self.seed, 11, i, n])  # the n-th corrupted frame's bytes, reproducible
            self.camera_server.publish(frame.t_capture_s, frame.rgb, frame.depth_mm,
                                       corrupt=corrupt_mode(n, f.params["mode"]), rng=rng)  # fmt: skip
        self.frames += 1

    # ------------------------------------------------------------------ log
    def _write_header(self) -> None:
        af = self.airframe
        header = {
            "scenario": self.scenario.name if self.scenario else None,
            "airframe": af.name,
            "gimbal_axes": list(af.gimbal.axes),
            "seed": self.seed,
            "frames": "world ENU, body FLU, camera C (optical axis +x); q = (w, x, y, z)",
        }
        if self.opt.signing_key is not None:
            header["mavlink_signing"] = True  # (never the key)
        if self.faults:
            header["faults"] = [f.describe() for f in self.faults]
        self._log.write(json.dumps({"header": header}) + "\n")

    def ground_truth(self) -> dict:
        """One ground-truth sample now (world ENU / body FLU)."""
        v = self.vehicle
        t = v.t_s
        obj = self.scenario.robot.position_w_m(t).tolist() if self.scenario is not None else None
        row = {
            "t_s": round(t, 6),
            "slipped_s": round(self.slipped_s, 4),
            "pos_w_m": v.pos_w_m.tolist(),
            "q_wb": v.q_wb.tolist(),
            "vel_w_m_s": v.vel_w_m_s.tolist(),
            "omega_b_rad_s": v.omega_b_rad_s.tolist(),
            "gimbal_rad": v.gimbal_angles_rad.tolist(),
            "cam_pos_w_m": v.cam_pos_w_m.tolist(),
            "R_w_c": v.R_w_c.tolist(),
            "object_pos_w_m": obj,
            "mode": v.mode,
            "armed": v.armed,
            "landed_state": int(v.autopilot.landed_state),
            "attitude_error_w_rad": v.attitude_error_w_rad.tolist(),
        }
        if self.faults:
            row["faults_active"] = [f.kind for i, f in enumerate(self.faults.faults) if self._fault_state[i] == 1]
        return row

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event | None = None) -> RunStatus:
        """Run until the duration is reached or ``stop`` is set."""
        stop = stop if stop is not None else threading.Event()
        v, mav = self.vehicle, self.mavlink
        speed = self.opt.speed
        step_s = v.control_dt_s
        frame_dt = 1.0 / self.camera.spec.rate_hz if self.camera is not None else None
        log_dt = 1.0 / self.opt.log_rate_hz if self._log is not None and self.opt.log_rate_hz > 0 else None
        next_frame = v.t_s
        next_log = v.t_s
        sim0, wall0 = v.t_s, time.monotonic()
        socks = mav.sockets()
        self._apply_faults()
        mav.service()
        while not stop.is_set():
            if self.duration_s is not None and v.t_s >= self.duration_s - 1e-9:
                return RunStatus.DURATION
            target = sim0 + (time.monotonic() - wall0) * speed
            if target - v.t_s > MAX_LAG_S:  # too slow to keep up: slip the clock instead of spiralling
                self.overruns += 1
                self.slipped_s += target - v.t_s
                sim0, wall0 = v.t_s, time.monotonic()
                target = v.t_s
            while v.t_s + step_s <= target + 1e-9:
                v.step(step_s)
                self._apply_faults()
                mav.service()
                if log_dt is not None and v.t_s + 1e-9 >= next_log:
                    self._log.write(json.dumps(self.ground_truth()) + "\n")
                    next_log += log_dt
                if frame_dt is not None:  # capture at the camera rate, serve each frame once its latency passed
                    if v.t_s + 1e-9 >= next_frame:
                        if self.faults:  # object_occluded: the object is left out of this render (the Camera
                            # has no visibility switch: its list of objects to draw is swapped)
                            self.camera._boxes = [] if self._object_hidden else self._camera_objects
                        self.camera.capture(v.cam_pos_w_m, v.R_w_c, v.t_s, v.omega_c_rad_s)
                        next_frame += frame_dt
                        if next_frame < v.t_s:
                            next_frame = v.t_s + frame_dt
                    for f in self.camera.delivered(v.t_s):
                        self._publish(f)
                if self.duration_s is not None and v.t_s >= self.duration_s - 1e-9:
                    break
            wake = (v.t_s + step_s - sim0) / speed + wall0
            timeout = max(0.0, wake - time.monotonic())
            if timeout > 0:
                r, _, _ = select.select(socks, [], [], min(timeout, 0.05))
                if r:
                    mav.service()
        return RunStatus.STOPPED

    def close(self) -> None:
        if self.mavlink is not None:
            self.mavlink.close()
            self.mavlink = None
        if self.camera_server is not None:
            self.camera_server.close()
            self.camera_server = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> SitlRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_in_thread(options: RunnerOptions) -> tuple[SitlRunner, threading.Thread, threading.Event]:
    """Build a runner and run it in a daemon thread (for tests and tools). Stop with ``event.set()``,
    then ``thread.join()`` and ``runner.close()``."""
    runner = SitlRunner(options)
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,), name="sitl-runner", daemon=True)
    th.start()
    return runner, th, stop


def ground_truth_samples(path: str | Path):
    """The samples of a ground-truth log written by ``--log``, in order: not the header, not the fault
    start / end lines, not a line cut by a stop."""
    with open(path) as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if "header" not in r and "t_s" in r:
                yield r
