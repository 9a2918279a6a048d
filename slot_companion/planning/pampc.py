"""PAMPC baseline (Falanga et al., IROS 2018) on the whole-body model of SL-MPC.

Same model (quadrotor + gimbal, RK4), same OCP builder and bounds as SL-MPC
(:class:`~slot_companion.planning.sl_mpc.WholeBodyOcp`, ``sl_mpc`` bounds, mode and lookahead);
only the cost differs. PAMPC's perception objective replaces the view cost (18): the object's
projection on the normalized image plane should be centred and move slowly. No feature awareness.

Per stage (weights from the ``pampc`` group, rpg_mpc's values where it has them):
  q_pos_xy, q_pos_z     position tracking of the same reference path
  q_velocity            velocity tracking (the path's velocity)
  q_attitude            level attitude: the horizontal part of the body z axis (yaw is left to perception)
  w_projection          s = (y_c / x_c, z_c / x_c) of the object in the camera frame C (optical axis +x);
                        rpg_mpc's x/z, y/z in its z-forward camera frame, up to sign
  w_projection_velocity ds/dt = ds/dx x_dot + ds/dp_T v_T, the image-plane velocity
  r_thrust              mass-normalized thrust about hover, (f_u - m g) / m (rpg_mpc's thrust input)
  r_moment              body rates (rpg_mpc's rate inputs; here they are states)
  r_gimbal              gimbal joint acceleration
and SL-MPC's W_ur moment regulariser, so that the moment inputs stay well posed. The depth x_c is
replaced by a smooth positive 0.5 (x_c + sqrt(x_c^2 + eps^2)), eps = 0.1 m, so that an object behind
the camera gives a large (finite) offset instead of a sign flip.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..config import Config
from .quadrotor_model import QuadrotorModel, quat_to_rot_sym
from .result import PlanResult
from .sl_mpc import REF_OBJ, REF_OBJ_VEL, REF_POS, REF_VEL, Residual, TerminalResidual, WholeBodyOcp

#: m, smoothing of the depth in the projection (an object behind the camera stays finite)
DEPTH_EPS_M = 0.1


def image_projection(model: QuadrotorModel, x: ca.SX, p_t_w: ca.SX) -> ca.SX:
    """Normalized image coordinates (y_c / x_c, z_c / x_c) of ``p_t_w`` seen from state x (camera frame C)."""
    rel_c = model.R_wc(x).T @ (p_t_w - x[model.layout.pos])
    depth = 0.5 * (rel_c[0] + ca.sqrt(rel_c[0] ** 2 + DEPTH_EPS_M**2))
    return ca.vertcat(rel_c[1] / depth, rel_c[2] / depth)


def pampc_cost(model: QuadrotorModel, cfg: Config) -> tuple[Residual, TerminalResidual]:
    """Residuals of the PAMPC cost, stage and terminal."""
    pc = cfg.pampc
    L = model.layout
    w_pos = np.sqrt(np.array([pc.q_pos_xy, pc.q_pos_xy, pc.q_pos_z]))
    hover = model.mass_kg * model.gravity_m_s2
    xs, us, ps, vs = (ca.SX.sym(n, d) for n, d in (("x", model.nx), ("u", model.nu), ("p", 3), ("v", 3)))
    s_sym = image_projection(model, xs, ps)
    s_dot_sym = ca.jtimes(s_sym, xs, model.f_cont(xs, us)) + ca.jtimes(s_sym, ps, vs)
    s_dot = ca.Function("s_dot", [xs, us, ps, vs], [s_dot_sym])

    def terminal(x: ca.SX, ref: ca.SX) -> ca.SX:
        z_b_xy = quat_to_rot_sym(x[L.quat])[0:2, 2]  # (R_wb e3)_x, _y
        return ca.vertcat(
            w_pos * (x[L.pos] - ref[REF_POS]),
            np.sqrt(pc.q_velocity) * (x[L.vel] - ref[REF_VEL]),
            np.sqrt(pc.q_attitude) * z_b_xy,
            np.sqrt(pc.w_projection) * image_projection(model, x, ref[REF_OBJ]),
            np.sqrt(pc.r_moment) * x[L.rate],
        )

    def stage(x: ca.SX, u: ca.SX, ref: ca.SX) -> ca.SX:
        return ca.vertcat(
            terminal(x, ref),
            np.sqrt(pc.w_projection_velocity) * s_dot(x, u, ref[REF_OBJ], ref[REF_OBJ_VEL]),
            np.sqrt(pc.r_thrust) * (u[L.thrust] - hover) / model.mass_kg,
            np.sqrt(np.array(cfg.sl_mpc.w_ur_moment)) * u[L.moment],
            np.sqrt(pc.r_gimbal) * u[L.gimbal_accel],
        )

    return stage, terminal


class Pampc:
    """PAMPC: tracks the reference path and keeps the object centred in the image.

    ``solve(t_s, state, path_w_m, object_w_m, object_vel_w_m_s=None)``: ``state`` = x_r (ENU/FLU);
    ``path_w_m`` the reference path from now on and ``object_w_m`` the (predicted) object
    position(s), (3,) or (m, 3), both with rows ``sample_dt_s`` apart (default: OT-MPC's dt; they
    are resampled to PAMPC's own grid, the last row held). Returns a :class:`PlanResult` with the
    same ``extras`` (setpoints) as SL-MPC.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.model = QuadrotorModel(cfg.vehicle, cfg.gimbal)
        stage, terminal = pampc_cost(self.model, cfg)
        self.ocp = WholeBodyOcp(self.model, cfg, cfg.pampc.horizon_steps, cfg.pampc.dt_s, stage, terminal, "pampc")
        self.N, self.dt_s = self.ocp.N, self.ocp.dt_s
        xs, ps = ca.SX.sym("x", self.model.nx), ca.SX.sym("p", 3)
        self._projection = ca.Function("projection", [xs, ps], [image_projection(self.model, xs, ps)])

    def reset(self) -> None:
        self.ocp.reset()

    def projection(self, state: np.ndarray, object_w_m: np.ndarray) -> np.ndarray:
        """The object's normalized image coordinates (y_c / x_c, z_c / x_c) from ``state``."""
        return np.asarray(self._projection(state, object_w_m)).ravel()

    def solve(
        self,
        t_s: float,
        state: np.ndarray,
        path_w_m: np.ndarray,
        object_w_m: np.ndarray,
        object_vel_w_m_s: np.ndarray | None = None,
        path_vel_w_m_s: np.ndarray | None = None,
        sample_dt_s: float | None = None,
        z_floor_m: float | None = None,
    ) -> PlanResult:
        return self.ocp.solve_at(
            t_s, state, z_floor_m, path_w_m=path_w_m, path_vel_w_m_s=path_vel_w_m_s, object_w_m=object_w_m,
            object_vel_w_m_s=np.zeros(3) if object_vel_w_m_s is None else object_vel_w_m_s,
            sample_dt_s=self.cfg.ot_mpc.dt_s if sample_dt_s is None else sample_dt_s,
        )  # fmt: skip
