"""Pure flight dynamics: the rigid body of eq. (1) with quaternion attitude, rotors with first-order
motor lag, linear body drag and ground contact, integrated with fixed-step RK4.

Frames: world ENU (z up, gravity -g e3), body FLU. Quaternions (w, x, y, z), ``q_wb`` maps body
vectors into the world.

Rigid-body state (13): ``[p_w(3) m, q_wb(4) w x y z, v_w(3) m/s, omega_b(3) rad/s]``, with
    p_dot = v,  q_dot = 1/2 q (x) (0, omega),
    m v_dot = -m g e3 + f_u R e3 + R (-D R^T v),
    J omega_dot = -omega x J omega + M_u - C omega,
where D = diag(drag_n_s_m) and C = diag(angular_drag_n_m_s_rad) (zero in eq. (1) itself).
Vehicle state (13 + n_rotors): the rigid-body state followed by the rotor speeds (rad/s),
    omega_r_dot = (omega_cmd - omega_r) / tau,  thrust_i = kf omega_r^2,  yaw reaction -spin km thrust_i,
the wrench being [f_u, M_u] = A [thrust_i] with the airframe's allocation matrix A.

Everything here is clocked by the caller: no time, no I/O, no randomness.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sitl.airframe import Airframe

RIGID_BODY_STATE_SIZE = 13
P, Q, V, W = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)


@dataclass(frozen=True)
class RigidBodyParams:
    """Parameters of eq. (1) (plus optional linear drag; zero drag gives (1) exactly)."""

    mass_kg: float
    inertia_diag_kg_m2: tuple[float, float, float]
    gravity_m_s2: float = 9.81
    drag_n_s_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_drag_n_m_s_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_airframe(cls, af: Airframe, *, with_drag: bool = True) -> RigidBodyParams:
        zero = (0.0, 0.0, 0.0)
        return cls(
            af.mass_kg, af.inertia_diag_kg_m2, af.gravity_m_s2,
            af.drag_n_s_m if with_drag else zero, af.angular_drag_n_m_s_rad if with_drag else zero,
        )  # fmt: skip


def _rates(y: list, f: float, mx: float, my: float, mz: float, p: tuple) -> tuple:
    """Derivative of y = [q(4), v(3), omega(3)] (the position does not enter); scalar math for speed.
    ``p`` = packed parameters (m, J, g, drag, angular drag)."""
    m, jx, jy, jz, g, dx, dy, dz, cx, cy, cz = p
    qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = y
    s = 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
    # R = quat_to_rot(q) (normalized through s)
    r00 = 1 - s * (qy * qy + qz * qz)
    r01 = s * (qx * qy - qw * qz)
    r02 = s * (qx * qz + qw * qy)
    r10 = s * (qx * qy + qw * qz)
    r11 = 1 - s * (qx * qx + qz * qz)
    r12 = s * (qy * qz - qw * qx)
    r20 = s * (qx * qz - qw * qy)
    r21 = s * (qy * qz + qw * qx)
    r22 = 1 - s * (qx * qx + qy * qy)
    # body force: thrust along body z plus linear drag on the body-frame velocity R^T v
    bx = -dx * (r00 * vx + r10 * vy + r20 * vz)
    by = -dy * (r01 * vx + r11 * vy + r21 * vz)
    bz = -dz * (r02 * vx + r12 * vy + r22 * vz) + f
    return (
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        (r00 * bx + r01 * by + r02 * bz) / m,
        (r10 * bx + r11 * by + r12 * bz) / m,
        (r20 * bx + r21 * by + r22 * bz) / m - g,
        (mx - cx * wx - (jz - jy) * wy * wz) / jx,
        (my - cy * wy - (jx - jz) * wz * wx) / jy,
        (mz - cz * wz - (jy - jx) * wx * wy) / jz,
    )


@functools.lru_cache(maxsize=64)
def _pack(params: RigidBodyParams) -> tuple:
    return (
        float(params.mass_kg), *map(float, params.inertia_diag_kg_m2), float(params.gravity_m_s2),
        *map(float, params.drag_n_s_m), *map(float, params.angular_drag_n_m_s_rad),
    )  # fmt: skip


def _rk4(x: list, f: float, mx: float, my: float, mz: float, h: float, p: tuple) -> list:
    """One RK4 step of the 13-state with a constant wrench; returns a list with a unit quaternion."""
    y1 = x[3:13]
    k1 = _rates(y1, f, mx, my, mz, p)
    y2 = [a + 0.5 * h * b for a, b in zip(y1, k1)]
    k2 = _rates(y2, f, mx, my, mz, p)
    y3 = [a + 0.5 * h * b for a, b in zip(y1, k2)]
    k3 = _rates(y3, f, mx, my, mz, p)
    y4 = [a + h * b for a, b in zip(y1, k3)]
    k4 = _rates(y4, f, mx, my, mz, p)
    h6 = h / 6.0
    out = [x[i] + h6 * (y1[i + 4] + 2.0 * y2[i + 4] + 2.0 * y3[i + 4] + y4[i + 4]) for i in range(3)]  # p_dot = v
    out.extend(a + h6 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(y1, k1, k2, k3, k4))
    n = math.sqrt(out[3] * out[3] + out[4] * out[4] + out[5] * out[5] + out[6] * out[6])
    out[3:7] = [out[3] / n, out[4] / n, out[5] / n, out[6] / n]
    return out


def rigid_body_step(
    state: np.ndarray, thrust_n: float, moment_body_n_m: np.ndarray, dt_s: float, params: RigidBodyParams
) -> np.ndarray:
    """One RK4 step of eq. (1) from collective thrust (N, along body +z) and body moment (N m, FLU),
    held constant over ``dt_s``. ``state`` = [p_w(3), q_wb(4, w x y z), v_w(3), omega_b(3)] (ENU/FLU).
    Returns the new 13-state with a unit quaternion. No motors, no ground."""
    x = np.asarray(state, dtype=float).reshape(-1).tolist()
    if len(x) != RIGID_BODY_STATE_SIZE:
        raise ValueError(f"rigid-body state must have 13 entries, got {len(x)}")
    mx, my, mz = np.asarray(moment_body_n_m, dtype=float).reshape(3).tolist()
    out = _rk4(x, float(thrust_n), mx, my, mz, float(dt_s), _pack(params))
    return np.array(out)


class QuadrotorDynamics:
    """Rigid body + rotors + ground contact of one airframe. Pure: ``step(x, omega_cmd, dt)`` -> x.

    Ground contact: the ground is the plane z = 0; the centre of mass never goes below
    ``ground_clearance_m``. While the vehicle touches the ground and its thrust does not exceed its
    weight it rests (landed): level attitude with the yaw kept, zero velocity and rates.
    """

    def __init__(self, airframe: Airframe) -> None:
        self.af = airframe
        self._p = _pack(RigidBodyParams.from_airframe(airframe))
        self._cols = [tuple(map(float, col)) for col in airframe.allocation.T]  # per rotor: (1, y, -x, -spin km)
        self._kf = float(airframe.kf_n_s2_rad2)
        self._tau = float(airframe.motor_tau_s)
        self._n = airframe.n_rotors
        self._z_ground = float(airframe.ground_clearance_m)
        self.state_size = RIGID_BODY_STATE_SIZE + self._n

    def initial_state(
        self, pos_w_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, rotor_omega_rad_s: float = 0.0
    ) -> np.ndarray:
        """Level vehicle at ``pos_w_m`` (z raised to the ground clearance), at rest, rotors at a speed."""
        x = np.zeros(self.state_size)
        x[P] = pos_w_m
        x[2] = max(x[2], self._z_ground)
        x[Q] = (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))
        x[RIGID_BODY_STATE_SIZE:] = rotor_omega_rad_s
        return x

    def rotor_thrusts_n(self, x: np.ndarray) -> np.ndarray:
        return self._kf * np.asarray(x[RIGID_BODY_STATE_SIZE:]) ** 2

    def wrench(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Collective thrust (N) and body moment (N m, FLU) produced by the rotors in state x."""
        w = self.af.allocation @ self.rotor_thrusts_n(x)
        return float(w[0]), w[1:]

    def in_contact(self, x: np.ndarray) -> bool:
        return bool(x[2] <= self._z_ground + 1e-9)

    def step(self, x: np.ndarray, omega_cmd_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance the vehicle state by ``dt_s`` with rotor speed commands (clipped to [0, omega_max]).

        The motor lag is integrated exactly (commands held over the step); the rigid body by one RK4 step
        of ``rigid_body_step`` with the rotors' wrench averaged over the step (Simpson's rule on the
        rotor thrusts), then ground contact is applied."""
        wmax = self.af.omega_max_rad_s
        h = float(dt_s)
        s = x.tolist()
        decay_half = math.exp(-0.5 * h / self._tau)
        decay = decay_half * decay_half
        kf = self._kf
        f = mx = my = mz = 0.0
        cmds = np.asarray(omega_cmd_rad_s, dtype=float).tolist()  # Python floats: much faster than numpy scalars
        for i, (c, (_, ay, az, aw)) in enumerate(zip(cmds, self._cols)):
            c = min(max(c, 0.0), wmax) if math.isfinite(c) else 0.0
            w0 = s[13 + i]
            wm = c + (w0 - c) * decay_half
            w1 = c + (w0 - c) * decay
            t = kf * (w0 * w0 + 4.0 * wm * wm + w1 * w1) / 6.0
            f += t
            mx += ay * t
            my += az * t
            mz += aw * t
            s[13 + i] = w1
        out = _rk4(s[:13], f, mx, my, mz, h, self._p)
        out.extend(s[13:])
        if out[2] <= self._z_ground:
            self._ground_contact(out)
        return np.array(out)

    def _ground_contact(self, s: list) -> None:
        s[2] = self._z_ground
        if s[9] < 0.0:
            s[9] = 0.0
        qw, qx, qy, qz = s[3:7]
        r22 = 1 - 2 * (qx * qx + qy * qy)
        f = sum(self._kf * w * w for w in s[13:])
        if f * r22 <= self._p[0] * self._p[4]:  # thrust does not lift the weight: rest on the ground
            yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
            s[3:7] = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
            s[7:13] = [0.0] * 6
