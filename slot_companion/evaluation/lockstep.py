"""Lockstep evaluation: the pipeline flies the in-process SITL on a simulated clock, and is scored.

:func:`run_lockstep` is a plain loop (no threads, no sleeping, no wall clock in the control path):

- ``sitl.vehicle.SimVehicle`` (rigid body + rotors at the airframe's physics rate, PX4-like
  autopilot and gimbal) starts armed and hovering (``in_air=True``) at the scenario's start
  position and heading, at ``runtime.flight_altitude_m``, gimbal at 0;
- every 1 / ``camera.rate_hz`` a frame is captured by ``sitl.camera`` from the TRUE camera pose (RGB +
  depth + intrinsics, no pose: the pipeline never sees ground truth) with the scenario's camera
  errors (depth error, blur, pixel noise); it is delivered after the camera's latency (the
  scenario's ``camera_errors.latency``) and goes to the perception stage (:meth:`Pipeline.perceive`,
  as the daemon's perception worker does) with the autopilot's state at its capture time; the
  snapshot reaches the control cycle ``runtime.perception_latency_s`` after delivery (the worker's
  latency, modelled: same seed, same result, whatever the wall clock);
- every control period (1 / ``runtime.control_rate_hz``) the vehicle state (the autopilot's
  estimate: the true position and velocity, as PX4's EKF with mocap gives them, and the attitude
  with the scenario's ``camera_errors.attitude`` error) and the snapshots that have arrived go to
  :class:`Pipeline.step`;
- with ``runtime.vision_estimator: vio`` the vehicle is stepped at the IMU's rate and the SITL's seeded
  IMU samples up to each frame's capture go to perception with the frame;
- the setpoint goes to the autopilot as PX4 takes it: the first one, then OFFBOARD (PX4 refuses
  OFFBOARD without a setpoint stream), attitude + thrust (``runtime.setpoint_type: attitude``) or
  body rates + thrust (``body_rate``), gimbal angle targets;
- the scenario's object moves on its own clock (the renderer draws it at each frame time).

Ground truth (vehicle, camera, object) is recorded only to score: mean tr(P) and distance after
the object was first detected, the share of that time inside [d_min, d_max], the object estimate
error, VO ATE (SE(3)-aligned) / RPE over 1 s (``evaluation.metrics``), planner statuses and solve
times, supervisor fallbacks, and wall time per simulated second. The run ends with an
:class:`ExitStatus`. ``max_wall_s`` is the one wall-clock input: a budget for the CLI that ends a
run as TIMEOUT; tests leave it None.
"""

from __future__ import annotations

import enum
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Config
from ..perception.frames import Frame, Intrinsics
from ..runtime.flight_log import jsonable
from ..runtime.pipeline import CycleInputs, Pipeline, VehicleState
from ..timing import timing_summary
from .metrics import ate_rmse, rpe_rmse

#: rad, body tilt beyond which the vehicle counts as out of control (crashed)
CRASH_TILT_RAD = 1.2
#: s after the first detection that the distance-band share skips (the approach)
SETTLE_S = 3.0
#: m, tracking tolerance of the "near the band" share (OT-MPC plans on the band's edge; the low level tracks it)
BAND_TOL_M = 0.05


class ExitStatus(enum.Enum):
    COMPLETED = "completed"  # flew the whole duration
    CRASHED = "crashed"  # touched the ground, tilted beyond CRASH_TILT_RAD, or a non-finite state
    GEOFENCE = "geofence"  # left failsafe.geofence_radius_m around the start
    OFFBOARD_LOST = "offboard_lost"  # the autopilot refused or left OFFBOARD
    TIMEOUT = "timeout"  # the wall-clock budget max_wall_s ran out
    OBJECT_LOST = "object_lost"  # the object was lost with failsafe.object_lost_action = land: landed


@dataclass
class LockstepResult:
    """One run: exit status, metrics (JSON-able) and the time series (arrays, one row per control cycle)."""

    exit_status: ExitStatus
    message: str
    metrics: dict
    series: dict = field(repr=False)

    def as_dict(self) -> dict:
        return {"exit_status": self.exit_status.value, "message": self.message, **self.metrics}


def _vehicle_state(veh) -> VehicleState:
    """What the autopilot reports: its attitude estimate (with the scenario's attitude error), true p and v."""
    return VehicleState(veh.t_s, veh.pos_w_m, veh.vel_w_m_s, veh.q_wb_est, veh.omega_b_rad_s,
                        veh.gimbal_angles_rad, veh.gimbal_rates_rad_s)  # fmt: skip


def _state_at(history, t_s: float) -> VehicleState:
    """The newest recorded state at or before ``t_s`` (s): the autopilot's state at a frame's capture."""
    for st in reversed(history):
        if st.t_s <= t_s + 1e-9:
            return st
    return history[0]


def _nees(filt, p_true_w_m: np.ndarray) -> float:
    """NEES e^T P^-1 e of the object filter's position against the truth (NaN before it started)."""
    if not filt.initialized:
        return np.nan
    e = filt.position_w_m - p_true_w_m
    try:
        return float(e @ np.linalg.solve(filt.cov_w_m2, e))
    except np.linalg.LinAlgError:
        return np.nan


def _vec3(v) -> list[float]:
    """A JSON position (may hold None for non-finite entries, or be None) as 3 floats (NaN where missing)."""
    if v is None:
        return [np.nan] * 3
    return [np.nan if x is None else float(x) for x in v]


def _r(x, nd: int = 4):
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _timing(samples_s) -> dict | None:
    s = [x for x in samples_s if x is not None and math.isfinite(x)]
    return timing_summary(s) if s else None


def run_lockstep(
    config: Config,
    scenario,
    duration_s: float | None = None,
    seed: int = 0,
    log_path: str | Path | None = None,
    max_wall_s: float | None = None,
    on_frame=None,
) -> LockstepResult:
    """Fly ``scenario`` (a name, a path, or a ``sitl.scenario.Scenario``) for ``duration_s`` simulated
    seconds (default: the scenario's) with the pipeline built from ``config``; seeded by ``seed``.

    ``log_path``: JSON Lines, a header then one line per control cycle (truth, estimates, setpoint,
    mode, planner statuses). ``on_frame(t_s, rgb, snapshot, (p_w_m, R_w_c))``: called with each delivered
    frame, its perception snapshot (or None) and the true camera pose at its capture (videos, snapshots).
    Raises ``sitl.scenario.ScenarioError`` for a bad scenario.
    """
    from sitl.scenario import Scenario, load_scenario  # evaluation only: the companion core never imports sitl
    from sitl.vehicle import SimVehicle

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    duration = float(sc.duration_s if duration_s is None else duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration_s}")
    rt = config.runtime
    dt = 1.0 / rt.control_rate_hz
    frame_dt = 1.0 / config.camera.rate_hz
    n_steps = int(round(duration / dt))
    x0, y0, _ = sc.vehicle_position_w_m
    start = (float(x0), float(y0), float(rt.flight_altitude_m))
    veh = SimVehicle(rng=np.random.default_rng([seed, 1]), start_pos_w_m=start, start_yaw_rad=sc.vehicle_yaw_rad,
                     in_air=True, gimbal_angles_rad=np.zeros(config.gimbal.n_g),
                     attitude_error=sc.attitude_error(np.random.default_rng([sc.seed, seed, 2])))  # fmt: skip
    cam = sc.make_camera(np.random.default_rng([sc.seed, seed]))
    cs = sc.camera
    intr = Intrinsics(cs.fx_px, cs.fy_px, cs.cx_px, cs.cy_px, cs.width_px, cs.height_px)
    t_build = time.perf_counter()
    pipe = Pipeline(config, rng=np.random.default_rng([config.view_planner.seed, seed]), planner_clock=lambda: 0.0)
    build_s = time.perf_counter() - t_build
    robot = sc.robot
    ground_z = veh.af.ground_clearance_m
    oc = config.ot_mpc

    cols = {k: [] for k in ("t", "p", "q", "p_cam", "obj", "in_image", "obj_est", "obj_pred", "tr_p", "dist", "mode",
                            "source", "thrust", "ot_status", "ot_ms", "ll_status", "ll_ms", "cycle_ms", "frame", "vo_p",
                            "vo_lost", "p_cam_vo", "render_ms", "perceive_ms", "view_ms", "planned",
                            "view_feasible", "R_cam_vo", "vo_R", "vo_reset", "nees")}  # fmt: skip
    pending: list = []  # (t available, snapshot, true camera (p, R) at its capture) in frame order
    captured: dict = {}  # capture time -> true camera (p_w_m, R_w_c), until the frame is delivered
    history: deque = deque(maxlen=int(2.0 / dt))  # the autopilot's states of the last 2 s
    imu: list = []  # IMU samples not yet given to perception (vision_estimator: vio)
    imu_sub = int(math.ceil(veh.af.imu.rate_hz * dt - 1e-9)) if rt.vision_estimator == "vio" else 0
    log = open(log_path, "w") if log_path is not None else None  # noqa: SIM115 - closed in finally
    exit_status, message = ExitStatus.COMPLETED, f"flew {duration:.1f} s"
    offboard = False
    next_frame_t = 0.0
    last_status: dict = {}
    refused = 0  # setpoints the autopilot refused as invalid (the supervisor should make this 0)
    wall0 = time.perf_counter()
    try:
        if log is not None:
            log.write(json.dumps({"header": {"scenario": sc.name, "duration_s": duration, "seed": seed,
                                             "low_level": rt.low_level, "state_source": rt.state_source,
                                             "control_rate_hz": rt.control_rate_hz,
                                             "camera_rate_hz": config.camera.rate_hz}}) + "\n")  # fmt: skip
        for k in range(n_steps):
            t = k * dt
            render_ms = perceive_ms = None
            state = _vehicle_state(veh)
            history.append(state)
            if t >= next_frame_t - 1e-9:
                r0 = time.perf_counter()
                cam.capture(veh.cam_pos_w_m, veh.R_w_c, t, veh.omega_c_rad_s)
                render_ms = (time.perf_counter() - r0) * 1e3
                captured[t] = (veh.cam_pos_w_m.copy(), veh.R_w_c.copy())
                next_frame_t += frame_dt
            for df in cam.delivered(t + 1e-9):
                p0 = time.perf_counter()
                n_imu = sum(1 for s_ in imu if s_.t_s <= df.t_capture_s + 1e-9)
                upto, imu = imu[:n_imu], imu[n_imu:]
                snap = pipe.perceive(Frame(df.t_capture_s, intr, df.rgb, df.depth_mm),
                                     _state_at(history, df.t_capture_s), upto)  # fmt: skip
                perceive_ms = (perceive_ms or 0.0) + (time.perf_counter() - p0) * 1e3
                truth = captured.pop(df.t_capture_s)
                if snap is not None:
                    pending.append((df.t_delivery_s + rt.perception_latency_s, snap, truth))
                if on_frame is not None:
                    on_frame(t, df.rgb, snap, truth)
            arrived = [e for e in pending if e[0] <= t + 1e-9]
            pending = pending[len(arrived):]
            c0 = time.perf_counter()
            out = pipe.step(CycleInputs(t, state, perception=tuple(e[1] for e in arrived)))
            cycle_ms = (time.perf_counter() - c0) * 1e3
            v0 = time.perf_counter()
            view_ms = (time.perf_counter() - v0) * 1e3 if pipe.plan_views() else None  # its own slot
            sp, stt = out.setpoint, out.status
            last_status = stt
            if sp is not None:
                if rt.setpoint_type == "attitude":
                    accepted = veh.set_attitude_target(sp.q_wb, sp.thrust_norm)
                else:
                    accepted = veh.set_rate_target(sp.body_rates_b_rad_s, sp.thrust_norm)
                refused += not accepted
                veh.set_gimbal_angles(sp.gimbal_angles_rad)
                if not offboard:
                    res = veh.set_mode("OFFBOARD")
                    if res.name != "ACCEPTED":
                        exit_status = ExitStatus.OFFBOARD_LOST
                        message = f"OFFBOARD refused at t = {t:.2f} s: {res.name}"
                        break
                    offboard = True

            p_obj = robot.position_w_m(t)
            uv, zc = cam.project(p_obj, veh.cam_pos_w_m, veh.R_w_c)
            in_image = bool(zc[0] > 0 and 0 <= uv[0, 0] <= cs.width_px - 1 and 0 <= uv[0, 1] <= cs.height_px - 1)
            obj = stt.get("object", {})
            ot = stt.get("ot_mpc") or {}
            ll = stt.get("low_level_plan") or {}
            vo = stt.get("vo") or {}
            fr = stt.get("frame")
            row = {
                "t": t, "p": veh.pos_w_m, "q": veh.q_wb, "p_cam": veh.cam_pos_w_m, "obj": p_obj, "in_image": in_image,
                "obj_est": _vec3(obj.get("p_w_m")), "obj_pred": _vec3(obj.get("p_pred_w_m")),
                "tr_p": obj["tr_p_m2"] if obj.get("tr_p_m2") is not None else np.nan,
                "dist": float(np.linalg.norm(veh.pos_w_m - p_obj)), "mode": stt.get("mode"),
                "source": None if sp is None else sp.source, "thrust": np.nan if sp is None else sp.thrust_norm,
                "ot_status": ot.get("status"), "ot_ms": ot.get("solve_ms"), "ll_status": ll.get("status"),
                "ll_ms": ll.get("solve_ms"), "cycle_ms": cycle_ms, "frame": fr is not None,
                "vo_p": vo.get("p_w_m") if fr is not None and vo else None,
                "vo_lost": bool(vo.get("lost")) if fr is not None and vo else None,
                "p_cam_vo": arrived[-1][2][0] if arrived else None,
                "R_cam_vo": arrived[-1][2][1] if arrived else None,
                "vo_R": arrived[-1][1].vo.R_w_c if arrived and arrived[-1][1].vo is not None else None,
                "vo_reset": vo.get("reset_counter") if fr is not None and vo else None,
                "nees": _nees(pipe.filter, p_obj), "render_ms": render_ms, "perceive_ms": perceive_ms,
                "view_ms": view_ms,
                "planned": bool(stt.get("view_planned")),
                "view_feasible": (stt.get("view_planner") or {}).get("feasible") if stt.get("view_planned") else None,
            }  # fmt: skip
            for key, val in row.items():
                cols[key].append(val)
            if log is not None:
                log.write(json.dumps(jsonable(_log_row(row, sp, stt)), allow_nan=False) + "\n")  # NaN -> null

            if config.failsafe.object_lost_action == "land" and obj.get("seen") and obj.get("lost"):
                veh.land()  # as the daemon does: AUTO.LAND, the pipeline's setpoints no longer flown
                exit_status = ExitStatus.OBJECT_LOST
                message = f"object lost at t = {t:.2f} s; landing (failsafe.object_lost_action = land)"
                break
            if imu_sub:  # the IMU at its rate, for the visual-inertial estimator
                for _ in range(imu_sub):
                    veh.step(dt / imu_sub)
                    imu.append(veh.read_imu())
            else:
                veh.step(dt)
            p, R = veh.pos_w_m, veh.R_wb
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
                exit_status, message = ExitStatus.CRASHED, f"non-finite vehicle state at t = {t + dt:.2f} s"
                break
            tilt = math.acos(max(-1.0, min(1.0, R[2, 2])))
            if veh.in_contact or p[2] <= ground_z + 0.02 or tilt > CRASH_TILT_RAD:
                exit_status = ExitStatus.CRASHED
                message = f"crashed at t = {t + dt:.2f} s (z {p[2]:.2f} m, tilt {math.degrees(tilt):.0f} deg)"
                break
            if math.hypot(p[0] - start[0], p[1] - start[1]) > config.failsafe.geofence_radius_m:
                exit_status, message = ExitStatus.GEOFENCE, f"left the geofence at t = {t + dt:.2f} s"
                break
            if offboard and veh.mode != "OFFBOARD":
                exit_status = ExitStatus.OFFBOARD_LOST
                message = f"autopilot left OFFBOARD for {veh.mode} at t = {t + dt:.2f} s"
                break
            if max_wall_s is not None and time.perf_counter() - wall0 > max_wall_s:
                exit_status = ExitStatus.TIMEOUT
                message = f"wall-clock budget {max_wall_s} s ran out at t = {t + dt:.2f} s"
                break
    finally:
        if log is not None:
            log.close()
    wall_s = time.perf_counter() - wall0
    series = {k: np.asarray(v, dtype=object if k in ("mode", "source", "ot_status", "ll_status", "vo_p", "vo_lost",
                                                     "p_cam_vo", "view_feasible", "ot_ms", "ll_ms", "render_ms",
                                                     "R_cam_vo", "vo_R", "vo_reset",
                                                     "perceive_ms", "view_ms") else float)
              for k, v in cols.items()}  # fmt: skip
    metrics = _metrics(series, config, last_status, sc.name, duration, wall_s, build_s,
                       (oc.d_min_m, oc.d_max_m))  # fmt: skip
    metrics["setpoints_refused_by_autopilot"] = int(refused)
    return LockstepResult(exit_status, message, metrics, series)


def _log_row(row: dict, sp, status: dict) -> dict:
    def j(v):
        if isinstance(v, np.ndarray):
            return [_r(x, 5) for x in v]
        if isinstance(v, float):
            return _r(v, 5)
        return v

    out = {k: j(v) for k, v in row.items() if k not in ("vo_p", "R_cam_vo", "vo_R")}
    out["vo_p"] = row["vo_p"]
    out["setpoint"] = None if sp is None else sp.as_dict()
    out["status"] = status
    return out


def _metrics(s: dict, config: Config, last_status: dict, name: str, duration: float, wall_s: float, build_s: float,
             band: tuple[float, float]) -> dict:  # fmt: skip
    t = s["t"]
    n = len(t)
    m: dict = {"scenario": name, "low_level": config.runtime.low_level, "state_source": config.runtime.state_source,
               "objective": config.ot_mpc.objective, "w_p": config.ot_mpc.w_p, "duration_s": duration,
               "simulated_s": _r(t[-1] + 1.0 / config.runtime.control_rate_hz if n else 0.0, 3)}  # fmt: skip
    seen = np.isfinite(s["tr_p"]) if n else np.zeros(0, bool)
    acq = float(t[seen][0]) if seen.any() else None
    m["acquired_at_s"] = _r(acq, 3) if acq is not None else None
    modes = list(s["mode"]) if n else []
    m["mode_share"] = {md: _r(modes.count(md) / n, 3) for md in sorted(set(m_ for m_ in modes if m_))} if n else {}
    if acq is not None:
        after = t >= acq
        tr = s["tr_p"][after & seen]
        m["tr_p_m2"] = {"first": _r(tr[0], 6), "mean": _r(np.mean(tr), 6), "final": _r(tr[-1], 6),
                        "prior": _r(3.0 * config.object_estimator.initial_var_m2, 6)}  # fmt: skip
        d = s["dist"][after]
        settled = t[after] >= acq + SETTLE_S
        ds = d[settled] if settled.any() else d
        m["distance_m"] = {"mean": _r(np.mean(d), 3), "min": _r(np.min(d), 3), "max": _r(np.max(d), 3),
                           "in_band_share_after_settle": _r(np.mean((ds >= band[0]) & (ds <= band[1])), 3),
                           "near_band_share_after_settle": _r(np.mean((ds >= band[0] - BAND_TOL_M)
                                                                      & (ds <= band[1] + BAND_TOL_M)), 3),
                           "band_m": list(band), "settle_s": SETTLE_S}  # fmt: skip
        nees = s["nees"][after & seen]
        nees = nees[np.isfinite(nees)]
        m["object_nees"] = {"mean": _r(np.mean(nees), 3), "median": _r(np.median(nees), 3), "dof": 3,
                            "ideal": 3.0} if len(nees) else None  # fmt: skip
        err = np.linalg.norm(s["obj_est"][after & seen] - s["obj"][after & seen], axis=1)
        m["object_error_m"] = {"mean": _r(np.mean(err), 4), "max": _r(np.max(err), 4), "final": _r(err[-1], 4)}
        ok = after & np.all(np.isfinite(s["obj_pred"]), axis=1)
        err = np.linalg.norm(s["obj_pred"][ok] - s["obj"][ok], axis=1)
        m["object_error_predictor_m"] = {"mean": _r(np.mean(err), 4), "max": _r(np.max(err), 4),
                                         "final": _r(err[-1], 4)} if ok.any() else None  # fmt: skip
    else:
        m["tr_p_m2"] = m["distance_m"] = m["object_error_m"] = m["object_error_predictor_m"] = None
        m["object_nees"] = None
    m["object_in_image_share"] = _r(np.mean(s["in_image"]), 3) if n else None  # from ground truth
    m["vo"] = _vo_metrics(s, 1.0 / config.camera.rate_hz)
    m["solvers"] = {}
    for key, ms_key in (("ot_status", "ot_ms"), ("ll_status", "ll_ms")):
        st = [x for x in s[key] if x]
        name_ = "ot_mpc" if key == "ot_status" else config.runtime.low_level
        m["solvers"][name_] = {"statuses": {v: st.count(v) for v in sorted(set(st))},
                               "solve_time": _timing([x / 1e3 for x in s[ms_key] if x is not None])}  # fmt: skip
    feas = [x for x in s["view_feasible"] if x is not None]
    m["solvers"]["view_planner"] = {"calls": len(feas), "feasible_share": _r(np.mean(feas), 3) if feas else None}
    m["supervisor"] = last_status.get("supervisor")
    m["counts"] = last_status.get("counts")
    m["feature_map_size"] = last_status.get("feature_map_size")
    frames = s["frame"].astype(bool) if n else np.zeros(0, bool)
    cyc = s["cycle_ms"] / 1e3
    m["timing"] = {
        "wall_s": _r(wall_s, 2), "build_s": _r(build_s, 2),
        "wall_per_sim_s": _r(wall_s / max(t[-1] + 1.0 / config.runtime.control_rate_hz, 1e-9), 3) if n else None,
        "cycle": _timing(cyc), "cycle_with_frame": _timing(cyc[frames]), "cycle_without_frame": _timing(cyc[~frames]),
        "render": _timing([x / 1e3 for x in s["render_ms"] if x is not None]),
        "perception": _timing([x / 1e3 for x in s["perceive_ms"] if x is not None]),
        "view_planner_slot": _timing([x / 1e3 for x in s["view_ms"] if x is not None]),
    }  # fmt: skip
    return m


STEADY_FIX_S = 1.0  # s localized without a break that ends the localization's start-up (_vo_metrics)


def _vo_metrics(s: dict, frame_dt_s: float) -> dict | None:
    """VO scored against the true camera at each estimate's frame: ATE (SE(3)-aligned), RPE over 1 s,
    lost share and total lost time (frames lost x the frame period, s), resets (re-anchors once it has been
    localized for ``STEADY_FIX_S`` without a break: the anchoring attempts of a start that sees few features
    yet are its initialization, not re-anchors; its lost frames do count in the lost time)."""
    idx = [i for i, p in enumerate(s["vo_p"]) if p is not None and all(v is not None for v in p)]
    if len(idx) < 3:
        return None
    est = np.array([s["vo_p"][i] for i in idx], float)
    gt = np.array([s["p_cam_vo"][i] for i in idx], float)  # the true camera at each estimate's frame
    tt = s["t"][idx]
    lost = np.array([bool(s["vo_lost"][i]) for i in idx])
    steady, run0 = len(idx), None  # the first frame of the first STEADY_FIX_S localized without a break
    for k in range(len(idx)):
        run0 = None if lost[k] else (k if run0 is None else run0)
        if run0 is not None and tt[k] - tt[run0] >= STEADY_FIX_S - 1e-9:
            steady = run0
            break
    resets = [int(s["vo_reset"][i]) for i in idx[steady:] if s["vo_reset"][i] is not None]
    out = {"frames": len(idx), "lost_share": _r(lost.mean(), 3), "lost_s": _r(lost.sum() * frame_dt_s, 2),
           "resets": (max(resets) - min(resets)) if resets else 0, "ate_m": _r(ate_rmse(est, gt), 4),
           "final_error_m": _r(np.linalg.norm(est[-1] - gt[-1]), 4)}  # fmt: skip
    rots = [(s["vo_R"][i], s["R_cam_vo"][i]) for i in idx]
    have_R = all(a is not None and b is not None for a, b in rots)
    eR = np.array([a for a, _ in rots], float) if have_R else None
    gR = np.array([b for _, b in rots], float) if have_R else None
    try:  # TUM RPE: the relative motion in the frame at the start of each 1 s interval
        out["rpe_1s_m"] = _r(rpe_rmse(tt, est, gt, 1.0, eR, gR), 4)
    except ValueError:
        out["rpe_1s_m"] = None
    return out


def summary_text(result: LockstepResult) -> str:
    """A readable multi-line summary of a run."""
    m = result.metrics

    def g(d, *keys):
        for k in keys:
            d = (d or {}).get(k) if isinstance(d, dict) else None
        return "n/a" if d is None else d

    lines = [
        f"{m['scenario']} / {m['low_level']} ({m['state_source']} state): {result.exit_status.value}"
        f" - {result.message}",
        f"  object acquired at {g(m, 'acquired_at_s')} s; modes {m['mode_share']}; in the image "
        f"{g(m, 'object_in_image_share')} of the time",
        f"  tr(P) mean {g(m, 'tr_p_m2', 'mean')} m^2 (first {g(m, 'tr_p_m2', 'first')}, "
        f"final {g(m, 'tr_p_m2', 'final')})",
        f"  distance mean {g(m, 'distance_m', 'mean')} m (min {g(m, 'distance_m', 'min')}, max "
        f"{g(m, 'distance_m', 'max')}); in {g(m, 'distance_m', 'band_m')} "
        f"{g(m, 'distance_m', 'in_band_share_after_settle')} (within {BAND_TOL_M} m of it "
        f"{g(m, 'distance_m', 'near_band_share_after_settle')}) of the time after acquisition + {SETTLE_S:.0f} s",
        f"  object estimate error: filter mean {g(m, 'object_error_m', 'mean')} m, final "
        f"{g(m, 'object_error_m', 'final')} m; predictor mean {g(m, 'object_error_predictor_m', 'mean')} m, final "
        f"{g(m, 'object_error_predictor_m', 'final')} m",
        f"  VO: ATE {g(m, 'vo', 'ate_m')} m, RPE(1 s) {g(m, 'vo', 'rpe_1s_m')} m, lost {g(m, 'vo', 'lost_share')} of "
        f"{g(m, 'vo', 'frames')} frames; feature map {m.get('feature_map_size')}",
    ]
    for name, d in m["solvers"].items():
        if "statuses" in d:
            lines.append(f"  {name}: {d['statuses']}, median {g(d, 'solve_time', 'median_ms')} ms, "
                         f"p99 {g(d, 'solve_time', 'p99_ms')} ms")  # fmt: skip
        else:
            lines.append(f"  {name}: {d['calls']} calls, feasible {d['feasible_share']}")
    sup = m.get("supervisor") or {}
    lines.append(f"  supervisor: shifted {sup.get('fallback_shifted')}, hover {sup.get('fallback_hover')}, "
                 f"rejected {sup.get('rejected')}, failures {sup.get('plan_failures')}")  # fmt: skip
    tm = m["timing"]
    lines.append(f"  wall {tm['wall_s']} s ({tm['wall_per_sim_s']} s per simulated s); cycle median "
                 f"{g(tm, 'cycle', 'median_ms')} ms (with frame {g(tm, 'cycle_with_frame', 'median_ms')}, without "
                 f"{g(tm, 'cycle_without_frame', 'median_ms')}), render {g(tm, 'render', 'median_ms')} ms")  # fmt: skip
    return "\n".join(lines)


def bench(config: Config, rng: np.random.Generator) -> dict:
    """``slot-companion bench`` entry: 10 s of ``ellipse`` in lockstep; per-cycle time of the pipeline
    (median, p99 over the 1000 cycles) and wall time per simulated second of the whole loop."""
    import os

    r = run_lockstep(config, "ellipse", 10.0, seed=int(rng.integers(1 << 16)))
    tm = r.metrics["timing"]
    out = dict(tm["cycle"])
    out.update(
        wall_per_sim_s=tm["wall_per_sim_s"], cycle_with_frame_median_ms=tm["cycle_with_frame"]["median_ms"],
        cycle_without_frame_median_ms=tm["cycle_without_frame"]["median_ms"],
        render_median_ms=tm["render"]["median_ms"],
        exit_status=r.exit_status.value, load_avg_1min=round(os.getloadavg()[0], 2),
    )  # fmt: skip
    return out
