"""Whole-body CasADi model of quadrotor + gimbal: eqs. (1), (2), (16), (17).

State  x_r = [p_b (3, m, world ENU), q_wb (4, w x y z, body FLU -> world), v_b (3, m/s, world),
              omega_b (3, rad/s, body FLU), theta_g (n_g, rad), omega_g (n_g, rad/s)]   (13 + 2 n_g)
Input  u_r = [f_u (N, collective thrust along body +z), M_u (3, N m, body FLU), alpha_g (n_g, rad/s^2)]

Dynamics (1): p' = v, R' = R [omega]_x (as q' = q (x) [0, omega] / 2), m v' = -m g e3 + f_u R e3,
J omega' = -omega x J omega + M_u; the gimbal is a double integrator theta' = omega_g,
omega_g' = alpha_g (16)-(17). The discrete map is fixed-step RK4 followed by a renormalisation of
q (a smooth projection back onto the unit sphere, so the linearisation stays consistent).

The camera view (2) is c = R_wb R_C^b(theta) e1 with R_C^b = R_1(theta_1) R_2(theta_2) ...
(``tilt`` about +y, positive looks down; ``pan`` about +z), as ``geometry.gimbal_rotation``.
This module is the one definition of the model; SL-MPC, PAMPC and the tests share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..config.schema import GimbalConfig, VehicleConfig


@dataclass(frozen=True)
class StateLayout:
    """Index slices of x_r and u_r for ``n_g`` gimbal joints."""

    n_g: int

    @property
    def nx(self) -> int:
        return 13 + 2 * self.n_g

    @property
    def nu(self) -> int:
        return 4 + self.n_g

    pos = slice(0, 3)
    quat = slice(3, 7)
    vel = slice(7, 10)
    rate = slice(10, 13)

    @property
    def gimbal_angle(self) -> slice:
        return slice(13, 13 + self.n_g)

    @property
    def gimbal_rate(self) -> slice:
        return slice(13 + self.n_g, 13 + 2 * self.n_g)

    thrust = 0
    moment = slice(1, 4)

    @property
    def gimbal_accel(self) -> slice:
        return slice(4, 4 + self.n_g)


def quat_to_rot_sym(q: ca.SX) -> ca.SX:
    """Rotation matrix of a unit quaternion (w, x, y, z), symbolic."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def gimbal_rotation_sym(theta: ca.SX, axes: tuple[str, ...]) -> ca.SX:
    """R_C^b(theta) = R_1(theta_1) R_2(theta_2) ..., symbolic twin of ``geometry.gimbal_rotation``."""
    R = ca.SX.eye(3)
    for i, axis in enumerate(axes):
        c, s = ca.cos(theta[i]), ca.sin(theta[i])
        if axis == "tilt":
            Ri = ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
        elif axis == "pan":
            Ri = ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
        else:
            raise ValueError(f"unknown gimbal axis {axis!r}")
        R = R @ Ri
    return R


def euler_zyx_sym(q: ca.SX) -> ca.SX:
    """ZYX Euler angles [roll, pitch, yaw] (rad) of a unit quaternion, symbolic (Omega of (20))."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = ca.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = ca.asin(ca.fmin(ca.fmax(2 * (w * y - z * x), -1.0), 1.0))
    yaw = ca.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return ca.vertcat(roll, pitch, yaw)


class QuadrotorModel:
    """The whole-body model for a vehicle and gimbal configuration.

    Symbolic functions (CasADi): ``f_cont(x, u) -> x'``, ``view(x) -> c`` (unit, world),
    ``euler(x) -> [roll, pitch, yaw]``, ``tilt_margins(x)`` (<= 0 iff |roll|, |pitch| <= max_tilt;
    polynomial in q, exactly equivalent to the Euler bounds for tilts below 90 deg), and
    ``discrete(dt_s)`` the RK4 map. ``step`` evaluates the discrete map numerically.
    """

    def __init__(self, vehicle: VehicleConfig, gimbal: GimbalConfig) -> None:
        self.layout = StateLayout(gimbal.n_g)
        self.n_g = gimbal.n_g
        self.nx, self.nu = self.layout.nx, self.layout.nu
        self.axes = gimbal.axes
        self.mass_kg = vehicle.mass_kg
        self.gravity_m_s2 = vehicle.gravity_m_s2
        self.inertia_kg_m2 = np.diag(vehicle.inertia_diag_kg_m2)
        L = self.layout

        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        self._x, self._u = x, u
        q = x[L.quat]
        omega = x[L.rate]
        R = quat_to_rot_sym(q)
        J = ca.DM(self.inertia_kg_m2)
        e3 = ca.DM([0.0, 0.0, 1.0])
        qdot = 0.5 * ca.vertcat(
            -q[1] * omega[0] - q[2] * omega[1] - q[3] * omega[2],
            q[0] * omega[0] + q[2] * omega[2] - q[3] * omega[1],
            q[0] * omega[1] - q[1] * omega[2] + q[3] * omega[0],
            q[0] * omega[2] + q[1] * omega[1] - q[2] * omega[0],
        )
        vdot = -self.gravity_m_s2 * e3 + (u[L.thrust] / self.mass_kg) * (R @ e3)
        wdot = ca.solve(J, -ca.cross(omega, J @ omega) + u[L.moment])
        xdot = ca.vertcat(x[L.vel], qdot, vdot, wdot, x[L.gimbal_rate], u[L.gimbal_accel])
        self.f_cont = ca.Function("f_cont", [x, u], [xdot], ["x", "u"], ["xdot"])

        R_wc = R @ gimbal_rotation_sym(x[L.gimbal_angle], self.axes)
        self.R_wc = ca.Function("R_wc", [x], [R_wc], ["x"], ["R_wc"])
        self.view = ca.Function("view", [x], [R_wc[:, 0]], ["x"], ["c"])
        self.euler = ca.Function("euler", [x], [euler_zyx_sym(q)], ["x"], ["euler_rad"])
        self._discrete: dict[float, ca.Function] = {}

    # ------------------------------------------------------------------ symbolic pieces
    def tilt_margins(self, x: ca.SX, max_tilt_rad: float) -> ca.SX:
        """Four expressions that are <= 0 iff |roll| <= max_tilt and |pitch| <= max_tilt.

        With R = R(q): sin(pitch) = -R_31 and tan(roll) = R_32 / R_33 (R_33 > 0 below 90 deg tilt),
        so the Euler bounds read |R_31| <= sin(max) and |R_32| <= tan(max) R_33: polynomial in q,
        smooth everywhere, unlike atan2/asin.
        """
        R = quat_to_rot_sym(x[self.layout.quat])
        s, t = np.sin(max_tilt_rad), np.tan(max_tilt_rad)
        return ca.vertcat(R[2, 0] - s, -R[2, 0] - s, R[2, 1] - t * R[2, 2], -R[2, 1] - t * R[2, 2])

    def discrete(self, dt_s: float, substeps: int = 1) -> ca.Function:
        """x_{k+1} = F(x_k, u_k): ``substeps`` RK4 steps of dt_s/substeps, zero-order-hold u, then |q| = 1."""
        key = (float(dt_s), int(substeps))
        if key not in self._discrete:
            x, u = self._x, self._u
            h = float(dt_s) / substeps
            xk = x
            for _ in range(substeps):
                k1 = self.f_cont(xk, u)
                k2 = self.f_cont(xk + 0.5 * h * k1, u)
                k3 = self.f_cont(xk + 0.5 * h * k2, u)
                k4 = self.f_cont(xk + h * k3, u)
                xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            q = xk[self.layout.quat]
            xk = ca.vertcat(xk[:3], q / ca.norm_2(q), xk[7:])
            self._discrete[key] = ca.Function("F_rk4", [x, u], [xk], ["x", "u"], ["x_next"])
        return self._discrete[key]

    # ------------------------------------------------------------------ numeric helpers
    def step(self, x: np.ndarray, u: np.ndarray, dt_s: float, substeps: int = 1) -> np.ndarray:
        """One numeric RK4 step of the model."""
        return np.asarray(self.discrete(dt_s, substeps)(x, u)).ravel()

    def hover_state(
        self, pos_w_m: np.ndarray, yaw_rad: float = 0.0, gimbal_rad: np.ndarray | None = None
    ) -> np.ndarray:
        """Level, motionless state at ``pos_w_m`` with heading ``yaw_rad`` and the given gimbal angles."""
        x = np.zeros(self.nx)
        x[self.layout.pos] = pos_w_m
        x[self.layout.quat] = [np.cos(0.5 * yaw_rad), 0.0, 0.0, np.sin(0.5 * yaw_rad)]
        if gimbal_rad is not None:
            x[self.layout.gimbal_angle] = gimbal_rad
        return x

    def hover_input(self) -> np.ndarray:
        """u_r that holds a level hover: f_u = m g, no moment, no gimbal acceleration."""
        u = np.zeros(self.nu)
        u[self.layout.thrust] = self.mass_kg * self.gravity_m_s2
        return u

    def view_vector(self, x: np.ndarray) -> np.ndarray:
        """Numeric camera view c(x) (unit, world)."""
        return np.asarray(self.view(x)).ravel()
