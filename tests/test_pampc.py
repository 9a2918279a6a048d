"""PAMPC baseline: same whole-body model, PAMPC's perception cost; closed loop on the SITL physics."""

import numpy as np
import pytest

from sitl.airframe import load_airframe
from sitl.vehicle import SimVehicle
from slot_companion.config import load_config
from slot_companion.planning.pampc import Pampc
from slot_companion.planning.result import PlanStatus


@pytest.fixture(scope="module")
def pampc():
    return Pampc(load_config())


def _off_axis_deg(R_w_c, p_c, p_t):
    rel = p_t - p_c
    return float(np.degrees(np.arccos(np.clip(R_w_c[:, 0] @ rel / np.linalg.norm(rel), -1.0, 1.0))))


def test_projection_is_zero_on_the_optical_axis_and_signed_off_it(pampc):
    m = pampc.model
    x = m.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.array([np.arctan2(1.5, 2.0)]))
    assert np.allclose(pampc.projection(x, np.array([2.0, 0.0, 0.0])), 0.0, atol=1e-12)
    s_left = pampc.projection(x, np.array([2.0, 0.5, 0.0]))
    assert s_left[0] > 0  # y_c / x_c > 0: the object is to the left (camera y axis points left)
    behind = pampc.projection(x, np.array([-2.0, 0.0, 1.5]))
    assert np.all(np.isfinite(behind)) and np.linalg.norm(behind) > 10.0  # behind the camera: large, finite


def test_one_solve_is_ok_finite_and_turns_toward_the_object(pampc):
    pampc.reset()
    m = pampc.model
    x = m.hover_state(np.array([0.0, 0.0, 1.5]), 0.0, np.array([0.0]))
    obj = np.array([1.5, 1.0, 0.0])
    res = pampc.solve(0.0, x, np.array([0.0, 0.0, 1.5]), obj)
    assert res.status is PlanStatus.OK
    assert np.all(np.isfinite(res.u0)) and 0.0 <= res.extras["thrust_sp_normalized"] <= 1.0
    s0 = np.linalg.norm(pampc.projection(x, obj))
    assert np.linalg.norm(pampc.projection(res.x_pred[-1], obj)) < 0.5 * s0


def test_bad_input_fails_cleanly(pampc):
    x = pampc.model.hover_state(np.zeros(3))
    x[0] = np.nan
    res = pampc.solve(0.0, x, np.zeros(3), np.array([1.0, 0.0, 0.0]))
    assert res.status is PlanStatus.FAILED and np.all(np.isfinite(res.u0))
    res = pampc.solve(0.0, pampc.model.hover_state(np.zeros(3)), np.zeros(3), np.array([np.nan, 0.0, 0.0]))
    assert res.status is PlanStatus.FAILED


@pytest.mark.slow
def test_closed_loop_keeps_a_static_object_centred():
    """SimVehicle flown by PAMPC at 100 Hz (attitude + thrust, gimbal angle targets), hovering on its
    reference while a static object starts 50 deg off the optical axis: at steady state it is centred."""
    cfg = load_config()
    mpc = Pampc(cfg)
    veh = SimVehicle(load_airframe(), rng=np.random.default_rng(1), start_pos_w_m=(0.0, 0.0, 1.5), in_air=True,
                     gimbal_angles_rad=[0.0])  # fmt: skip
    obj = np.array([1.5, 1.0, 0.0])
    home = np.array([0.0, 0.0, 1.5])
    dt = 1.0 / cfg.runtime.control_rate_hz
    angles, errs = [], []
    assert _off_axis_deg(veh.R_w_c, veh.cam_pos_w_m, obj) > 45.0
    for i in range(int(6.0 / dt)):
        state = np.concatenate([veh.rigid_body_state, veh.gimbal_angles_rad, veh.gimbal_rates_rad_s])
        res = mpc.solve(i * dt, state, home, obj)
        assert res.status is PlanStatus.OK
        assert veh.set_attitude_target(res.extras["q_wb_sp"], res.extras["thrust_sp_normalized"])
        veh.set_gimbal_angles(res.extras["gimbal_angle_sp_rad"])
        if i == 0:
            assert veh.set_mode("OFFBOARD").name == "ACCEPTED"
        veh.step(dt)
        angles.append(_off_axis_deg(veh.R_w_c, veh.cam_pos_w_m, obj))
        errs.append(np.linalg.norm(veh.pos_w_m - home))
    angles, errs = np.asarray(angles), np.asarray(errs)
    assert np.max(angles[-100:]) < 1.5  # last second: centred within 1.5 deg
    assert np.max(errs[-100:]) < 0.05  # while holding the reference


def test_references_on_the_ot_mpc_grid_are_resampled_to_pampcs():
    """PAMPC steps 0.2 s, OT-MPC's path comes 0.1 s apart: stage k takes the path at t = 0.2 k."""
    from slot_companion.planning.sl_mpc import REF_POS, REF_VEL, build_reference

    path = np.outer(np.arange(11) * 0.1, [1.0, 0.0, 0.0])  # 1 m/s along x for 1 s
    ref = build_reference(11, 0.2, path, sample_dt_s=0.1)
    assert np.allclose(ref[:6, REF_POS][:, 0], [0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert np.allclose(ref[6:, REF_POS][:, 0], 1.0)  # held after the path's end
    assert np.isclose(ref[2, REF_VEL][0], 1.0) and np.isclose(ref[8, REF_VEL][0], 0.0)
    with pytest.raises(ValueError, match="sample_dt_s"):
        build_reference(11, 0.2, path, sample_dt_s=0.0)
