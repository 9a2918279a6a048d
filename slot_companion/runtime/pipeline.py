"""The one synchronous control cycle of slot-companion: perception -> estimation -> OT-MPC -> views -> SL-MPC.

Driven by the asyncio daemon (wall clock, MAVLink) and by the lockstep evaluator (simulated clock,
in-process SITL); never write the orchestration twice. Interface as agreed in
``pipeline-interface.md``; one backward-compatible addition: ``Pipeline(config, rng=None, *,
planner_clock=None)``. ``planner_clock`` (seconds) is only what the view planner's time budget is
measured with (default ``time.perf_counter``, a real-time safeguard for the daemon); the lockstep
evaluator passes a constant clock so that its runs do not depend on wall time (the planner's
``max_samples`` cap bounds the work instead). ``Setpoint`` is defined in ``runtime.supervisor``
and re-exported here.

One :meth:`Pipeline.step` (frames: world ENU, body FLU, quaternions w x y z):

1. No vehicle state yet -> no setpoint. A malformed / non-finite state -> the supervisor's hover
   setpoint at the last good heading (none before the first good state); status ``invalid_state``.
2. The object estimators (information filter (7) + constant-velocity Kalman predictor) are
   advanced to ``t_s``.
3. A new frame: object measurement z, V ((5a), (6)) with the camera attitude from the vehicle
   state and gimbal angles; visual odometry (the object's image region excluded; started at the
   first frame from the autopilot pose); VO inlier landmarks -> feature map, in the frame the
   planners fly in (with ``state_source: autopilot`` each frame's landmarks are placed relative to
   the autopilot's camera pose, so that VO drift does not move the map); z, V -> filter and
   predictor, at the camera position of the selected state source.
4. The state the planners fly on: ``runtime.state_source`` (``localization.state_source``). With
   ``vision`` and VO lost / stale, status ``nav_invalid``: a position hold flown on the autopilot's own
   state (no OT-MPC; the camera stays on the object while it is tracked); without a fresh autopilot
   state either, the supervisor's level hover-thrust setpoint.
5. Object tracked (not lost): OT-MPC (11) on the predicted object path p_T,k* -> path p_b,k*
   (a failed solve: the previous path shifted, for up to ``failsafe.max_consecutive_solver_failures``
   cycles, then a position hold). The view planner at ``runtime.view_planner_rate_hz`` on that path
   and the feature map -> view sequence c_k* (shifted by the elapsed time between planning calls); a plan
   cut short by its time budget without meeting (15) is not flown: the views look at the object, from each
   cycle's path.
   Object never seen (``search``) or lost (``lost``): brake at ``HOLD_BRAKE_M_S2`` and hold where that
   stops; the camera looks at the predictor's constant-velocity extrapolation for ``LOST_LOOK_S`` (lost),
   nearly straight down, then sweeps its azimuth at ``SEARCH_SWEEP_RAD_S`` at the elevation of a point on
   the ground ``d_mid`` away, from half a field of view ahead of the estimate (lost) and against its motion.
6. SL-MPC (20) on path + views, or PAMPC (``runtime.low_level: pampc``) on the path + the predicted
   object (the look target while searching) -> attitude, body rates, thrust, gimbal; the supervisor
   turns that into a finite, bounded :class:`Setpoint` (fallbacks on failure).

The status dict (JSON-able) reports every stage; see :meth:`Pipeline.step`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..estimation.information_filter import EstimatorInputError, ObjectInformationFilter
from ..estimation.predictor import ConstantVelocityPredictor, predict_object
from ..geometry import gimbal_rotation, quat_to_euler, quat_to_rot
from ..localization.state_source import AutopilotTrack, NavState, select_nav_state
from ..localization.visual_odometry import VoEstimate
from ..perception.frames import Frame
from ..planning.ot_mpc import OtMpc, feature_direction, vech
from ..planning.pampc import Pampc
from ..planning.result import PlanResult, PlanStatus
from ..planning.sl_mpc import SlMpc
from ..planning.view_planner import ViewPlanner
from .perception_stage import PerceptionSnapshot, PerceptionStage
from .supervisor import Setpoint, Supervisor, resample_rows

__all__ = ["CycleInputs", "CycleOutputs", "PerceptionSnapshot", "Pipeline", "Setpoint", "VehicleState"]

#: rad/s, azimuth sweep of the camera while searching for the object: a full turn in ~7.9 s; an object crosses the
#: 70 deg field of view in 1.5 s (~45 frames). At 0.4 rad/s (16 s a turn) a CI run's object, back from its dash 2 m
#: from the hold, had walked 4.5 m off, beyond the detector's reach (a 0.2 m tag), before the sweep came round
SEARCH_SWEEP_RAD_S = 0.8
#: s, after losing the object the camera follows its extrapolated estimate this long before sweeping
LOST_LOOK_S = 3.0
#: m/s^2, a hold brakes from the velocity it began with at this rate, then holds where that stops it (half of
#: OT-MPC's horizontal acceleration bound): a reference the whole-body NMPC can follow; a hold at the pose where
#: it began, 1.3 m/s ago, was a step that it braked and came back to, at full tilt, with +0.56 / -1.2 m/s of
#: climb and sink on the way (the minimum-altitude failsafe in a CI run)
HOLD_BRAKE_M_S2 = 1.5
#: m, height of the object's reference point assumed while searching (the SITL robot's centre)
SEARCH_TARGET_Z_M = 0.1
#: s, each sweep begins with a look nearly straight down (at a ground point this far from below the hold, m),
#: where the azimuth sweep's view (at the ground point d_mid away) does not reach: an object close below is found
NADIR_LOOK_S, NADIR_OFFSET_M = 1.0, 0.25
#: control periods of a fresh plan's next stages sent with it: the stream stays on the plan (time-shifted)
#: through up to this many late cycles before it falls back to holds
AHEAD_STAGES = 5


@dataclass(frozen=True)
class VehicleState:
    """What the autopilot (or the vision state source) says now (world ENU, body FLU)."""

    t_s: float
    pos_w_m: np.ndarray
    vel_w_m_s: np.ndarray
    q_wb: np.ndarray
    omega_b_rad_s: np.ndarray
    gimbal_angles_rad: np.ndarray
    gimbal_rates_rad_s: np.ndarray


@dataclass(frozen=True)
class CycleInputs:
    """One cycle's inputs at ``t_s`` (s): the vehicle state and either the perception snapshots that became
    available since the last cycle (the daemon's perception worker, lockstep's latency model) or a raw
    ``frame`` to perceive inline first (a synchronous caller)."""

    t_s: float
    vehicle: VehicleState | None
    frame: Frame | None = None
    perception: tuple[PerceptionSnapshot, ...] = ()


@dataclass(frozen=True)
class CycleOutputs:
    """The setpoint for ``t_s``, the pipeline's status, and ``ahead``: the same plan's setpoints 1 ..
    ``AHEAD_STAGES`` control periods later (time-shifted, made when read: :class:`~.supervisor.AheadStages`;
    empty when the setpoint is a fallback)."""

    setpoint: Setpoint | None
    status: dict
    ahead: Sequence[Setpoint | None] = ()


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _lst(a) -> list | None:
    if a is None:
        return None
    return [(_f(v)) for v in np.asarray(a, float).reshape(-1)]


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)


class Pipeline:
    """One control cycle per :meth:`step`; every solver is built once here (0.3 s on the development machine)."""

    def __init__(
        self,
        config: Config,
        rng: np.random.Generator | None = None,
        *,
        planner_clock: Callable[[], float] | None = None,
    ) -> None:
        self.cfg = config
        self.axes = config.gimbal.axes
        self.n_g = config.gimbal.n_g
        self.perception = PerceptionStage(config)
        self.ot_mpc = OtMpc(config)
        self._rng = rng
        self._planner_clock = planner_clock or time.perf_counter
        self.view_planner = ViewPlanner(config, rng=rng, clock=self._planner_clock)
        self.low_level_name = config.runtime.low_level
        self.low_level: SlMpc | Pampc = SlMpc(config) if self.low_level_name == "sl_mpc" else Pampc(config)
        self.supervisor = Supervisor(config)
        oc = config.ot_mpc
        self.d_mid_m = 0.5 * (oc.d_min_m + oc.d_max_m)
        self.half_hfov_rad = math.atan2(0.5 * config.camera.width_px, config.camera.fx_px)
        self.plan_period_s = 1.0 / config.runtime.view_planner_rate_hz
        self.ot_mpc_every = 1  # OT-MPC on every this-th cycle (the overload policy sheds it)
        self.reset()

    @property
    def vo_estimate(self) -> VoEstimate | None:
        """The latest VO estimate (camera pose, on the caller's clock), for the shell to forward to
        the autopilot as external vision; None before the first frame."""
        return self._vo_est

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Forget everything learnt in flight (perception: map, VO; and :meth:`reset_control`)."""
        self.perception.reset()
        self.reset_control()

    def reset_control(self) -> None:
        """Forget the control side: object estimates, warm starts, fallbacks (a new handover). The perception
        stage is left alone: it may be running in another thread."""
        oe = self.cfg.object_estimator
        self.filter = ObjectInformationFilter(oe)
        self.predictor = ConstantVelocityPredictor(oe)
        self.ot_mpc.reset()
        self.low_level.reset()
        rng = self._rng if self._rng is not None else np.random.default_rng(self.cfg.view_planner.seed)
        self.view_planner.rng = rng
        self.supervisor.reset()
        self._t_prev: float | None = None
        self._last_good: VehicleState | None = None
        self._vo_est: VoEstimate | None = None
        self._ap_track = AutopilotTrack(span_s=self.cfg.failsafe.state_timeout_s + 0.5)
        self._features_w_m = np.zeros((0, 3))
        self._path: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, path (N+1,3), vel (N+1,3))
        self._ot_failures = 0
        self._ot_shed = 0  # cycles since the last OT-MPC solve that flew its path shifted (overload)
        self._views: tuple[float, np.ndarray] | None = None  # (t_plan, views (N+1, 3) for k = 0..N)
        self._view_request: tuple | None = None  # (t, view0, path, obj, features) for plan_views
        self._view_asked_t: float | None = None
        self._view_done = False  # a plan finished since the last step (reported as view_planned)
        self._view_info: dict = {}
        self._mode = "search"
        # (t_start, position and velocity at the start, azimuth 0, sweep sign)
        self._hold: tuple[float, np.ndarray, np.ndarray, float, float] | None = None
        self._lost_target: np.ndarray | None = None
        self._counts = {"cycles": 0, "frames": 0, "detections": 0, "accepted": 0, "rejected": 0, "invalid_states": 0,
                        "perception_errors": 0, "ot_failures": 0, "view_plans": 0, "view_infeasible": 0,
                        "clock_backwards": 0}  # fmt: skip

    # ------------------------------------------------------------------ the cycle
    def step(self, inputs: CycleInputs) -> CycleOutputs:
        """One control cycle at ``inputs.t_s`` (the caller's clock). Never raises for bad numbers.

        ``status`` keys: ``t_s``, ``low_level``, ``mode`` (no_state | invalid_time | invalid_state |
        nav_invalid | search | track | lost), ``frame`` (when one came: detected, fused, range_m, error),
        ``nav`` (source, valid, p_w_m, fallback), ``ot_mpc`` and ``low_level_plan`` (status, solve_ms,
        iterations, message; OT-MPC also distance_m, fallback), ``view_planner`` (feasible, samples,
        min_trace, features, elapsed_ms) and ``view_planned`` (this cycle), ``setpoint_clipped``,
        ``object`` (seen, lost, time_since_update_s, p_w_m, tr_p_m2, p_pred_w_m, v_w_m_s), ``vo`` (t_s,
        lost, quality_pct, n_inliers, p_w_m, pos_std_m, reset_counter, coast_s), ``feature_map_size``,
        ``supervisor`` (:class:`~.supervisor.SupervisorCounts`), ``counts`` (cycles, frames,
        detections, accepted, rejected, invalid_states, perception_errors, ot_failures, view_plans,
        view_infeasible, clock_backwards).
        """
        self._counts["cycles"] += 1
        t = float(inputs.t_s)
        status: dict = {"t_s": _f(t), "low_level": self.low_level_name}
        if not math.isfinite(t):
            status["mode"] = "invalid_time"
            return CycleOutputs(self._hover_from_last(t, "non-finite cycle time"), self._status(status))
        if inputs.vehicle is None:
            status["mode"] = "no_state"
            return CycleOutputs(None, self._status(status))
        st = self._checked_state(inputs.vehicle)
        if st is None:
            self._counts["invalid_states"] += 1
            status["mode"] = "invalid_state"
            return CycleOutputs(self._hover_from_last(t, "invalid vehicle state"), self._status(status))
        self._last_good = st
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        if dt < 0.0:
            self._counts["clock_backwards"] += 1
            dt = 0.0
        self._t_prev = t if self._t_prev is None else max(t, self._t_prev)
        predict_object(self.filter, self.predictor, dt)

        R_w_c = quat_to_rot(st.q_wb) @ gimbal_rotation(st.gimbal_angles_rad, self.axes)
        snaps = inputs.perception
        if inputs.frame is not None:  # a synchronous caller: perceive it here, at this state
            snaps = (*snaps, self.perception.process(inputs.frame, st.pos_w_m, st.q_wb, st.gimbal_angles_rad))
        for snap in snaps:
            status["frame"] = self._fuse(snap)

        auto = NavState(st.t_s, st.pos_w_m, st.vel_w_m_s, st.q_wb)
        self._ap_track.add(auto)
        nav = select_nav_state(self.cfg.runtime.state_source, t, auto, self._vo_est, self.cfg.failsafe.state_timeout_s,
                               self._ap_track)  # fmt: skip
        status["nav"] = {"source": nav.source, "valid": bool(nav.valid), "p_w_m": _lst(nav.p_w_m)}
        if nav.coasting:
            status["nav"]["coasting"] = True
        yaw = float(quat_to_euler(st.q_wb)[2])
        if not nav.valid:
            auto_ok = select_nav_state("autopilot", t, auto, None, self.cfg.failsafe.state_timeout_s).valid
            if nav.source != "vision" or not auto_ok:  # no usable state at all: level hover thrust
                status["mode"] = "nav_invalid"
                sp = self.supervisor.hover(t, yaw, st.gimbal_angles_rad, reason=f"{nav.source} state not valid")
                return CycleOutputs(sp, self._status(status))
            nav = auto  # vision lost: hold position on the autopilot's own state (IMU / baro), no OT-MPC
            status["nav"]["fallback"] = "autopilot_hold"

        x_r = np.concatenate([nav.p_w_m, st.q_wb, nav.v_w_m_s, st.omega_b_rad_s, st.gimbal_angles_rad,
                              st.gimbal_rates_rad_s])  # fmt: skip
        # the altitude floor holds on the autopilot's own height too (baro / IMU, which the minimum-altitude
        # failsafe watches): raised in the plan's frame by how far the vision estimate is above it (in a 20 s VIO
        # fly the estimate was 0.11-0.16 m above for 3 s, and the vehicle sank to 0.49 m, into the failsafe)
        above = float(nav.p_w_m[2] - st.pos_w_m[2])
        above = above if math.isfinite(above) and above > 0.0 else 0.0
        z_floor = self.cfg.sl_mpc.z_floor_m + above
        if above > 0.0:
            status["nav"]["above_autopilot_m"] = above
        tracked = not self.filter.lost
        mode = "track" if tracked else ("lost" if self.filter.initialized else "search")
        if nav.source != self.cfg.runtime.state_source:
            mode = "nav_invalid"
        if mode != self._mode:
            self._on_mode_change(mode)
        self._mode = status["mode"] = mode
        N, dt_ll = self.low_level.N, self.low_level.dt_s
        if mode == "track":
            path_ot, vel_ot = self._track(t, nav, status)
            path = resample_rows(path_ot, t, self.ot_mpc.dt_s, t, N + 1, dt_ll)
            path_vel = resample_rows(vel_ot, t, self.ot_mpc.dt_s, t, N + 1, dt_ll)
            obj_rows, obj_vel = self.predictor.horizon(N, dt_ll), self.predictor.velocity_w_m_s
        else:
            path, path_vel, obj_rows = self._search(t, nav, yaw, mode)
            obj_vel = np.zeros(3)
            if mode == "nav_invalid" and tracked:  # holding, the camera stays on the object
                obj_rows, obj_vel = self.predictor.horizon(N, dt_ll), self.predictor.velocity_w_m_s
        if self.low_level_name == "sl_mpc":
            if mode == "track":
                views = self._planned_views(t, R_w_c[:, 0], path, obj_rows, status)
            else:
                views = _unit_rows(obj_rows - path)
            res = self.low_level.solve(t, x_r, path, views, path_vel_w_m_s=path_vel, z_floor_m=z_floor)
        else:
            res = self.low_level.solve(t, x_r, path, obj_rows, object_vel_w_m_s=obj_vel, path_vel_w_m_s=path_vel,
                                       z_floor_m=z_floor)  # fmt: skip
        sp = self.supervisor.from_plan(t, res, self.low_level_name, self.low_level.dt_s, yaw, st.gimbal_angles_rad)
        status["low_level_plan"] = _plan_status(res)
        status["setpoint_clipped"] = bool(res.extras.get("setpoint_clipped", False)) if res.usable else None
        ahead = ()
        if sp.source == self.low_level_name:  # a fresh plan: its next stages, for late next cycles
            period = 1.0 / self.cfg.runtime.control_rate_hz
            offsets = [k * period for k in range(1, AHEAD_STAGES + 1)]
            ahead = self.supervisor.ahead(t, offsets)
        return CycleOutputs(sp, self._status(status), ahead)

    # ------------------------------------------------------------------ stages
    def _checked_state(self, v: VehicleState) -> VehicleState | None:
        try:
            arrs = [np.asarray(a, float).reshape(-1) for a in (v.pos_w_m, v.vel_w_m_s, v.q_wb, v.omega_b_rad_s,
                                                               v.gimbal_angles_rad, v.gimbal_rates_rad_s)]  # fmt: skip
            t = float(v.t_s)
        except (TypeError, ValueError, AttributeError):
            return None
        shapes = [a.shape[0] for a in arrs]
        if shapes != [3, 3, 4, 3, self.n_g, self.n_g] or not math.isfinite(t):
            return None
        if not all(np.all(np.isfinite(a)) for a in arrs):
            return None
        qn = np.linalg.norm(arrs[2])
        if not 0.5 < qn < 1.5:
            return None
        arrs[2] = arrs[2] / qn
        return VehicleState(t, *arrs)

    def _hover_from_last(self, t: float, reason: str) -> Setpoint | None:
        st = self._last_good
        if st is None:
            return None
        return self.supervisor.hover(t, float(quat_to_euler(st.q_wb)[2]), st.gimbal_angles_rad, reason=reason)

    def perceive(self, frame: Frame, state: VehicleState, imu=()) -> PerceptionSnapshot | None:
        """The perception stage on ``frame`` at ``state`` (the vehicle at the frame), with the IMU samples
        since the previous frame (``runtime.vision_estimator: vio``); None for a malformed state. For a
        worker that runs perception beside the control cycle."""
        st = self._checked_state(state)
        if st is None:
            return None
        return self.perception.process(frame, st.pos_w_m, st.q_wb, st.gimbal_angles_rad, imu, st.vel_w_m_s)

    def _fuse(self, snap: PerceptionSnapshot) -> dict:
        """A perception snapshot -> object estimators, VO estimate, feature map. Returns the frame's status."""
        self._counts["frames"] += 1
        self._counts["perception_errors"] += snap.errors
        info = dict(snap.info, fused=False, process_ms=_f(snap.process_s * 1e3))
        if snap.vo is not None:
            self._vo_est = snap.vo
        self._features_w_m = snap.features_w_m
        obs = snap.observation
        if obs is None:
            return info
        self._counts["detections"] += 1
        try:
            ok = self.filter.update(obs.z_c_m, obs.V_c_m2, obs.R_w_c, obs.p_cam_w_m)
            self.predictor.update(obs.z_c_m, obs.V_c_m2, obs.R_w_c, obs.p_cam_w_m)
        except EstimatorInputError as exc:
            self._counts["perception_errors"] += 1
            info["error"] = f"object estimator: {exc}"
            return info
        self._counts["accepted" if ok else "rejected"] += 1
        info["fused"] = bool(ok)
        return info

    def _track(self, t: float, nav: NavState, status: dict) -> tuple[np.ndarray, np.ndarray]:
        """OT-MPC on the predicted object path: path p_b,k* (N+1, 3) and its velocity, at OT-MPC's dt."""
        ot = self.ot_mpc
        N, dt = ot.n, ot.dt_s
        if (self._path is not None and self._ot_failures == 0 and self._ot_shed < self.ot_mpc_every - 1
                and t - self._path[0] < dt):  # fmt: skip
            self._ot_shed += 1  # shed (overload): the last path, shifted to now
            status["ot_mpc"] = {"status": "shed", "age_s": _f(t - self._path[0])}
            return self._path_shifted_to(t)
        self._ot_shed = 0
        p_t_pred = self.predictor.horizon(N, dt)
        x0 = np.concatenate([nav.p_w_m, nav.v_w_m_s, vech(self.filter.info_matrix)])
        res = ot.solve(x0, p_t_pred, t, feature_direction(self._features_w_m, p_t_pred[0]))
        status["ot_mpc"] = _plan_status(res)
        if res.usable:
            self._ot_failures = 0
            path, vel = res.extras["path_w_m"], res.x_pred[:, 3:6]
            self._path = (t, path, vel)
            status["ot_mpc"]["distance_m"] = _f(res.extras["distance_m"][0])
        else:
            self._counts["ot_failures"] += 1
            self._ot_failures += 1
            max_fail = self.cfg.failsafe.max_consecutive_solver_failures
            if self._path is not None and self._ot_failures <= max_fail and t - self._path[0] < N * dt:
                path, vel = self._path_shifted_to(t)
                status["ot_mpc"]["fallback"] = "shifted"
            else:
                path, vel = np.tile(nav.p_w_m, (N + 1, 1)), np.zeros((N + 1, 3))
                status["ot_mpc"]["fallback"] = "hold"
        return path, vel

    def _path_shifted_to(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """OT-MPC's last good path and its velocity (N+1, 3), resampled at its dt from ``t`` on."""
        t0, p0, v0 = self._path
        N, dt = self.ot_mpc.n, self.ot_mpc.dt_s
        return resample_rows(p0, t0, dt, t, N + 1, dt), resample_rows(v0, t0, dt, t, N + 1, dt)

    def _planned_views(self, t: float, view0: np.ndarray, path: np.ndarray, obj: np.ndarray, status: dict):
        """View sequence c_k* (N+1, 3) for k = 0..N at SL-MPC's dt (``path``, ``obj`` at that dt too): the
        newest plan of :meth:`plan_views`, shifted by the time since it was requested; looking at the object
        until the first plan and at stages beyond the plan's end. Requests a new plan every
        1 / ``runtime.view_planner_rate_hz``.

        (Beyond its end a plan's last view was held: with the view planner's slot deferred for ~1 s on a busy
        machine, the camera stopped turning while OT-MPC orbited the object at 1.25 rad/s, and lost it; the
        object was in the image 50 % of a 10 s `fly`, against 96 %.)"""
        N, dt = self.low_level.N, self.low_level.dt_s
        if self._view_asked_t is None or t - self._view_asked_t >= self.plan_period_s - 1e-9:
            self._view_request = (t, np.array(view0, float), np.array(path, float), np.array(obj, float),
                                  self._features_w_m)  # fmt: skip
            self._view_asked_t = t
        if self._view_done:
            status["view_planned"], self._view_done = True, False
        status["view_planner"] = dict(self._view_info)
        if self._views is None:
            return _unit_rows(obj - path)
        t0, views = self._views
        out = _unit_rows(resample_rows(views, t0, dt, t, N + 1, dt))
        beyond = t + np.arange(N + 1) * dt > t0 + (views.shape[0] - 1) * dt + 1e-9
        if np.any(beyond):
            out[beyond] = _unit_rows(obj - path)[beyond]
        return out

    def set_view_rate_hz(self, rate_hz: float) -> None:
        """Ask for view plans at ``rate_hz`` from now on (the overload policy slows it; the views in between
        are the last plan, shifted)."""
        self.plan_period_s = 1.0 / rate_hz

    def set_ot_mpc_every(self, n: int) -> None:
        """Solve OT-MPC on every ``n``-th cycle from now on (1: every cycle; the overload policy sheds it); the
        cycles in between fly its last good path shifted to their time, while that is younger than one of its
        stages (0.1 s)."""
        self.ot_mpc_every = max(1, int(n))

    @property
    def view_request_pending(self) -> bool:
        return self._view_request is not None

    def plan_views(self) -> bool:
        """Plan the pending view request (the view planner's own slot: call it between control cycles, from
        the thread that runs :meth:`step`). False when nothing was pending."""
        req, self._view_request = self._view_request, None
        if req is None:
            return False
        t, view0, path, obj, feats = req
        try:
            seq = self.view_planner.plan(view0, path[1:], feats, obj[1:])
            # a plan cut short by its time budget without a full branch (a slow machine) is not flown: the camera
            # looks at the object from the path of each cycle (the object first); one that searched its samples
            # and found no branch meeting (15) (few features) is flown, its views the most informative it found
            flown = seq.feasible or not seq.timed_out
            self._views = (t, np.vstack([view0 / np.linalg.norm(view0), seq.views_w])) if flown else None
            self._counts["view_plans"] += 1
            self._counts["view_infeasible"] += not seq.feasible
            self._view_info = {"feasible": bool(seq.feasible), "timed_out": bool(seq.timed_out),
                               "samples": int(seq.samples), "min_trace": _f(np.min(seq.traces)),
                               "features": int(len(feats)),
                               "elapsed_ms": _f(seq.elapsed_s * 1e3)}  # fmt: skip
        except ValueError as exc:  # degenerate input: look at the object
            self._view_info = {"error": str(exc)}
            self._views = (t, _unit_rows(obj - path))
        self._view_done = True
        return True

    def _on_mode_change(self, mode: str) -> None:
        self._hold = None
        self._views = self._view_request = self._view_asked_t = None
        if mode == "track":
            self.ot_mpc.reset()

    def _search(self, t: float, nav: NavState, yaw: float, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hold: brake at ``HOLD_BRAKE_M_S2`` from the velocity the search began with, then stay where that stops
        the vehicle; the camera looks at the last estimate (lost), then nearly straight down for ``NADIR_LOOK_S``,
        then sweeps its azimuth at the elevation of a ground point ``d_mid`` away from the stop. A lost object's
        sweep starts half the horizontal field of view ahead of the extrapolated estimate in the object's
        direction of motion, so that the first view covers the estimate and the stretch ahead of it (the
        extrapolation lags an object whose velocity it had not yet learned: in a CI run the object, just
        started, was 40 deg ahead, and a sweep from the estimate turned the long way round to it).

        The lost object's look target is the predictor's constant-velocity extrapolation at the height where it
        was last seen (its vertical speed, from depth noise, is not extrapolated). The sweep turns against the
        object's last bearing rate about the hold, so that it meets an object circling the vehicle within
        2 pi / (``SEARCH_SWEEP_RAD_S`` + its rate), however fast it circles. Returns the hold path, its
        velocity and the look target, (N+1, 3) each at the low level's dt; heights within OT-MPC's bounds.
        """
        oc = self.ot_mpc.cfg
        N, dt = self.low_level.N, self.low_level.dt_s
        lost = mode == "lost" and self.predictor.initialized
        if lost and (self._hold is None or t - self._hold[0] <= LOST_LOOK_S):
            self._lost_target = self.predictor.position_w_m  # constant-velocity extrapolation since the last sighting
            self._lost_target[2] = self.filter.position_w_m[2]
        if self._hold is None:
            v = np.asarray(nav.v_w_m_s, float)
            v = v if np.all(np.isfinite(v)) else np.zeros(3)
            sweep = 1.0
            if lost:
                r, vo = self.predictor.position_w_m[:2] - nav.p_w_m[:2], self.predictor.velocity_w_m_s[:2]
                sweep = -1.0 if r[0] * vo[1] - r[1] * vo[0] > 0.0 else 1.0  # against its bearing rate
            self._hold = (t, nav.p_w_m.copy(), v, yaw, sweep)
        t0, p0, v0, az0, sweep = self._hold
        tau = t + np.arange(N + 1) * dt - t0
        speed = float(np.linalg.norm(v0))
        t_stop = speed / HOLD_BRAKE_M_S2
        tb = np.clip(tau, 0.0, t_stop)[:, None]
        a = v0 / t_stop if t_stop > 0.0 else np.zeros(3)  # the deceleration, along the velocity
        path = p0 + v0 * tb - 0.5 * a * tb**2
        path_vel = np.where(tau[:, None] < t_stop, v0 - a * tb, 0.0)
        path[:, 2] = np.clip(path[:, 2], oc.z_min_m, oc.z_max_m)
        hold = p0 + 0.5 * v0 * t_stop  # where the braking stops it: the sweep's centre
        if mode == "lost" and self._lost_target is not None:  # the sweep starts ahead of the extrapolated estimate
            d = self._lost_target[:2] - hold[:2]
            az0 = math.atan2(d[1], d[0]) - sweep * self.half_hfov_rad
        look = tau - (LOST_LOOK_S if mode == "lost" else 0.0)
        az = az0 + sweep * SEARCH_SWEEP_RAD_S * np.maximum(look - NADIR_LOOK_S, 0.0)
        r = np.where((look >= 0.0) & (look < NADIR_LOOK_S), NADIR_OFFSET_M, self.d_mid_m)
        target = np.column_stack([hold[0] + r * np.cos(az), hold[1] + r * np.sin(az),
                                  np.full(N + 1, SEARCH_TARGET_Z_M)])  # fmt: skip
        if mode == "lost" and self._lost_target is not None:
            target[look <= 0.0] = self._lost_target
        return path, path_vel, target

    # ------------------------------------------------------------------ status
    def _status(self, status: dict) -> dict:
        f = self.filter
        obj = {"seen": bool(f.initialized), "lost": bool(f.lost), "time_since_update_s": _f(f.time_since_update_s)}
        if f.initialized:
            obj["p_w_m"] = _lst(f.position_w_m)
            obj["tr_p_m2"] = _f(np.trace(f.cov_w_m2))
        if self.predictor.initialized:
            obj["p_pred_w_m"] = _lst(self.predictor.position_w_m)
            obj["v_w_m_s"] = _lst(self.predictor.velocity_w_m_s)
        status["object"] = obj
        vo = self._vo_est
        status["vo"] = None if vo is None else {
            "t_s": _f(vo.t_s), "lost": bool(vo.lost), "quality_pct": int(vo.quality_pct),
            "n_inliers": int(vo.n_inliers),
            "p_w_m": _lst(vo.p_w_m), "pos_std_m": _f(math.sqrt(max(np.linalg.eigvalsh(vo.cov_6[:3, :3])[-1], 0.0))),
            "reset_counter": int(vo.reset_counter), "coast_s": _f(vo.coast_s),
        }  # fmt: skip
        status["feature_map_size"] = len(self._features_w_m)
        status["supervisor"] = self.supervisor.counts.as_dict()
        status["counts"] = dict(self._counts)
        return status


def _plan_status(res: PlanResult) -> dict:
    out = {"status": res.status.value, "solve_ms": _f(res.solve_time_s * 1e3), "iterations": int(res.iterations),
           "message": res.message if res.status is not PlanStatus.OK else ""}  # fmt: skip
    if "elastic_violation" in res.extras:  # an elastic QP step: the state bounds' slack sum
        out["elastic_violation"] = _f(res.extras["elastic_violation"])
    return out
