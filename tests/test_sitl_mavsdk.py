"""End to end: an unmodified MAVSDK 4 client (mavsdk.asyncio) flies the SITL over UDP.

Connects, sees it healthy, arms, takes off to 1.5 m, flies offboard with set_attitude and then
set_attitude_rate, moves the camera with the gimbal plugin, checks position and attitude telemetry
against the SITL's ground truth (converted to NED/FRD), lands and disarms. Real time, ~20 s.
"""

import asyncio
import math
import socket

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.gimbal import ControlMode, GimbalAsync, GimbalMode, SendMode
from mavsdk.asyncio.plugins.offboard import Attitude, AttitudeRate, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from sitl.mavlink_server import enu_to_ned, quat_enu_flu_to_ned_frd
from sitl.rotations import matrix_to_euler_zyx, quat_to_rot
from sitl.runner import RunnerOptions, start_in_thread


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def _first(gen, cond, timeout_s):
    async with asyncio.timeout(timeout_s):
        async for item in gen:
            if cond(item):
                return item


def _truth_euler_ned_deg(vehicle):
    return np.degrees(matrix_to_euler_zyx(quat_to_rot(quat_enu_flu_to_ned_frd(vehicle.q_wb))))


@pytest.mark.slow
@pytest.mark.asyncio
async def test_unmodified_mavsdk_client_flies_the_sitl():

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
        tel, action, offboard, gimbal = (
            TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), GimbalAsync(system),
        )  # fmt: skip

        await _first(
            tel.subscribe_health(),
            lambda h: h.is_armable and h.is_global_position_ok and h.is_home_position_ok and h.is_local_position_ok,
            10.0,
        )
        await action.set_takeoff_altitude(1.5)
        assert v.autopilot.params["MIS_TAKEOFF_ALT"] == 1.5
        await action.arm()
        await _first(tel.subscribe_armed(), bool, 3.0)
        await action.takeoff()
        await _first(tel.subscribe_in_air(), bool, 5.0)
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "HOLD", 10.0)  # takeoff done -> loiter
        await asyncio.sleep(1.0)
        assert v.pos_w_m[2] - v.autopilot.home_pos_w_m[2] == pytest.approx(1.5, abs=0.1)

        # offboard, attitude: roll 5 deg (right wing down) at the current heading
        yaw_deg = float(_truth_euler_ned_deg(v)[2])
        thrust = v.af.hover_thrust / math.cos(math.radians(5.0))
        await offboard.set_attitude(Attitude(5.0, 0.0, yaw_deg, thrust))
        await offboard.start()
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "OFFBOARD", 3.0)
        await asyncio.sleep(1.0)
        assert v.mode == "OFFBOARD"
        roll, _, yaw = _truth_euler_ned_deg(v)
        assert roll == pytest.approx(5.0, abs=0.5) and yaw == pytest.approx(yaw_deg, abs=1.0)

        # offboard, body rates: yaw at 20 deg/s (FRD: clockwise seen from above)
        await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 20.0, v.af.hover_thrust))
        await asyncio.sleep(1.0)
        assert -v.omega_b_rad_s[2] == pytest.approx(math.radians(20.0), abs=math.radians(2.0))
        assert v.mode == "OFFBOARD"
        yaw_deg = float(_truth_euler_ned_deg(v)[2])
        await offboard.set_attitude(Attitude(0.0, 0.0, yaw_deg, v.af.hover_thrust))  # level again, keep heading
        await asyncio.sleep(1.0)

        # the camera with the gimbal plugin
        glist = await gimbal.gimbal_list()
        assert len(glist.gimbals) == 1
        gid = glist.gimbals[0].gimbal_id
        await gimbal.take_control(gid, ControlMode.PRIMARY)
        await gimbal.set_angles(gid, 0.0, -30.0, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)
        att = await _first(
            gimbal.subscribe_attitude(), lambda a: abs(a.euler_angle_forward.pitch_deg + 30.0) < 0.5, 3.0
        )
        assert att.gimbal_id == gid
        assert v.gimbal_angles_rad[0] == pytest.approx(math.radians(30.0), abs=math.radians(0.5))
        assert v.R_w_c[2, 0] == pytest.approx(-math.sin(math.radians(30.0)), abs=0.02)  # optical axis 30 deg down

        # telemetry agrees with ground truth (NED / FRD)
        for _ in range(5):
            pv = await tel.position_velocity_ned()
            truth_ned = enu_to_ned(v.pos_w_m)
            tel_ned = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            assert np.allclose(tel_ned, truth_ned, atol=0.05)
            eu = await tel.attitude_euler()
            truth = _truth_euler_ned_deg(v)
            assert eu.roll_deg == pytest.approx(truth[0], abs=1.0) and eu.pitch_deg == pytest.approx(truth[1], abs=1.0)
            assert (eu.yaw_deg - truth[2] + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1.0)
            await asyncio.sleep(0.1)

        await offboard.stop()
        await _first(tel.subscribe_flight_mode(), lambda m: m.name == "HOLD", 3.0)
        await action.land()
        await _first(tel.subscribe_in_air(), lambda in_air: not in_air, 10.0)
        await _first(tel.subscribe_armed(), lambda armed: not armed, 5.0)  # PX4-like auto-disarm
        assert not v.armed and v.in_contact
        assert runner.mavlink.stats["handler_errors"] == 0 and runner.mavlink.stats["malformed"] == 0
    finally:
        drone.destroy()
        stop.set()
        thread.join(5.0)
        runner.close()
