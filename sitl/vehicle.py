"""``SimVehicle``: physics + gimbal + IMU + PX4-like autopilot as one in-process object (ENU/FLU).

The same object sits behind the MAVLink server and can be flown in-process without MAVLink:

    v = SimVehicle(load_airframe(), rng=np.random.default_rng(0), start_pos_w_m=(0, 0, 1.5), in_air=True)
    v.set_attitude_target(q_wb, thrust)      # offboard setpoint (proof of life + target)
    v.set_mode("OFFBOARD")                   # accepted once a setpoint arrived within 0.5 s
    v.step(0.01)                             # advance 10 ms (RK4 at the airframe's physics rate)

Attitude estimate: with ``attitude_error`` (a ``sitl.camera_errors.AttitudeErrorProcess``) the
autopilot's attitude estimate is ``R_wb_est = Exp(d) R_wb`` (d a slowly varying world-frame rotation
vector, stepped at the autopilot rate); the autopilot controls on that estimate (as PX4 does on its
EKF) and the MAVLink server reports it, while ``q_wb`` / ``R_wb`` / ``R_w_c`` stay the TRUE state (for
the renderer and ground truth). Without it the estimate is the true attitude, bit for bit.

Time is the vehicle's own simulated clock ``t_s``; ``step(dt_s)`` advances it by whole physics steps
(dt_s is rounded to a multiple of the physics step; the remainder is carried over). The autopilot and
the gimbal run at half the physics rate (250 Hz for 500 Hz physics, PX4 SITL's IMU rate).
"""

from __future__ import annotations

import math

import numpy as np

from sitl.airframe import Airframe, load_airframe
from sitl.autopilot import Autopilot, CommandResult
from sitl.camera_errors import AttitudeErrorProcess, so3_log
from sitl.dynamics import QuadrotorDynamics
from sitl.gimbal import Gimbal, camera_rotation_body
from sitl.imu import Imu, ImuSample
from sitl.rotations import matrix_to_quat, quat_to_rot

CONTROL_DIVIDER = 2  # autopilot + gimbal run every CONTROL_DIVIDER physics steps


class SimVehicle:
    """A simulated multirotor with its autopilot. All inputs and outputs in world ENU / body FLU."""

    def __init__(
        self,
        airframe: Airframe | None = None,
        *,
        rng: np.random.Generator | None = None,
        start_pos_w_m=(0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
        in_air: bool = False,
        gimbal_angles_rad=None,
        attitude_error: AttitudeErrorProcess | None = None,
    ) -> None:
        """``in_air=True`` starts armed and hovering in AUTO.LOITER at ``start_pos_w_m`` (z must be above the
        ground clearance), rotors at hover speed, home on the ground below; otherwise disarmed on the
        ground below ``start_pos_w_m`` (z raised to the ground clearance). ``attitude_error``: the error
        process of the autopilot's attitude estimate (None = the estimate is exact)."""
        self.af = airframe if airframe is not None else load_airframe()
        if in_air and not start_pos_w_m[2] > self.af.ground_clearance_m + 1e-3:
            raise ValueError(f"in_air needs a start z above {self.af.ground_clearance_m} m, got {start_pos_w_m[2]}")
        self.attitude_error = attitude_error
        self.dyn = QuadrotorDynamics(self.af)
        self.physics_dt_s = self.af.physics_dt_s
        self.t_s = 0.0
        self._carry_s = 0.0
        self._n_steps = 0
        hover_omega = math.sqrt(self.af.weight_n / self.af.n_rotors / self.af.kf_n_s2_rad2)
        self.x = self.dyn.initial_state(start_pos_w_m, start_yaw_rad, hover_omega if in_air else 0.0)
        self._v_prev = self.x[7:10].copy()
        self.gimbal = Gimbal(self.af.gimbal, gimbal_angles_rad)
        self.imu = Imu(self.af.imu, rng if rng is not None else np.random.default_rng(0), self.af.gravity_m_s2)
        self.autopilot = Autopilot(self.af, home_pos_w_m=self.x[:3].copy())
        self.autopilot.step(0.0, self._x_est(), self.dyn.in_contact(self.x), self.control_dt_s)
        if in_air:
            ap = self.autopilot
            ap.landed = False
            ap.arm(force=True)
            ap._has_flown = True
            ap.home_pos_w_m = np.array([self.x[0], self.x[1], self.af.ground_clearance_m])
            ap.set_mode("AUTO.LOITER")
            ap.step(0.0, self._x_est(), False, self.control_dt_s)
        self._rotor_cmd = self.autopilot.last_rotor_cmd_rad_s.copy()

    @property
    def control_dt_s(self) -> float:
        return CONTROL_DIVIDER * self.physics_dt_s

    # ------------------------------------------------------------------ state (ENU / FLU)
    @property
    def pos_w_m(self) -> np.ndarray:
        return self.x[0:3].copy()

    @property
    def q_wb(self) -> np.ndarray:
        return self.x[3:7].copy()

    @property
    def R_wb(self) -> np.ndarray:
        return quat_to_rot(self.x[3:7])

    @property
    def vel_w_m_s(self) -> np.ndarray:
        return self.x[7:10].copy()

    @property
    def omega_b_rad_s(self) -> np.ndarray:
        return self.x[10:13].copy()

    @property
    def rotor_omega_rad_s(self) -> np.ndarray:
        return self.x[13:].copy()

    @property
    def rigid_body_state(self) -> np.ndarray:
        """[p_w(3), q_wb(4), v_w(3), omega_b(3)], the layout of ``dynamics.rigid_body_step``."""
        return self.x[:13].copy()

    @property
    def gimbal_angles_rad(self) -> np.ndarray:
        return self.gimbal.theta_rad.copy()

    @property
    def gimbal_rates_rad_s(self) -> np.ndarray:
        return self.gimbal.rate_rad_s.copy()

    @property
    def R_w_c(self) -> np.ndarray:
        """Camera-to-world rotation, eq. (2): R_w_b R_b_c(theta)."""
        return self.gimbal.R_w_c(self.R_wb)

    @property
    def omega_c_rad_s(self) -> np.ndarray:
        """Angular velocity of the camera frame C in C (rad/s): the body rate plus the gimbal joints' rates."""
        g = self.gimbal
        R_b_c = g.R_b_c()
        eps = 1e-4
        R_b_c2 = camera_rotation_body(g.theta_rad + eps * g.rate_rad_s, g.axes)
        return R_b_c.T @ self.x[10:13] + so3_log(R_b_c.T @ R_b_c2) / eps

    @property
    def cam_pos_w_m(self) -> np.ndarray:
        """Camera position, eq. (2): the body position."""
        return self.pos_w_m

    # ------------------------------------------------------------------ the autopilot's attitude estimate
    @property
    def R_err_w(self) -> np.ndarray:
        """Error rotation of the attitude estimate (world frame): R_wb_est = R_err_w @ R_wb; identity when exact."""
        return np.eye(3) if self.attitude_error is None else self.attitude_error.R_err_w()

    @property
    def attitude_error_w_rad(self) -> np.ndarray:
        """The estimate's error as a world-frame rotation vector (rad; x, y tilt, z heading); zeros when exact."""
        return np.zeros(3) if self.attitude_error is None else self.attitude_error.d_w_rad.copy()

    @property
    def q_wb_est(self) -> np.ndarray:
        """The autopilot's attitude estimate (ENU/FLU, w x y z), as reported over MAVLink."""
        if self.attitude_error is None:
            return self.q_wb
        q = matrix_to_quat(self.R_wb_est)
        return -q if q[0] < 0 else q

    @property
    def R_wb_est(self) -> np.ndarray:
        return self.R_err_w @ self.R_wb

    @property
    def R_w_c_est(self) -> np.ndarray:
        """The camera rotation a companion computes from the attitude estimate and the gimbal angles."""
        return self.gimbal.R_w_c(self.R_wb_est)

    def _x_est(self) -> np.ndarray:
        """The state the autopilot sees: the true one with the attitude estimate in place of q."""
        if self.attitude_error is None:
            return self.x
        x = self.x.copy()
        x[3:7] = self.q_wb_est
        return x

    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    @property
    def mode(self) -> str:
        return self.autopilot.mode

    @property
    def landed(self) -> bool:
        return self.autopilot.landed

    @property
    def in_contact(self) -> bool:
        return self.dyn.in_contact(self.x)

    @property
    def accel_w_m_s2(self) -> np.ndarray:
        """World acceleration over the last physics step (m/s^2)."""
        return (self.x[7:10] - self._v_prev) / self.physics_dt_s

    def read_imu(self) -> ImuSample:
        """A noisy IMU reading now (body FLU). Noise per reading as at the IMU's rate; biases walk with time."""
        return self.imu.sample(self.t_s, self.R_wb, self.accel_w_m_s2, self.x[10:13])

    # ------------------------------------------------------------------ commands
    def arm(self) -> CommandResult:
        return self.autopilot.arm()

    def disarm(self, force: bool = False) -> CommandResult:
        return self.autopilot.disarm(force)

    def takeoff(self, altitude_rel_home_m: float | None = None) -> CommandResult:
        return self.autopilot.takeoff(altitude_rel_home_m)

    def land(self) -> CommandResult:
        return self.autopilot.land()

    def set_mode(self, mode: str) -> CommandResult:
        """One of ``autopilot.MODES``: POSCTL, OFFBOARD, AUTO.TAKEOFF, AUTO.LOITER, AUTO.LAND."""
        return self.autopilot.set_mode(mode)

    def set_trajectory_target(
        self, pos_w_m=None, vel_w_m_s=None, acc_w_m_s2=None,
        yaw_rad: float | None = None, yaw_rate_rad_s: float | None = None,
    ) -> bool:  # fmt: skip
        """Offboard trajectory setpoint in world ENU (m, m/s, m/s^2; yaw rad from east, yaw rate rad/s
        about +z; None = not set), tracked by the position and velocity loops. False if rejected."""
        return self.autopilot.set_trajectory_setpoint(self.t_s, pos_w_m, vel_w_m_s, acc_w_m_s2, yaw_rad, yaw_rate_rad_s)

    def set_attitude_target(self, q_wb, thrust: float, yaw_rate_ff_rad_s: float = 0.0) -> bool:
        """Offboard attitude setpoint: q_wb (ENU/FLU, w x y z) + normalized thrust 0..1 (collective thrust
        = thrust * max_thrust_n, max_thrust_n = m g / hover_thrust). False if rejected as invalid."""
        return self.autopilot.set_attitude_setpoint(self.t_s, q_wb, thrust, yaw_rate_ff_rad_s)

    def set_rate_target(self, omega_b_rad_s, thrust: float) -> bool:
        """Offboard body-rate setpoint: FLU rad/s + normalized thrust 0..1. False if rejected as invalid."""
        return self.autopilot.set_rate_setpoint(self.t_s, omega_b_rad_s, thrust)

    def set_wrench_target(self, thrust_n: float, moment_body_n_m) -> bool:
        """Offboard collective thrust (N, along body +z) + body moment (N m, FLU) straight to the mixer (the
        inputs f_u, M_u of eq. (1)); realized by the rotors with their lag and limits. False if invalid."""
        return self.autopilot.set_wrench_setpoint(self.t_s, thrust_n, moment_body_n_m)

    def set_gimbal_angles(self, theta_rad) -> None:
        """Joint angle targets (rad, joints from the body outward; NaN = leave), clipped to the limits."""
        self.gimbal.set_angle_target(theta_rad)

    def set_gimbal_rates(self, rate_rad_s) -> None:
        """Joint rate targets (rad/s; NaN = leave), clipped to the rate limits."""
        self.gimbal.set_rate_target(rate_rad_s)

    # ------------------------------------------------------------------ time
    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` (whole physics steps; a remainder carries over)."""
        if not math.isfinite(dt_s) or dt_s < 0:
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        h = self.physics_dt_s
        total = self._carry_s + dt_s
        n = int(total / h + 1e-9)
        self._carry_s = total - n * h
        for _ in range(n):
            self._physics_step(h)

    def _physics_step(self, h: float) -> None:
        if self._n_steps % CONTROL_DIVIDER == 0:
            if self.attitude_error is not None and self._n_steps > 0:
                self.attitude_error.step(self.control_dt_s)
            self._rotor_cmd = self.autopilot.step(self.t_s, self._x_est(), self.dyn.in_contact(self.x),
                                                  self.control_dt_s)  # fmt: skip
            self.gimbal.step(self.control_dt_s)
        self._v_prev = self.x[7:10]  # a view of the old state array (dyn.step returns a new one)
        self.x = self.dyn.step(self.x, self._rotor_cmd, h)
        self._n_steps += 1
        self.t_s = self._n_steps * h
