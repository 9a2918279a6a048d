"""PX4-like autopilot logic, pure and clocked by the caller (time and dt are arguments).

Frames: world ENU, body FLU (the MAVLink side converts NED/FRD). The autopilot uses the simulator's
true state as its position/attitude source, as if it had a perfect estimator.

- Arming: accepted on the ground; disarming on the ground, or in the air only when forced.
  Auto-disarm after ``COM_DISARM_LAND`` s landed after a flight, or ``COM_DISARM_PRFLT`` s armed
  without taking off (<= 0 disables either).
- Modes (PX4 custom_mode, main mode in bits 16-23, sub mode in 24-31): POSCTL (hold the position
  where it was entered: no RC sticks), OFFBOARD, AUTO.TAKEOFF (climb at ``MPC_TKO_SPEED`` to
  ``MIS_TAKEOFF_ALT`` above home, then AUTO.LOITER), AUTO.LOITER (hold), AUTO.LAND (descend at
  ``MPC_LAND_SPEED``, then disarm).
- Offboard: entry only while a setpoint stream is alive (last setpoint at most 0.5 s old, i.e.
  >= 2 Hz); setpoints count as proof of life in every mode but drive the controllers only in
  OFFBOARD. No setpoint for longer than ``COM_OF_LOSS_T`` s -> ``COM_OBL_RC_ACT``: 0 position
  (POSCTL hold), 4 land, 5 hold (AUTO.LOITER), 6/7 disarm; 1 altitude, 2 stabilized and 3 return
  are not modelled and hold position (POSCTL) instead.
- Offboard setpoints: trajectory (position, velocity or both, with optional acceleration feed-forward,
  yaw or yaw rate: PX4's trajectory setpoint, tracked by the position and velocity loops), attitude +
  thrust, body rates + thrust, or (in-process only, like PX4's thrust-and-torque offboard) collective
  thrust + body moment straight to the mixer. Any kind counts as proof of life.
- Controllers: position P -> velocity PID -> thrust vector (tilt-limited, thrust normalized with
  ``MPC_THR_HOVER``) -> attitude P on the quaternion error -> rate PID with gyroscopic feed-forward
  -> mixer (roll/pitch first, then thrust, then yaw) -> rotor speeds. Normalized thrust t maps to
  collective thrust t * max_thrust (linear model, PX4 THR_MDL_FAC = 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sitl.airframe import Airframe
from sitl.rotations import quat_to_rot


class CommandResult(IntEnum):
    """Same values as MAVLink's MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(IntEnum):
    """Same values as MAVLink's MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


PX4_MAIN_MODES = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB_MODES = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
#: Modes this autopilot flies: name -> (main mode, sub mode).
MODES = {
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.LAND": (4, 6),
}


def px4_custom_mode(mode: str) -> int:
    """HEARTBEAT custom_mode of a mode name: main << 16 | sub << 24."""
    main, sub = MODES[mode]
    return (main << 16) | (sub << 24)


def mode_from_main_sub(main: int, sub: int) -> str | None:
    """The mode name of a (main, sub) pair, or None if not supported. POSCTL's sub mode is ignored."""
    for name, (m, s) in MODES.items():
        if m == main and (m != PX4_MAIN_MODES["AUTO"] or s == sub):
            return name
    return None


#: Parameters (PX4 names and units): name -> (default, type "f" REAL32 or "i" INT32, min, max). Values
#: outside [min, max] are refused. Defaults that depend on the airframe (MPC_THR_HOVER, the attitude
#: gains and rate limits) are filled in by the Autopilot.
PARAM_DEFAULTS: dict[str, tuple[float, str, float, float]] = {
    "MIS_TAKEOFF_ALT": (2.5, "f", 0.1, 80.0),  # m above home
    "MPC_TKO_SPEED": (1.5, "f", 0.1, 5.0),  # m/s
    "MPC_LAND_SPEED": (0.7, "f", 0.1, 3.0),  # m/s
    "MPC_THR_HOVER": (0.5, "f", 0.1, 0.8),  # normalized thrust
    "MPC_THR_MIN": (0.12, "f", 0.05, 0.5),  # normalized thrust
    "MPC_THR_MAX": (1.0, "f", 0.5, 1.0),  # normalized thrust
    "MPC_XY_VEL_MAX": (12.0, "f", 0.5, 20.0),  # m/s
    "MPC_Z_VEL_MAX_UP": (3.0, "f", 0.5, 8.0),  # m/s
    "MPC_Z_VEL_MAX_DN": (1.5, "f", 0.5, 4.0),  # m/s
    "COM_OF_LOSS_T": (0.5, "f", 0.0, 60.0),  # s (PX4 1.14+: 1.0; older PX4 and this SITL: 0.5)
    "COM_OBL_RC_ACT": (0, "i", 0, 7),  # 0 position, 1 altitude, 2 stabilized, 3 return, 4 land, 5 hold, 6/7 off
    "COM_DISARM_LAND": (2.0, "f", -1.0, 20.0),  # s, <= 0 disables
    "COM_DISARM_PRFLT": (10.0, "f", -1.0, 30.0),  # s, <= 0 disables
    "MC_ROLL_P": (6.5, "f", 0.0, 12.0),  # 1/s
    "MC_PITCH_P": (6.5, "f", 0.0, 12.0),  # 1/s
    "MC_YAW_P": (2.8, "f", 0.0, 5.0),  # 1/s
    "MC_ROLLRATE_MAX": (220.0, "f", 0.0, 1800.0),  # deg/s
    "MC_PITCHRATE_MAX": (220.0, "f", 0.0, 1800.0),  # deg/s
    "MC_YAWRATE_MAX": (200.0, "f", 0.0, 1800.0),  # deg/s
    "MNT_MODE_IN": (4, "i", 4, 4),  # gimbal input: MAVLink gimbal protocol v2 (the only one simulated)
    "MNT_MODE_OUT": (2, "i", 2, 2),  # gimbal output: MAVLink gimbal protocol v2
    "MAV_SYS_ID": (1, "i", 1, 255),  # the server's sysid; a new value takes effect on restart (as in PX4)
    "MAV_TYPE": (2, "i", 2, 2),  # quadrotor
    "SYS_AUTOSTART": (4001, "i", 4001, 4001),  # generic quadcopter
}

VERTICAL_ACCEL_M_S2 = 2.0  # m/s^2, acceleration limit of the takeoff trajectory
OFFBOARD_STREAM_MIN_AGE_S = 0.5  # s, a setpoint this recent means the stream is alive (>= 2 Hz)
LAND_DETECT_TIME_S = 0.3  # s in contact before the vehicle counts as landed
FORCE_DISARM_MAGIC = 21196.0
#: Largest accepted |component| of a trajectory setpoint: position m, velocity m/s, acceleration m/s^2,
#: yaw rate rad/s (larger values are refused as absurd, not clipped).
TRAJECTORY_BOUNDS = (1.0e5, 100.0, 100.0, 20.0)


@dataclass
class TrajectorySetpoint:
    """Offboard trajectory target (world ENU), like PX4's trajectory_setpoint; None = not set.

    ``pos_w_m`` (m) and/or ``vel_w_m_s`` (m/s; with a position, a feed-forward added to the position
    loop's output), ``acc_w_m_s2`` (m/s^2, feed-forward only), ``yaw_rad`` (ENU, from east,
    counter-clockwise) and/or ``yaw_rate_rad_s`` (about world z, up). With neither yaw nor yaw rate the
    heading is held; with a yaw rate only, the heading setpoint integrates it.
    """

    pos_w_m: np.ndarray | None = None
    vel_w_m_s: np.ndarray | None = None
    acc_w_m_s2: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass
class AttitudeSetpoint:
    """Offboard attitude target: q_wb (ENU/FLU, w x y z) + normalized thrust, optional yaw-rate feed-forward."""

    q_wb: np.ndarray
    thrust: float
    yaw_rate_ff_rad_s: float = 0.0


@dataclass
class RateSetpoint:
    """Offboard body-rate target: omega_b (FLU, rad/s) + normalized thrust."""

    omega_b_rad_s: np.ndarray
    thrust: float


@dataclass
class WrenchSetpoint:
    """Offboard thrust + torque target (PX4's thrust-and-torque offboard): collective thrust (N) and body
    moment (N m, FLU) go straight to the mixer, bypassing the attitude and rate loops."""

    thrust_n: float
    moment_b_n_m: np.ndarray


def _yaw_of(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _quat_conj_mul(a, b) -> tuple:
    """conj(a) * b."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return (
        a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3,
        a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2,
        a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1,
        a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0,
    )


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Shepperd's method (w >= 0)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return -q if q[0] < 0 else q


class Autopilot:
    """Modes, arming, offboard logic and the cascaded controllers of one vehicle."""

    def __init__(self, airframe: Airframe, home_pos_w_m=(0.0, 0.0, 0.0)) -> None:
        self.af = airframe
        c = airframe.controller
        self.params: dict[str, float] = {k: d[0] for k, d in PARAM_DEFAULTS.items()}
        self.params["MPC_THR_HOVER"] = float(round(airframe.hover_thrust, 4))
        self.params["MC_ROLL_P"], self.params["MC_PITCH_P"], self.params["MC_YAW_P"] = c.att_p
        self.params["MC_ROLLRATE_MAX"], self.params["MC_PITCHRATE_MAX"], self.params["MC_YAWRATE_MAX"] = (
            math.degrees(r) for r in c.rate_max_rad_s
        )
        self.J = np.array(airframe.inertia_diag_kg_m2)
        A_inv = np.linalg.pinv(airframe.allocation)  # rotor thrusts from [T, Mx, My, Mz]
        self._ainv_f = A_inv[:, 0].tolist()
        self._ainv_rp = A_inv[:, 1:3].tolist()
        self._ainv_yaw = A_inv[:, 3].tolist()
        self.rotor_thrust_min_n = airframe.kf_n_s2_rad2 * airframe.omega_idle_rad_s**2
        self.rotor_thrust_max_n = airframe.rotor_thrust_max_n
        self.armed = False
        self.mode = "POSCTL"
        self.landed = True
        self.landed_state = LandedState.ON_GROUND
        self.home_pos_w_m = np.array(home_pos_w_m, dtype=float)
        self.setpoint: TrajectorySetpoint | AttitudeSetpoint | RateSetpoint | WrenchSetpoint | None = None
        self.last_setpoint_t_s = -math.inf
        self.failsafe_count = 0
        self.event_count = 0
        self.events: list[tuple[float, str]] = []  # (t_s, message), for logs and STATUSTEXT
        self._x = None
        self._t = 0.0
        self._hold_pos = self.home_pos_w_m.copy()
        self._hold_yaw = 0.0
        self._sp_pos = self._hold_pos.copy()  # moving position setpoint (takeoff / land)
        self._sp_vel_z = 0.0
        self._contact_since = 0.0
        self._armed_since = 0.0
        self._landed_since = 0.0
        self._has_flown = False
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._prev_omega = [0.0, 0.0, 0.0]
        self._prev_vel = (0.0, 0.0, 0.0)
        self.last_rotor_cmd_rad_s = np.zeros(airframe.n_rotors)
        self.last_thrust_sp = 0.0
        self.last_q_sp = np.array([1.0, 0.0, 0.0, 0.0])
        self.last_rate_sp = (0.0, 0.0, 0.0)

    # ---------------------------------------------------------------- parameters
    def param_type(self, name: str) -> str | None:
        d = PARAM_DEFAULTS.get(name)
        return None if d is None else d[1]

    def set_param(self, name: str, value: float) -> bool:
        """Set a known parameter (int params take the value rounded). False (unchanged) for an unknown
        name or a value that is not finite or outside the parameter's range."""
        d = PARAM_DEFAULTS.get(name)
        if d is None or not math.isfinite(value) or not d[2] <= value <= d[3]:
            return False
        t = d[1]
        self.params[name] = int(value) if t == "i" else float(value)
        return True

    # ---------------------------------------------------------------- status
    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.mode)

    @property
    def offboard_stream_alive(self) -> bool:
        return self._t - self.last_setpoint_t_s <= OFFBOARD_STREAM_MIN_AGE_S

    def _event(self, msg: str) -> None:
        self.events.append((self._t, msg))
        self.event_count += 1
        del self.events[:-50]

    # ---------------------------------------------------------------- commands
    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not self.landed and not force:
            return CommandResult.DENIED
        if self.mode == "OFFBOARD" and not self.offboard_stream_alive:
            return CommandResult.DENIED
        self.armed = True
        self._armed_since = self._t
        self._has_flown = False
        if self._x is not None:
            self.home_pos_w_m = np.array(self._x[:3], dtype=float)
        self._enter_hold()
        self._event("armed")
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not self.landed and not force:
            return CommandResult.DENIED
        self._disarm("disarmed")
        return CommandResult.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        if self.mode in ("AUTO.TAKEOFF", "AUTO.LAND"):
            self.mode = "AUTO.LOITER"
        self._event(why)

    def takeoff(self, altitude_rel_home_m: float | None = None) -> CommandResult:
        """AUTO.TAKEOFF to ``altitude_rel_home_m`` (default MIS_TAKEOFF_ALT) above home."""
        if not self.armed:
            return CommandResult.DENIED
        alt = self.params["MIS_TAKEOFF_ALT"] if altitude_rel_home_m is None else float(altitude_rel_home_m)
        lo, hi = PARAM_DEFAULTS["MIS_TAKEOFF_ALT"][2:]
        if not math.isfinite(alt) or not lo <= alt <= hi:
            return CommandResult.DENIED
        p = self._pos()
        self.mode = "AUTO.TAKEOFF"
        self._hold_pos = np.array([p[0], p[1], self.home_pos_w_m[2] + alt])
        self._hold_yaw = self._yaw()
        self._sp_pos = p.copy()
        self._sp_vel_z = float(self._x[9]) if self._x is not None else 0.0
        self._event(f"takeoff to {alt:.2f} m")
        return CommandResult.ACCEPTED

    def land(self) -> CommandResult:
        self.mode = "AUTO.LAND"
        p = self._pos()
        self._hold_pos = p.copy()
        self._hold_yaw = self._yaw()
        self._sp_pos = p.copy()
        self._event("landing")
        return CommandResult.ACCEPTED

    def set_mode(self, mode: str) -> CommandResult:
        if mode not in MODES:
            return CommandResult.UNSUPPORTED
        if mode == self.mode:
            return CommandResult.ACCEPTED
        if mode == "OFFBOARD":
            if not self.offboard_stream_alive:
                return CommandResult.DENIED
            self.mode = mode
            self._rate_int = [0.0, 0.0, 0.0]
            self._enter_hold()  # the heading a trajectory setpoint without yaw keeps
        elif mode == "AUTO.TAKEOFF":
            return self.takeoff()
        elif mode == "AUTO.LAND":
            return self.land()
        else:
            self.mode = mode
            self._enter_hold()
        self._event(f"mode {mode}")
        return CommandResult.ACCEPTED

    def reboot(self) -> None:
        """The ``autopilot_reboot`` fault: the commander and its MAVLink side restart while the attitude and
        position controllers keep flying (a real reboot in the air would drop the vehicle; this models the
        survivable part). Like a fresh boot: no offboard setpoint stream, the mode this autopilot boots in
        (POSCTL), here holding the position and heading at the reboot; still armed in the air, disarmed on the
        ground (PX4 boots disarmed). Parameters are kept (PX4 stores them)."""
        self.setpoint = None
        self.last_setpoint_t_s = -math.inf
        self.mode = "POSCTL"
        self._enter_hold()
        if self.armed and self.landed:
            self._disarm("disarmed by reboot")
        self._event("reboot")

    def _enter_hold(self) -> None:
        """Hold the current position and yaw, braking from the current velocity."""
        self._hold_pos = self._pos().copy()
        self._hold_yaw = self._yaw()
        self._vel_int = [0.0, 0.0, 0.0]

    def set_trajectory_setpoint(
        self, t_s: float, pos_w_m=None, vel_w_m_s=None, acc_w_m_s2=None,
        yaw_rad: float | None = None, yaw_rate_rad_s: float | None = None,
    ) -> bool:  # fmt: skip
        """Offboard trajectory target (world ENU: m, m/s, m/s^2, rad, rad/s; None = not set). Needs a
        position or a velocity (an acceleration alone is not flown). False (and ignored) if neither, or
        if a given value is not finite or beyond ``TRAJECTORY_BOUNDS``."""
        vecs = []
        for v, bound in zip((pos_w_m, vel_w_m_s, acc_w_m_s2), TRAJECTORY_BOUNDS):
            a = None if v is None else np.asarray(v, dtype=float).reshape(3)
            if a is not None and not (np.all(np.isfinite(a)) and np.max(np.abs(a)) <= bound):
                return False
            vecs.append(a)
        if vecs[0] is None and vecs[1] is None:
            return False
        for y, bound in ((yaw_rad, math.inf), (yaw_rate_rad_s, TRAJECTORY_BOUNDS[3])):
            if y is not None and not (math.isfinite(y) and abs(y) <= bound):
                return False
        if self.mode == "OFFBOARD" and not isinstance(self.setpoint, TrajectorySetpoint):
            self._enter_hold()  # from attitude / rate setpoints: keep the current heading, fresh integrators
        yaw = None if yaw_rad is None else float(yaw_rad)
        self.setpoint = TrajectorySetpoint(*vecs, yaw, None if yaw_rate_rad_s is None else float(yaw_rate_rad_s))
        self.last_setpoint_t_s = float(t_s)
        return True

    def set_attitude_setpoint(self, t_s: float, q_wb, thrust: float, yaw_rate_ff_rad_s: float = 0.0) -> bool:
        """Offboard attitude target (ENU/FLU). False (and ignored) if not finite or out of range."""
        q = np.asarray(q_wb, dtype=float).reshape(4)
        n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
        if not 0.5 < n < 1.5 or not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            return False
        if not math.isfinite(yaw_rate_ff_rad_s):
            return False
        self.setpoint = AttitudeSetpoint(q / n, float(thrust), float(yaw_rate_ff_rad_s))
        self.last_setpoint_t_s = float(t_s)
        return True

    def set_rate_setpoint(self, t_s: float, omega_b_rad_s, thrust: float) -> bool:
        """Offboard body-rate target (FLU rad/s). False (and ignored) if not finite or out of range."""
        w = np.asarray(omega_b_rad_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(w)) or np.max(np.abs(w)) > 20.0:
            return False
        if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            return False
        self.setpoint = RateSetpoint(w, float(thrust))
        self.last_setpoint_t_s = float(t_s)
        return True

    def set_wrench_setpoint(self, t_s: float, thrust_n: float, moment_b_n_m) -> bool:
        """Offboard collective thrust (N, 0..max thrust) + body moment (N m, FLU). False (ignored) if invalid."""
        m = np.asarray(moment_b_n_m, dtype=float).reshape(3)
        if not (np.all(np.isfinite(m)) and math.isfinite(thrust_n) and 0.0 <= thrust_n <= self.af.max_thrust_n):
            return False
        self.setpoint = WrenchSetpoint(float(thrust_n), m)
        self.last_setpoint_t_s = float(t_s)
        return True

    # ---------------------------------------------------------------- helpers
    def _pos(self) -> np.ndarray:
        return self.home_pos_w_m.copy() if self._x is None else np.asarray(self._x[:3], dtype=float)

    def _yaw(self) -> float:
        return 0.0 if self._x is None else _yaw_of(self._x[3:7])

    # ---------------------------------------------------------------- the loop
    def step(self, t_s: float, x: np.ndarray, in_contact: bool, dt_s: float) -> np.ndarray:
        """Run the logic and controllers once on the true state ``x``; return rotor speed commands (rad/s)."""
        self._t = float(t_s)
        self._x = x
        self._land_detector(in_contact)
        self._supervise()
        if not self.armed:
            self.last_rotor_cmd_rad_s = np.zeros(self.af.n_rotors)
            self.last_thrust_sp = 0.0
            return self.last_rotor_cmd_rad_s
        q = x[3:7]
        omega = x[10:13]
        if self.mode == "OFFBOARD" and isinstance(self.setpoint, WrenchSetpoint):
            thrust = self.setpoint.thrust_n / self.af.max_thrust_n
            self.last_thrust_sp = thrust
            self.last_rotor_cmd_rad_s = self._mix(thrust, self.setpoint.moment_b_n_m.tolist())
            return self.last_rotor_cmd_rad_s
        if self.mode == "OFFBOARD" and isinstance(self.setpoint, RateSetpoint):
            rate_sp, thrust = self.setpoint.omega_b_rad_s, self.setpoint.thrust
        else:
            if self.mode == "OFFBOARD" and isinstance(self.setpoint, AttitudeSetpoint):
                q_sp, thrust, yaw_ff = self.setpoint.q_wb, self.setpoint.thrust, self.setpoint.yaw_rate_ff_rad_s
            elif self.landed and self.mode in ("POSCTL", "AUTO.LOITER", "AUTO.LAND"):
                return self._idle()
            else:
                q_sp, thrust, yaw_ff = self._position_control(x, dt_s)
            rate_sp = self._attitude_control(q, q_sp, yaw_ff)
        if self.landed and thrust * self.af.max_thrust_n < 0.5 * self.af.weight_n:
            self._rate_int = [0.0, 0.0, 0.0]  # no integrator wind-up while sitting on the ground
            if self.mode == "OFFBOARD":
                self._vel_int = [0.0, 0.0, 0.0]  # e.g. a position setpoint on or below the ground
        moment = self._rate_control(omega, rate_sp, dt_s)
        self.last_thrust_sp = float(thrust)
        self.last_rate_sp = rate_sp
        self.last_rotor_cmd_rad_s = self._mix(thrust, moment)
        return self.last_rotor_cmd_rad_s

    def _idle(self) -> np.ndarray:
        self._rate_int = [0.0, 0.0, 0.0]
        self._vel_int = [0.0, 0.0, 0.0]
        self.last_thrust_sp = 0.0
        self.last_rotor_cmd_rad_s = np.full(self.af.n_rotors, self.af.omega_idle_rad_s)
        return self.last_rotor_cmd_rad_s

    def _land_detector(self, in_contact: bool) -> None:
        if not in_contact:
            self._contact_since = math.inf
            if self.landed and self.armed:
                self._has_flown = True
            self.landed = False
        else:
            if self._contact_since == math.inf:
                self._contact_since = self._t
            if not self.landed and self._t - self._contact_since >= LAND_DETECT_TIME_S:
                self.landed = True
                self._landed_since = self._t
                self._event("landed")
        if self.landed:
            self.landed_state = LandedState.ON_GROUND
        elif self.mode == "AUTO.TAKEOFF":
            self.landed_state = LandedState.TAKEOFF
        elif self.mode == "AUTO.LAND":
            self.landed_state = LandedState.LANDING
        else:
            self.landed_state = LandedState.IN_AIR

    def _supervise(self) -> None:
        p = self.params
        if self.mode == "OFFBOARD" and self._t - self.last_setpoint_t_s > p["COM_OF_LOSS_T"]:
            self.failsafe_count += 1
            action = int(p["COM_OBL_RC_ACT"])
            self._event(f"offboard setpoints lost, action {action}")
            if action == 4:
                self.land()
            elif action in (6, 7) and self.armed:
                self.mode = "POSCTL"
                self._disarm("offboard lost: disarmed")
            else:
                self.mode = "AUTO.LOITER" if action in (3, 5) else "POSCTL"
                self._enter_hold()
        if not self.armed:
            return
        if self.landed:
            if self._has_flown and p["COM_DISARM_LAND"] > 0 and self._t - self._landed_since >= p["COM_DISARM_LAND"]:
                self._disarm("auto-disarmed after landing")
            elif (
                not self._has_flown
                and p["COM_DISARM_PRFLT"] > 0
                and self._t - self._armed_since >= p["COM_DISARM_PRFLT"]
                and self.mode != "AUTO.TAKEOFF"
            ):
                self._disarm("auto-disarmed: no takeoff")
        if (
            self.mode == "AUTO.TAKEOFF"
            and not self.landed
            and self._sp_pos[2] == self._hold_pos[2]
            and abs(self._x[2] - self._hold_pos[2]) < 0.1
        ):
            self.mode = "AUTO.LOITER"
            self._event("takeoff complete")

    def _vertical_trajectory(self, z_target: float, speed: float, dt_s: float) -> tuple[float, float, float]:
        """Move the z setpoint towards ``z_target`` with speed and acceleration limits (trapezoid).
        Returns the setpoint's position, velocity and acceleration."""
        acc = VERTICAL_ACCEL_M_S2
        d = z_target - self._sp_pos[2]
        v_des = math.copysign(min(speed, math.sqrt(2.0 * acc * abs(d))), d)
        dv = min(max(v_des - self._sp_vel_z, -acc * dt_s), acc * dt_s)
        self._sp_vel_z += dv
        self._sp_pos[2] += self._sp_vel_z * dt_s
        if (z_target - self._sp_pos[2]) * d <= 0.0:  # passed the target
            self._sp_pos[2], self._sp_vel_z, dv = z_target, 0.0, 0.0
        return self._sp_pos[2], self._sp_vel_z, dv / dt_s if dt_s > 0 else 0.0

    def _position_control(self, x: np.ndarray, dt_s: float) -> tuple[np.ndarray, float, float]:
        """Position P -> velocity PID -> (attitude setpoint q_wb, normalized thrust, world yaw-rate
        feed-forward rad/s), on the true state. Targets: the hold / takeoff / land setpoints, or in
        OFFBOARD a TrajectorySetpoint (position and velocity feed-forward, or velocity alone)."""
        p = self.params
        c = self.af.controller
        px, py, pz, _, _, _, _, vx, vy, vz = x[:10].tolist()
        tx, ty, tz = self._hold_pos.tolist()
        ff = [0.0, 0.0, 0.0]  # velocity feed-forward, m/s
        acc_ff = [0.0, 0.0, 0.0]  # acceleration feed-forward, m/s^2
        kp, kv, ki, kd = c.pos_p, c.vel_p, c.vel_i, c.vel_d
        kp_xyz = list(kp)
        yaw_ff = 0.0
        sp = self.setpoint
        if self.mode == "OFFBOARD" and isinstance(sp, TrajectorySetpoint):
            if sp.pos_w_m is not None:
                tx, ty, tz = sp.pos_w_m.tolist()
            else:
                kp_xyz = [0.0, 0.0, 0.0]  # velocity only: no position loop
            if sp.vel_w_m_s is not None:
                ff = sp.vel_w_m_s.tolist()
            if sp.acc_w_m_s2 is not None:
                acc_ff = sp.acc_w_m_s2.tolist()
            if sp.yaw_rad is not None:
                self._hold_yaw = sp.yaw_rad
            elif sp.yaw_rate_rad_s is not None:
                self._hold_yaw = _wrap(self._hold_yaw + sp.yaw_rate_rad_s * dt_s)
            if sp.yaw_rate_rad_s is not None:
                yaw_ff = sp.yaw_rate_rad_s
        elif self.mode == "AUTO.TAKEOFF":
            tz, ff[2], acc_ff[2] = self._vertical_trajectory(self._hold_pos[2], p["MPC_TKO_SPEED"], dt_s)
        elif self.mode == "AUTO.LAND":
            tz, ff[2] = pz, -p["MPC_LAND_SPEED"]
        vsx = kp_xyz[0] * (tx - px) + ff[0]
        vsy = kp_xyz[1] * (ty - py) + ff[1]
        vsz = kp_xyz[2] * (tz - pz) + ff[2]
        vxy = math.hypot(vsx, vsy)
        if vxy > p["MPC_XY_VEL_MAX"]:
            vsx, vsy = vsx * p["MPC_XY_VEL_MAX"] / vxy, vsy * p["MPC_XY_VEL_MAX"] / vxy
        vsz = min(max(vsz, -p["MPC_Z_VEL_MAX_DN"]), p["MPC_Z_VEL_MAX_UP"])
        err = (vsx - vx, vsy - vy, vsz - vz)
        pvx, pvy, pvz = self._prev_vel
        acc_meas = ((vx - pvx) / dt_s, (vy - pvy) / dt_s, (vz - pvz) / dt_s) if dt_s > 0 else (0.0, 0.0, 0.0)
        self._prev_vel = (vx, vy, vz)
        g = self.af.gravity_m_s2
        vi = self._vel_int
        f = [kv[i] * err[i] + ki[i] * vi[i] - kd[i] * acc_meas[i] for i in range(3)]
        for i in range(3):
            vi[i] = min(max(vi[i] + err[i] * dt_s, -g), g)
        f[0], f[1] = f[0] + acc_ff[0], f[1] + acc_ff[1]
        f[2] = max(f[2] + g + acc_ff[2], 0.1 * g)  # desired specific thrust, world
        fxy = math.hypot(f[0], f[1])
        max_xy = f[2] * math.tan(c.tilt_max_rad)
        if fxy > max_xy:  # tilt limit: keep the vertical part
            f[0], f[1] = f[0] * max_xy / fxy, f[1] * max_xy / fxy
        fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        thrust = min(max(fn / g * p["MPC_THR_HOVER"], p["MPC_THR_MIN"]), p["MPC_THR_MAX"])
        z_b = (f[0] / fn, f[1] / fn, f[2] / fn)
        x_c = (math.cos(self._hold_yaw), math.sin(self._hold_yaw), 0.0)
        y_b = _unit(_cross(z_b, x_c))
        x_b = _cross(y_b, z_b)
        q_sp = _rot_to_quat(np.array([[x_b[0], y_b[0], z_b[0]], [x_b[1], y_b[1], z_b[1]], [x_b[2], y_b[2], z_b[2]]]))
        self.last_q_sp = q_sp
        return q_sp, thrust, yaw_ff

    def _attitude_control(self, q: np.ndarray, q_sp: np.ndarray, yaw_rate_ff: float) -> tuple:
        """Body rate setpoint (FLU rad/s) from the quaternion error, with world yaw-rate feed-forward."""
        p = self.params
        e0, e1, e2, e3 = _quat_conj_mul(q.tolist(), q_sp.tolist())  # error rotation in the body frame
        sgn = 2.0 if e0 >= 0.0 else -2.0
        r = [sgn * p["MC_ROLL_P"] * e1, sgn * p["MC_PITCH_P"] * e2, sgn * p["MC_YAW_P"] * e3]
        if yaw_rate_ff:
            row = quat_to_rot(q)[2, :]  # world z in body: a world yaw rate seen in the body frame
            r = [r[i] + yaw_rate_ff * row[i] for i in range(3)]
        lim = (p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"])
        return tuple(min(max(r[i], -math.radians(lim[i])), math.radians(lim[i])) for i in range(3))

    def _rate_control(self, omega: np.ndarray, rate_sp, dt_s: float) -> tuple:
        """Body moment (N m, FLU): M = J (P e + I int e - D d omega/dt) + omega x J omega."""
        c = self.af.controller
        w = omega.tolist()
        J = self.af.inertia_diag_kg_m2
        pw = self._prev_omega
        self._prev_omega = w
        ri = self._rate_int
        m = []
        for i in range(3):
            e = rate_sp[i] - w[i]
            dw = (w[i] - pw[i]) / dt_s if dt_s > 0 else 0.0
            ri[i] = min(max(ri[i] + e * dt_s, -0.5), 0.5)
            m.append(J[i] * (c.rate_p[i] * e + c.rate_i[i] * ri[i] - c.rate_d[i] * dw))
        jw = (J[0] * w[0], J[1] * w[1], J[2] * w[2])
        gyro = _cross(w, jw)
        return (m[0] + gyro[0], m[1] + gyro[1], m[2] + gyro[2])

    def _mix(self, thrust: float, moment) -> np.ndarray:
        """Rotor speeds for normalized collective thrust and body moment: roll/pitch first, then thrust, then yaw."""
        lo, hi = self.rotor_thrust_min_n, self.rotor_thrust_max_n
        f = thrust * self.af.max_thrust_n
        mx, my, mz = moment
        rp = [a1 * mx + a2 * my for a1, a2 in self._ainv_rp]
        spread = max(rp) - min(rp)
        if spread > hi - lo:
            rp = [r * (hi - lo) / spread for r in rp]
        u = [a0 * f + r for a0, r in zip(self._ainv_f, rp)]
        if max(u) > hi:
            shift = max(u) - hi
            u = [ui - shift for ui in u]
        if min(u) < lo:
            shift = lo - min(u)
            u = [ui + shift for ui in u]
        y = [a3 * mz for a3 in self._ainv_yaw]
        k = 1.0
        for ui, yi in zip(u, y):
            if yi > 0:
                k = min(k, max(hi - ui, 0.0) / yi)
            elif yi < 0:
                k = min(k, max(ui - lo, 0.0) / -yi)
        kf = self.af.kf_n_s2_rad2
        return np.array([math.sqrt(min(max(ui + k * yi, lo), hi) / kf) for ui, yi in zip(u, y)])


def _wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi) rad."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a) -> tuple:
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / n, a[1] / n, a[2] / n)


__all__ = [
    "MODES",
    "PARAM_DEFAULTS",
    "AttitudeSetpoint",
    "Autopilot",
    "CommandResult",
    "LandedState",
    "RateSetpoint",
    "TrajectorySetpoint",
    "WrenchSetpoint",
    "mode_from_main_sub",
    "px4_custom_mode",
]
