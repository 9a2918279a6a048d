"""Pure parts of the runtime: hover-thrust estimator, autopilot-parameter checks, restart guard, state
prediction, hold setpoints (hand-computed NED vectors)."""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, quat_to_euler
from slot_companion.mavlink.convert import SetpointRejected
from slot_companion.mavlink.position_target import HOLD_TYPE_MASK, hold_target
from slot_companion.runtime.autopilot_params import AutopilotParams, hover_seed, offboard_refusal, param_value
from slot_companion.runtime.hover_thrust import HoverThrustEstimator
from slot_companion.runtime.pipeline import VehicleState
from slot_companion.runtime.restart_guard import flown_since_boot, mark_armed
from slot_companion.runtime.telemetry import predict_state

CFG = load_config([])
G = CFG.vehicle.gravity_m_s2


def _fly_point_mass(h_true: float, seed: float, seconds: float, rng, kp=4.0, kd=3.0, noise=0.05):
    """A vertical point mass under the estimator's thrust map: T commanded (model hover 0.45, re-mapped by the
    estimate) -> a_z = g (T / h_true - 1). Returns the estimator and the height trace (m)."""
    est = HoverThrustEstimator(seed, CFG.hover_thrust, G)
    z, vz, dt, zs = 1.5, 0.0, 0.01, []
    for k in range(int(seconds / dt)):
        t = k * dt
        a_cmd = kp * (1.5 - z) - kd * vz
        thrust = est.to_autopilot(CFG.vehicle.hover_thrust * (1.0 + a_cmd / G), CFG.vehicle.hover_thrust)
        a = G * (thrust / h_true - 1.0)
        vz += a * dt
        z += vz * dt
        est.update(t + dt, vz + rng.normal(0.0, noise * 0.1), thrust, z, in_air=True)
        zs.append(z)
    return est, np.asarray(zs)


def test_hover_thrust_converges_from_a_seed_10_percent_off():
    rng = np.random.default_rng(0)
    est, zs = _fly_point_mass(h_true=0.45, seed=0.495, seconds=20.0, rng=rng)
    assert abs(est.h - 0.45) / 0.45 < 0.02 and est.updates > 1000
    assert np.max(np.abs(zs[-1000:] - 1.5)) < 0.1  # the last 10 s hover on the converged map


def test_hover_thrust_is_clamped_and_frozen_where_it_must_be():
    est = HoverThrustEstimator(0.45, CFG.hover_thrust, G)
    for k in range(2000):  # no acceleration at T 0.9: h would be 0.9, clamped to seed (1 + band)
        est.update(k * 0.01, 0.0, 0.9, 2.0, in_air=True)
    assert est.h == pytest.approx(0.45 * (1 + CFG.hover_thrust.band))
    on_ground = HoverThrustEstimator(0.45, CFG.hover_thrust, G)
    for k in range(500):
        on_ground.update(k * 0.01, 0.0, 0.2, 0.0, in_air=False)
    assert on_ground.h == 0.45 and on_ground.updates == 0
    hard = HoverThrustEstimator(0.45, CFG.hover_thrust, G)
    for k in range(500):  # 5 m/s^2 up: beyond max_accel, no update
        hard.update(k * 0.01, 5.0 * k * 0.01, 0.6, 2.0, in_air=True)
    assert hard.h == 0.45 and hard.updates == 0
    assert est.to_autopilot(2.0, 0.45) == 1.0 and est.to_autopilot(-1.0, 0.45) == 0.0
    with pytest.raises(ValueError):
        HoverThrustEstimator(1.2, CFG.hover_thrust, G)


def test_flown_thrust_is_the_time_weighted_thrust_of_the_sends_and_unknown_over_a_hold():
    from slot_companion.runtime.hover_thrust import FlownThrust

    f = FlownThrust(keep_s=1.0)
    assert f.mean(0.0, 1.0) is None  # nothing sent yet
    f.record(10.0, 0.40)
    f.record(10.1, 0.50)
    f.record(10.2, None)  # a hold: the autopilot's own thrust
    f.record(10.3, 0.45)
    assert f.mean(10.0, 10.1) == pytest.approx(0.40)
    assert f.mean(10.05, 10.15) == pytest.approx(0.45)  # half at 0.40, half at 0.50
    assert f.mean(10.12, 10.12) == 0.50  # an empty interval: the thrust in effect then
    assert f.mean(10.15, 10.25) is None and f.mean(10.25, 10.35) is None  # a hold in the interval
    assert f.mean(10.3, 11.0) == pytest.approx(0.45) and f.mean(9.9, 10.05) is None  # before the first send
    for k in range(500):  # old stretches go, the one in effect keep_s before the newest stays
        f.record(11.0 + 0.01 * k, 0.40 + 0.0001 * k)
    assert len(f._t) < 200 and f.mean(14.99, 15.0) is not None and f.mean(10.0, 10.1) is None


def test_the_hover_estimate_credits_no_thrust_to_a_hold_the_autopilot_flies_on_its_own():
    """A busy companion: its plan goes stale, the streamer sends holds, and the autopilot's position controller
    hovers at the true hover thrust (0.45) while the companion's last tracking thrust was a climb's (0.52). A
    sample read late, or during the hold, must not credit 0.52 to a vehicle that did not accelerate: in a SITL
    flight on a machine 85 % overloaded the estimate drifted 15 % high (0.517), and the vehicle climbed."""
    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.streamer import SetpointStreamer
    from slot_companion.runtime.supervisor import Setpoint

    now, sent = [100.0], []
    link = SimpleNamespace(autopilot=SimpleNamespace(mode="OFFBOARD"), send=sent.append)
    telemetry = SimpleNamespace(pos=(0.0, 100.0, np.array([0.0, 0.0, 1.5])), att=(0.0, 100.0, np.array([1.0, 0, 0, 0])),
                                age_s=lambda: 0.0)  # fmt: skip
    est = HoverThrustEstimator(0.45, CFG.hover_thrust, G)
    streamer = SetpointStreamer(CFG, link, telemetry, Counters(), clock=lambda: now[0], t0=0.0, hover=est)
    streamer.set_state("track")
    n_g = CFG.gimbal.n_g
    vz, dt, vzs = 0.0, 0.01, []
    for k in range(3000):  # 30 s: 0.05 s tracking a climb's thrust, then 0.45 s of holds (the plan stale)
        now[0] = 100.0 + k * dt
        if k % 50 == 0:
            model_thrust = 0.52 * CFG.vehicle.hover_thrust / est.h  # sent as 0.52 through the estimate
            sp = Setpoint(now[0], np.array([1.0, 0, 0, 0]), np.zeros(3), model_thrust, np.zeros(n_g), np.zeros(n_g),
                          "sl_mpc")  # fmt: skip
            assert streamer.offer(k, sp) is None
        sent.clear()
        streamer.send_once()
        holding = sent[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        flown = 0.45 if holding else sent[0].thrust
        vz += G * (flown / 0.45 - 1.0) * dt
        vz -= 2.0 * vz * dt if holding else 0.0  # the hold brakes the climb
        vzs.append(vz)  # the velocity at the end of this step, stamped with its time
        if k < 3:
            continue
        t_sample = now[0] + dt - 0.03  # read 30 ms after the autopilot's stamp (a busy event loop)
        prev = est.last_sample_t_s
        thrust = None if prev is None else streamer.flown_thrust.mean(prev, t_sample)
        est.update(t_sample, vzs[k - 3], thrust, 1.5, in_air=True)
    assert streamer.counters.stale_holds > 2000 and est.updates > 100
    assert abs(est.h - 0.45) / 0.45 < 0.02, est.h


def test_param_values_decode_px4_bytewise_integers():
    as_float = struct.unpack("<f", struct.pack("<i", 4))[0]  # PX4 sends INT32 4 as these bytes
    assert param_value(SimpleNamespace(param_type=mav.MAV_PARAM_TYPE_INT32, param_value=as_float)) == 4.0
    assert param_value(SimpleNamespace(param_type=mav.MAV_PARAM_TYPE_REAL32, param_value=0.45)) == pytest.approx(0.45)


def test_offboard_refused_when_the_autopilot_is_laxer_than_the_limits():
    fs = CFG.failsafe
    ok = AutopilotParams(0.45, 0.5, 0)
    assert offboard_refusal(ok, fs) is None
    assert "COM_OF_LOSS_T 5 s" in offboard_refusal(AutopilotParams(0.45, 5.0, 0), fs)
    assert "COM_OF_LOSS_T 1 s" in offboard_refusal(AutopilotParams(0.45, 1.0, 0), fs)  # PX4 1.14+'s default
    assert "COM_OBL_RC_ACT 6" in offboard_refusal(AutopilotParams(0.45, 0.5, 6), fs)  # terminate
    assert "COM_OBL_RC_ACT 3" in offboard_refusal(AutopilotParams(0.45, 0.5, 3), fs)  # return: not allowed here
    assert "could not be read" in offboard_refusal(AutopilotParams(0.45, None, 0), fs)
    assert hover_seed(AutopilotParams(0.52, 1.0, 0), 0.45) == 0.52
    assert hover_seed(AutopilotParams(None, 1.0, 0), 0.45) == 0.45
    assert hover_seed(AutopilotParams(0.0, 1.0, 0), 0.45) == 0.45  # implausible: the configured value


def test_restart_guard_knows_a_boot_it_armed(tmp_path):
    assert not flown_since_boot(tmp_path, 1, 1000.0)
    mark_armed(tmp_path, 1, 1000.0)
    assert flown_since_boot(tmp_path, 1, 1000.0 + 0.5)  # same boot, estimated again
    assert not flown_since_boot(tmp_path, 1, 1000.0 + 30.0)  # the autopilot rebooted since
    assert not flown_since_boot(tmp_path, 2, 1000.0)  # another vehicle
    (tmp_path / "armed-boots.json").write_text("{not json")
    assert not flown_since_boot(tmp_path, 1, 1000.0)


def test_predict_state_carries_position_attitude_and_gimbal():
    q = euler_to_quat(0.0, 0.0, 0.3)
    st = VehicleState(10.0, np.array([1.0, 2.0, 1.5]), np.array([0.5, -1.0, 0.2]), q, np.array([0.0, 0.0, 0.5]),
                      np.array([0.3]), np.array([0.2]))  # fmt: skip
    p = predict_state(st, 0.04)
    assert p.t_s == pytest.approx(10.04)
    np.testing.assert_allclose(p.pos_w_m, [1.02, 1.96, 1.508])
    assert quat_to_euler(p.q_wb)[2] == pytest.approx(0.3 + 0.02)
    np.testing.assert_allclose(p.gimbal_angles_rad, [0.308])
    assert predict_state(st, 5.0).t_s == pytest.approx(10.1)  # never further than MAX_PREDICT_S
    assert predict_state(st, -1.0) is st


def test_hold_target_in_ned_by_hand():
    # ENU (east 1, north 2, up 1.5), facing north (ENU yaw +90 deg) -> NED (north 2, east 1, down -1.5), yaw 0
    t = hold_target([1.0, 2.0, 1.5], math.pi / 2)
    assert (t.x, t.y, t.z) == (2.0, 1.0, -1.5) and t.yaw == pytest.approx(0.0)
    # facing east (ENU yaw 0) -> NED yaw +90 deg; facing south (ENU yaw -90 deg) -> NED yaw 180 deg
    assert hold_target([0, 0, 1], 0.0).yaw == pytest.approx(math.pi / 2)
    assert abs(hold_target([0, 0, 1], -math.pi / 2).yaw) == pytest.approx(math.pi)
    assert t.type_mask == HOLD_TYPE_MASK == 0b0000_1001_1111_1000  # 2552: position + yaw only
    for bad in ([math.nan, 0, 1], [0, 0, 1e9]):
        with pytest.raises(SetpointRejected):
            hold_target(bad, 0.0)
    with pytest.raises(SetpointRejected):
        hold_target([0, 0, 1], math.inf)


def test_telemetry_sees_an_autopilot_reboot_and_forgets_the_old_state():
    from slot_companion.runtime.telemetry import Telemetry

    link = SimpleNamespace(autopilot=SimpleNamespace(known=True, system_id=1, component_id=1),
                           to_local_time=lambda t: None)  # fmt: skip
    tel = Telemetry(("tilt",), link, clock=lambda: 100.0)

    def lpn(boot_ms):
        return mav.MAVLink_local_position_ned_message(boot_ms, 1.0, 2.0, -1.5, 0.0, 0.0, 0.0)

    for boot_ms in (50_000, 50_010, 50_020, 49_500):  # a small step back is jitter, not a reboot
        m = lpn(boot_ms)
        m._header = SimpleNamespace(srcSystem=1, srcComponent=1)
        tel.on_message(m)
    assert tel.reboots == 0 and tel.pos is not None
    for boot_ms in (1_000, 1_000, 50_030):  # a replayed old message (twice), then the live count: no reboot
        m = lpn(boot_ms)
        m._header = SimpleNamespace(srcSystem=1, srcComponent=1)
        tel.on_message(m)
        assert tel.reboots == 0 and tel.pos is not None and tel.pos[2][0] == 2.0
    assert tel.rejected == 2 and tel.boot_ms == 50_030
    for boot_ms in (3_000, 3_010):  # time_boot_ms went back 47 s, and counts on from there: a reboot
        m = lpn(boot_ms)
        m._header = SimpleNamespace(srcSystem=1, srcComponent=1)
        tel.on_message(m)
    assert tel.reboots == 1 and tel.boot_ms == 3_010
    other = lpn(60_000)
    other._header = SimpleNamespace(srcSystem=1, srcComponent=154)  # not the autopilot's component
    tel.on_message(other)
    assert tel.boot_ms == 3_010


def test_the_streamer_sends_the_plan_stage_whose_time_has_come_and_nothing_stale():
    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.streamer import SetpointStreamer
    from slot_companion.runtime.supervisor import Setpoint

    now = [100.0]
    streamer = SetpointStreamer(CFG, SimpleNamespace(), None, Counters(), clock=lambda: now[0], t0=0.0)
    n_g = CFG.gimbal.n_g

    def sp(t, thrust):
        return Setpoint(t, euler_to_quat(0.0, 0.0, 0.0), np.zeros(3), thrust, np.zeros(n_g), np.zeros(n_g), "sl_mpc")

    assert streamer.offer(7, sp(100.0, 0.40), (sp(100.01, 0.41), sp(100.02, 0.42))) is None
    thrust = {}
    for dt in (0.0, 0.004, 0.006, 0.012, 0.016, 0.03, 0.039):
        now[0] = 100.0 + dt
        entry = streamer.current()
        thrust[dt] = None if entry is None else round(entry[1].thrust, 3)
    # each stage from half a period before its time; the last one at most 2 periods (0.02 s) after its time
    assert thrust == {0.0: 0.4, 0.004: 0.4, 0.006: 0.41, 0.012: 0.41, 0.016: 0.42, 0.03: 0.42, 0.039: 0.42}
    now[0] = 100.0 + 0.041
    assert streamer.current() is None  # stale: no tracking setpoint
    assert "thrust nan" in streamer.offer(8, sp(100.05, float("nan")))  # refused, the old plan stays
    assert streamer.plan[0] == 7 and streamer.counters.rejected_setpoints == 1


def test_a_fresh_plan_comes_with_its_next_stages():
    from slot_companion.runtime.pipeline import CycleInputs, Pipeline

    pipe = Pipeline(CFG, np.random.default_rng(0))
    n_g = CFG.gimbal.n_g
    dt = 1.0 / CFG.runtime.control_rate_hz
    for k in range(5):
        st = VehicleState(k * dt, np.array([0.0, 0.0, 1.5]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                          np.full(n_g, 0.3), np.zeros(n_g))  # fmt: skip
        out = pipe.step(CycleInputs(k * dt, st))
    from slot_companion.runtime.pipeline import AHEAD_STAGES

    assert out.setpoint.source == "sl_mpc" and len(out.ahead) == AHEAD_STAGES == 5
    assert list(out.ahead.times_s) == pytest.approx([4 * dt + k * dt for k in range(1, 6)])
    assert [a.t_s for a in out.ahead] == pytest.approx(out.ahead.times_s)  # made when read
    for a in out.ahead:
        assert np.all(np.isfinite(a.q_wb)) and 0.0 <= a.thrust_norm <= 1.0 and a.source == "fallback_shifted"
    far = pipe.supervisor.ahead(4 * dt, [dt, 10.0, 2 * dt])
    assert far[0] is not None and far[1] is None and far[2] is None  # none from the first the plan misses

    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.streamer import SetpointStreamer

    now = [4 * dt]
    streamer = SetpointStreamer(CFG, SimpleNamespace(), None, Counters(), clock=lambda: now[0], t0=0.0)
    assert streamer.offer(3, out.setpoint, far) is None
    keys = []
    for late in (0.0, 0.6, 1.6, 2.6):  # control periods after the plan's time
        now[0] = (4 + late) * dt
        entry = streamer.current()
        keys.append(None if entry is None else entry[0])
    assert keys == [(3, 0), (3, 1), (3, 1), (3, 1)]  # the plan's first stage after it, then no further



def test_no_attitude_goes_out_on_a_state_older_than_max_predict():
    """Telemetry stops: an attitude and thrust planned on an old state would be flown open-loop (in one pilot
    flight the vehicle sank 0.8 m in the 0.5 s before the failsafe). Holds at the last pose go out instead."""
    from slot_companion.runtime.daemon import Counters
    from slot_companion.runtime.streamer import SetpointStreamer
    from slot_companion.runtime.supervisor import Setpoint
    from slot_companion.runtime.telemetry import MAX_PREDICT_S

    now, sent = [100.0], []
    link = SimpleNamespace(autopilot=SimpleNamespace(mode="OFFBOARD"), send=lambda m: sent.append(m.get_type()),
                           target_system=1, target_component=1)  # fmt: skip
    q = euler_to_quat(0.0, 0.0, 0.2)
    arrival = 99.92  # the last state's arrival: telemetry stops then
    telemetry = SimpleNamespace(pos=(0.0, arrival, np.array([1.0, 2.0, 1.5])), att=(0.0, arrival, q),
                                age_s=lambda: now[0] - arrival)  # fmt: skip
    streamer = SetpointStreamer(CFG, link, telemetry, Counters(), clock=lambda: now[0], t0=0.0)
    streamer.set_state("track")
    n_g = CFG.gimbal.n_g
    plan = [Setpoint(100.0 + k * 0.01, q, np.zeros(3), 0.45, np.zeros(n_g), np.zeros(n_g), "sl_mpc")
            for k in range(6)]  # fmt: skip
    assert streamer.offer(1, plan[0], plan[1:]) is None
    kinds = []
    for dt in (0.0, 0.01, 0.03, 0.04):  # the state 0.08, 0.09, 0.11, 0.12 s old; the plan covers them all
        now[0] = 100.0 + dt
        assert streamer.current() is not None
        sent.clear()
        streamer.send_once()
        kinds.append(sent[0])
    assert 0.09 < MAX_PREDICT_S < 0.11
    assert kinds == ["SET_ATTITUDE_TARGET", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
                     "SET_POSITION_TARGET_LOCAL_NED"]  # fmt: skip
    assert streamer.counters.stale_state_holds == 2
    np.testing.assert_allclose([streamer.hold.x, streamer.hold.y, streamer.hold.z], [2.0, 1.0, -1.5])  # NED


def test_telemetry_carries_the_attitude_and_gimbal_to_the_states_time_by_their_rates():
    """Position, attitude and gimbal come in three messages, each with its own time_boot_ms: the state, at the
    older of the position's and attitude's times, has the attitude and the gimbal angles carried back to it (a
    gimbal sweeping at 2 rad/s is 0.06 rad further 30 ms later: the camera rotation a frame is perceived with)."""
    from sitl import mavlink_server as sitl_mav
    from sitl.rotations import matrix_to_quat
    from slot_companion.geometry import gimbal_rotation
    from slot_companion.runtime.telemetry import Telemetry

    link = SimpleNamespace(autopilot=SimpleNamespace(known=True, system_id=1, component_id=1),
                           to_local_time=lambda t: t)  # fmt: skip
    tel = Telemetry(("tilt",), link, clock=lambda: 10.0)
    q_ned = sitl_mav.quat_enu_flu_to_ned_frd(euler_to_quat(0.0, 0.0, 0.3))
    w_frd = sitl_mav.flu_to_frd(np.array([0.0, 0.0, 1.0]))  # yawing left at 1 rad/s
    q_g = sitl_mav.quat_body_flu_to_frd(matrix_to_quat(gimbal_rotation([-0.5], ("tilt",))))
    msgs = (mav.MAVLink_local_position_ned_message(9_950, 1.0, 2.0, -1.5, 0.0, 0.0, 0.0),
            mav.MAVLink_attitude_quaternion_message(9_960, *q_ned, *w_frd, [0.0] * 4),
            mav.MAVLink_gimbal_device_attitude_status_message(0, 0, 9_980, mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME,
                                                              list(q_g), 0.0, -2.0, 0.0, 0, math.nan, math.nan, 1))
    for m in msgs:  # tilt rate +2 rad/s: FRD pitch rate -2
        m._header = SimpleNamespace(srcSystem=1, srcComponent=1)
        tel.on_message(m)
    s = tel.vehicle_state()
    assert math.isclose(s.t_s, 9.95)
    np.testing.assert_allclose(s.gimbal_angles_rad, [-0.5 - 2.0 * 0.03], atol=1e-6)
    np.testing.assert_allclose(quat_to_euler(s.q_wb), [0.0, 0.0, 0.3 - 1.0 * 0.01], atol=1e-6)
    # a gimbal status stamped 0 (a device that leaves time_boot_ms unset): taken at its arrival (10.0 s), not
    # refused as a clock step back
    zero = mav.MAVLink_gimbal_device_attitude_status_message(0, 0, 0, mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME,
                                                             list(q_g), 0.0, -2.0, 0.0, 0, math.nan, math.nan, 1)
    zero._header = SimpleNamespace(srcSystem=1, srcComponent=1)
    tel.on_message(zero)
    assert tel.rejected == 0
    np.testing.assert_allclose(tel.vehicle_state().gimbal_angles_rad, [-0.5 - 2.0 * 0.05], atol=1e-6)


def test_the_service_freezes_the_heap_built_before_it_flies_and_thaws_it_after(tmp_path, monkeypatch):
    """What exists when the daemon starts (the pipeline, the link, the modules) is frozen out of the garbage
    collector while it flies (a full collection of fly's heap in flight took 38-45 ms, a setpoint gap; frozen,
    0.5-1.7 ms: what is left is new), and given back when the session ends."""
    import asyncio
    import gc
    import socket

    from slot_companion.runtime import service
    from slot_companion.runtime.mission import MissionResult

    seen = {}

    class Probe:  # the daemon, reduced to what serve() calls
        def __init__(self, *args, **kwargs) -> None:
            pass

        async def run(self):
            seen["frozen"], seen["tracked"] = gc.get_freeze_count(), len(gc.get_objects())
            return MissionResult("completed")

    monkeypatch.setattr(service, "CompanionDaemon", Probe)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert gc.get_freeze_count() == 0
    result, _ = asyncio.run(service.serve(CFG, url=f"udpin:127.0.0.1:{port}", pipeline=object(),
                                          log_dir=str(tmp_path), install_signal_handlers=False))  # fmt: skip
    assert result.ok
    assert seen["frozen"] > 10_000 and seen["tracked"] < 0.1 * seen["frozen"], seen
    assert gc.get_freeze_count() == 0
