"""End to end: an unmodified MAVSDK 4 client flies the SITL offboard with position and velocity setpoints.

The calls are those of MAVSDK-Python's examples offboard_position_ned.py and offboard_velocity_ned.py:
arm, set an initial setpoint, offboard.start(), a few setpoints, offboard.stop(), then the other
example from the hover, then land. Checked on the SITL's ground truth (converted to NED). Real time, ~30 s.
"""

import asyncio
import math
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from test_sitl_mavsdk import _first, _free_udp_port

from sitl.mavlink_server import enu_to_ned
from sitl.rotations import matrix_to_euler_zyx
from sitl.runner import RunnerOptions, start_in_thread

POS_TOL_M = 0.2
VEL_TOL_M_S = 0.1


def _heading_ned_deg(v) -> float:
    return math.degrees(math.pi / 2 - matrix_to_euler_zyx(v.R_wb)[2]) % 360.0


def _angle_diff_deg(a, b) -> float:
    return (a - b + 180.0) % 360.0 - 180.0


async def _reach(v, target_ned, timeout_s=15.0, hold_s=1.5) -> float:
    """Wait until the vehicle is settled (true speed < 0.05 m/s) within POS_TOL_M of ``target_ned``
    (true NED position), then ``hold_s`` more; return the error then (m)."""
    target = np.array(target_ned, dtype=float)
    t_end = time.monotonic() + timeout_s
    while True:
        err = float(np.linalg.norm(enu_to_ned(v.pos_w_m) - target))
        if err < POS_TOL_M and np.linalg.norm(v.vel_w_m_s) < 0.05:
            await asyncio.sleep(hold_s)
            return float(np.linalg.norm(enu_to_ned(v.pos_w_m) - target))
        assert time.monotonic() < t_end, f"not settled within {POS_TOL_M} m of {target} (at {enu_to_ned(v.pos_w_m)})"
        await asyncio.sleep(0.05)


async def _velocity_window(v, vel_ned, seconds=1.0) -> float:
    """Largest |true NED velocity - vel_ned| (m/s) over ``seconds``."""
    worst, t_end = 0.0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        worst = max(worst, float(np.linalg.norm(enu_to_ned(v.vel_w_m_s) - np.array(vel_ned))))
        await asyncio.sleep(0.05)
    return worst


@pytest.mark.slow
@pytest.mark.asyncio
async def test_unmodified_mavsdk_client_flies_offboard_position_and_velocity_ned():
    port = _free_udp_port()
    runner, thread, stop = start_in_thread(
        RunnerOptions(scenario=None, camera=False, endpoints=(f"udpout:127.0.0.1:{port}",))
    )
    v = runner.vehicle
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await drone.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await drone.first_autopilot(timeout_s=10.0)
        assert system is not None
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await _first(tel.subscribe_health(), lambda h: h.is_armable and h.is_local_position_ok, 10.0)

        # offboard_position_ned.py: arm on the ground, initial setpoint, start, fly, stop
        await action.arm()
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()  # was COMMAND_DENIED: SET_POSITION_TARGET_LOCAL_NED was not proof of life
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "OFFBOARD", 3.0)
        errors = []
        for n, e, d, yaw_deg in ((0.0, 0.0, -2.0, 0.0), (2.0, 0.0, -2.0, 90.0), (2.0, 1.5, -2.5, 180.0)):
            await offboard.set_position_ned(PositionNedYaw(n, e, d, yaw_deg))
            errors.append(await _reach(v, (n, e, d)))
            assert abs(_angle_diff_deg(_heading_ned_deg(v), yaw_deg)) < 2.0
        print("MAVSDK set_position_ned: error 1.5 s after settling (m):", ", ".join(f"{x:.3f}" for x in errors))
        assert max(errors) < 0.1 and v.mode == "OFFBOARD"
        await offboard.stop()
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "HOLD", 3.0)

        # offboard_velocity_ned.py, from the hover: initial setpoint, start, fly, stop
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "OFFBOARD", 3.0)
        worst = []
        for vel_ned, yaw_deg in (((1.0, 0.0, 0.0), 90.0), ((0.0, -0.8, -0.3), 270.0), ((0.0, 0.0, 0.0), 270.0)):
            await offboard.set_velocity_ned(VelocityNedYaw(*vel_ned, yaw_deg))
            await asyncio.sleep(2.5)  # accelerate and turn
            worst.append(await _velocity_window(v, vel_ned))
            assert abs(_angle_diff_deg(_heading_ned_deg(v), yaw_deg)) < 2.0
        print("MAVSDK set_velocity_ned: worst velocity error over 1 s (m/s):", ", ".join(f"{x:.3f}" for x in worst))
        assert max(worst) < VEL_TOL_M_S and v.mode == "OFFBOARD"
        await offboard.stop()
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "HOLD", 3.0)

        await action.land()
        await _first(tel.subscribe_in_air(), lambda in_air: not in_air, 15.0)
        await _first(tel.subscribe_armed(), lambda armed: not armed, 5.0)
        s = runner.mavlink.stats
        assert s["unsupported_setpoints"] == 0 and s["bad_values"] == 0 and s["handler_errors"] == 0
    finally:
        drone.destroy()
        stop.set()
        thread.join(5.0)
        runner.close()
