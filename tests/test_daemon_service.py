"""The daemon against the in-process SITL (auto mode, named explicitly) with scripted pipelines: the thrust map
learns a hover thrust 10 % off its seed, the gimbal is watched and released, and lax offboard-loss parameters are
refused before arming. (A hung solver: tests/test_process_faults.py.)"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.runner import RunnerOptions, start_in_thread
from slot_companion.config import load_config
from slot_companion.geometry import euler_to_quat, quat_to_euler
from slot_companion.mavlink.link import MavlinkLink
from slot_companion.runtime.daemon import CompanionDaemon
from slot_companion.runtime.flight_log import FlightLog
from slot_companion.runtime.mission import Mission
from slot_companion.runtime.pipeline import CycleOutputs, Setpoint

pytestmark = pytest.mark.realtime  # against the wall clock: alone on the machine (conftest.py)


class AltitudeHold:
    """Level attitude, collective thrust from a PD on altitude through the model's hover thrust (the config's)."""

    def __init__(self, cfg, z_ref_m: float) -> None:
        self.cfg, self.z_ref = cfg, z_ref_m

    def reset(self) -> None:
        pass

    def step(self, inputs):
        v = inputs.vehicle
        n_g = self.cfg.gimbal.n_g
        if v is None:
            return CycleOutputs(None, {"mode": "no_state"})
        a = 3.0 * (self.z_ref - v.pos_w_m[2]) - 2.5 * v.vel_w_m_s[2]
        thrust = self.cfg.vehicle.hover_thrust * (1.0 + a / self.cfg.vehicle.gravity_m_s2)
        yaw = float(quat_to_euler(v.q_wb)[2])
        sp = Setpoint(inputs.t_s, euler_to_quat(0.0, 0.0, yaw), np.zeros(3), float(np.clip(thrust, 0.1, 0.9)),
                      np.full(n_g, 0.3), np.zeros(n_g), "sl_mpc")  # fmt: skip
        return CycleOutputs(sp, {"mode": "track", "supervisor": {"consecutive_failures": 0}})


async def _session(tmp_path, pipeline, duration_s, *, during=None, params=None, extra=(), mission=None):
    """One auto session against a fresh in-process SITL; ``during(d, runner)`` runs once OFFBOARD is reached;
    ``mission`` more ``Mission`` fields."""
    cfg = load_config([], ["runtime.flight_altitude_m=1.5", f"runtime.state_dir={tmp_path}", *extra])
    link = await MavlinkLink("udpin:127.0.0.1:0").start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    runner, thread, stop = start_in_thread(RunnerOptions(scenario=None, camera=False, endpoints=(
        f"udpout:127.0.0.1:{link.local_address[1]}", f"udpout:127.0.0.1:{gcs.getsockname()[1]}")))  # fmt: skip
    for k, v in (params or {}).items():
        runner.vehicle.autopilot.params[k] = v
    flight_log = FlightLog(tmp_path, cfg)
    d = CompanionDaemon(cfg, pipeline(cfg), link, flight_log=flight_log, start_mode="auto",
                        mission=Mission(duration_s=duration_s, **(mission or {})))  # fmt: skip
    samples = []
    try:
        task = asyncio.create_task(d.run())
        while d.phase != "offboard" and not task.done():  # noqa: ASYNC110 - polling another object's state
            await asyncio.sleep(0.02)
        if during is not None and not task.done():
            await during(d, runner, gcs)
        while not task.done():
            samples.append((d.now(), runner.vehicle.pos_w_m[2], d.hover.h))  # world z (m), like the pipeline's
            await asyncio.sleep(0.05)  # noqa: ASYNC110 - sampling the SITL while the session runs
        result = task.result()
        await asyncio.sleep(0.3)  # the SITL's state after the session ended (a release is ACKed before the end)
        d.final_gimbal_primary = runner.mavlink.gimbal_control.primary
    finally:
        stop.set()
        thread.join(5.0)
        await link.close()
        flight_log.close()
        gcs.close()
        runner.close()
    return d, result, runner, np.asarray(samples)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_the_thrust_map_learns_a_hover_thrust_10_percent_off_its_seed(tmp_path):
    true_hover = 0.45  # the SITL airframe's (sitl/airframes/default.yaml)
    seed = round(true_hover * 1.1, 4)  # its MPC_THR_HOVER parameter says 10 % more (a stale airframe setting)
    d, result, runner, s = await _session(tmp_path, lambda c: AltitudeHold(c, 1.6), 11.0,
                                          params={"MPC_THR_HOVER": seed})  # fmt: skip
    assert result.status == "completed", result.reason
    assert d.hover.seed == pytest.approx(seed, abs=1e-4)
    t_off = result.timings["phase_offboard"]
    err = np.abs(s[:, 2] - true_hover) / true_hover
    converged = s[(err < 0.02) & (s[:, 0] > t_off)]
    assert converged.size, "the estimate never came within 2 %"
    t_conv = converged[0, 0] - t_off
    hover = s[(s[:, 0] > t_off + 5.0) & (s[:, 0] < t_off + 10.0)]  # (within 2 % 0.1 s after OFFBOARD, measured)
    alt_err = np.max(np.abs(hover[:, 1] - 1.6))
    print(f"hover thrust: seed {seed}, true {true_hover}, estimate {d.hover.h:.4f} after the flight; within 2 % "
          f"{t_conv:.1f} s after OFFBOARD; altitude error over 5 s of hover {alt_err:.3f} m")
    assert t_conv < 5.0 and np.all(err[s[:, 0] > t_off + 5.0] < 0.02)
    assert alt_err < 0.1


@pytest.mark.slow
@pytest.mark.asyncio
async def test_the_gimbal_is_watched_given_up_to_another_controller_and_released(tmp_path):
    async def ground_station_takes_the_gimbal(d, runner, gcs):
        await asyncio.sleep(1.0)
        assert d.streamer.gimbal_owned and runner.mavlink.gimbal_control.primary == (1, 191)
        gcs_mav = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        msg = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 0, 255, 190, -1, -1,
                                               math.nan, math.nan, 0)  # fmt: skip
        sitl_port = runner.mavlink.endpoints[1].sock.getsockname()[1]
        gcs.sendto(msg.pack(gcs_mav), ("127.0.0.1", sitl_port))
        t0 = time.monotonic()
        while d.streamer.gimbal_owned and time.monotonic() - t0 < 3.0:  # noqa: ASYNC110 - another object's state
            await asyncio.sleep(0.05)

    d, result, runner, _ = await _session(tmp_path, lambda c: AltitudeHold(c, 1.5), 4.0,
                                          during=ground_station_takes_the_gimbal)  # fmt: skip
    assert result.status == "completed", result.reason
    assert "gimbal_lost" in result.timings and d.counters.gimbal_lost == 1
    assert d.final_gimbal_primary == (255, 190)  # the companion never took it back ...
    assert "gimbal_released" not in result.timings  # ... nor released what it no longer had

    d2, result2, runner2, _ = await _session(tmp_path, lambda c: AltitudeHold(c, 1.5), 2.0)
    assert result2.status == "completed" and "gimbal_released" in result2.timings
    assert d2.final_gimbal_primary == (0, 0)  # released on exit


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("params", "reason"),
    [({"COM_OF_LOSS_T": 5.0}, "COM_OF_LOSS_T 5 s is longer"), ({"COM_OBL_RC_ACT": 6}, "COM_OBL_RC_ACT 6")],
)
async def test_lax_offboard_loss_parameters_are_refused_before_arming(tmp_path, params, reason):
    d, result, runner, _ = await _session(tmp_path, lambda c: AltitudeHold(c, 1.5), 5.0, params=params)
    assert result.status == "refused" and reason in result.reason, result.reason
    assert not any(msg == "armed" for _, msg in runner.vehicle.autopilot.events)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_flown_on_vision_without_a_visual_estimate_the_mission_never_enters_offboard_and_lands(tmp_path):
    """``runtime.state_source: vision`` and no visual estimate (here no camera at all): the mission waits
    ``Mission.vision_ready_s`` after the take-off for one, then lands without OFFBOARD. Before, it entered OFFBOARD
    and the navigation-invalid failsafe ended the flight there."""
    d, result, runner, _ = await _session(tmp_path, lambda c: AltitudeHold(c, 1.5), 5.0,
                                          extra=("runtime.state_source=vision",), mission={"vision_ready_s": 1.5})
    assert result.status == "refused", (result.status, result.reason)
    assert "no visual estimate to fly on 1.5 s after the take-off" in result.reason
    assert "offboard_refused" in result.timings and "phase_offboard" not in result.timings
    assert "landed" in result.timings and not runner.vehicle.autopilot.armed
    assert not any("OFFBOARD" in msg for _, msg in runner.vehicle.autopilot.events), runner.vehicle.autopilot.events
