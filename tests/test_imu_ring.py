"""The IMU path of the daemon's perception process: HIGHRES_IMU decoded (FRD -> FLU, corrupt refused) and the
shared ring that carries the readings to the perception process without ever blocking the writer; the state's
attitude carried to each frame's time there."""

from __future__ import annotations

import math
import multiprocessing as mp
from types import SimpleNamespace

import numpy as np
import pytest

from slot_companion.mavlink.convert import ImuReading, TelemetryRejected, highres_imu
from slot_companion.runtime.perception_worker import ImuRing


def _msg(t_us=4_000_000, gyro=(0.1, 0.2, 0.3), acc=(0.5, -0.25, -9.81)):
    return SimpleNamespace(time_usec=t_us, xgyro=gyro[0], ygyro=gyro[1], zgyro=gyro[2],
                           xacc=acc[0], yacc=acc[1], zacc=acc[2])  # fmt: skip


def test_highres_imu_is_flu_and_corrupt_readings_are_refused():
    r = highres_imu(_msg())
    assert r.t_s == 4.0
    np.testing.assert_allclose(r.gyro_rad_s, [0.1, -0.2, -0.3])  # FRD -> FLU: y, z flip
    np.testing.assert_allclose(r.accel_m_s2, [0.5, 0.25, 9.81])  # level at rest: +g up the body z
    for bad in (_msg(gyro=(math.nan, 0, 0)), _msg(acc=(0, math.inf, 0)), _msg(gyro=(0, 0, 50.0)),
                _msg(acc=(0, 0, -200.0))):  # fmt: skip
        with pytest.raises(TelemetryRejected):
            highres_imu(bad)


def _r(i: int) -> ImuReading:
    return ImuReading(i * 0.004, np.array([i, 0.0, 0.0]), np.array([0.0, 0.0, 9.81 + i]))


def test_the_ring_hands_over_every_reading_in_order_and_counts_what_an_overrun_loses():
    ring = ImuRing(mp.get_context("spawn"), size=8)
    for i in range(5):
        ring.push(_r(i))
    got, seen, lost = ring.read(0)
    assert [g.t_s for g in got] == [i * 0.004 for i in range(5)] and seen == 5 and lost == 0
    np.testing.assert_array_equal(got[3].gyro_rad_s, [3.0, 0.0, 0.0])
    assert ring.read(seen) == ([], 5, 0)  # nothing new
    for i in range(5, 25):  # 20 more into 8 rows: the reader, 20 behind, loses the 12 oldest
        ring.push(_r(i))
    got, seen, lost = ring.read(seen)
    assert [round(g.t_s / 0.004) for g in got] == list(range(17, 25)) and seen == 25 and lost == 12
    np.testing.assert_array_equal(got[-1].accel_m_s2, [0.0, 0.0, 9.81 + 24])


def test_the_camera_attitude_is_carried_to_the_frame_time_by_the_rates():
    """The state the perception process holds is stamped at another time than its frame: during a gimbal sweep
    (2 rad/s) 30 ms are 0.06 rad, which made the VIO's gate refuse frame after frame. Its attitude and gimbal are
    carried to the frame's time, either way, at most FRAME_STATE_MAX_DT_S."""
    from slot_companion.geometry import euler_to_quat, quat_to_euler
    from slot_companion.runtime.perception_worker import FRAME_STATE_MAX_DT_S, attitude_at_frame

    q0 = euler_to_quat(0.0, 0.0, 0.3)
    q, g = attitude_at_frame(q0, [0.5], [0.0, 0.0, 1.0], [2.0], -0.03)  # the frame 30 ms before the state
    np.testing.assert_allclose(g, [0.44], atol=1e-12)
    np.testing.assert_allclose(quat_to_euler(q), [0.0, 0.0, 0.27], atol=1e-9)
    q, g = attitude_at_frame(q0, [0.5], [0.0, 0.0, 1.0], [2.0], 1.0)  # clipped
    np.testing.assert_allclose(g, [0.5 + 2.0 * FRAME_STATE_MAX_DT_S], atol=1e-12)
    q, g = attitude_at_frame(q0, [0.5], [0.0, 0.0, 1.0], [2.0], float("nan"))  # unknown state time: as it is
    np.testing.assert_allclose(g, [0.5])
    np.testing.assert_allclose(q, q0)


def test_each_frame_gets_the_state_at_its_own_time_from_the_state_ring():
    """A perception process behind its camera perceives a frame 0.3 s older than the newest state: the gimbal
    angle, attitude and position at the frame are the ones at that time (interpolated between the states around
    it), not the newest state's carried back over at most FRAME_STATE_MAX_DT_S (0.1-0.2 rad off in a gimbal sweep
    of a starved flight, which the VIO took for a body tilt). Beyond the ring's span: the newest state, as before."""
    from slot_companion.geometry import euler_to_quat, quat_to_euler
    from slot_companion.runtime.perception_worker import StateRing

    ring = StateRing(mp.get_context("spawn"), n_g=1, size=64)
    assert ring.at(1.0) is None and ring.newest_t() is None  # no state yet
    for k in range(100):  # 100 Hz: yaw 1 rad/s, gimbal 0.5 rad/s, flying +x at 2 m/s; 36 overwritten
        t = 10.0 + 0.01 * k
        ring.push(np.r_[t, 2.0 * (t - 10.0), 0, 1.5, euler_to_quat(0, 0, t - 10.0), -0.5 * (t - 10.0),
                        2.0, 0, 0, 0, 0, 1.0, -0.5])  # fmt: skip
    row, t_state = ring.at(10.695)  # 0.295 s behind the newest (10.99), between two states
    assert t_state == 10.695
    np.testing.assert_allclose(row[8], -0.5 * 0.695, atol=1e-12)  # gimbal
    np.testing.assert_allclose(quat_to_euler(row[4:8]), [0, 0, 0.695], atol=1e-4)
    np.testing.assert_allclose(row[1:4], [1.39, 0, 1.5], atol=1e-12)
    row, t_state = ring.at(10.2)  # older than the ring holds: the newest
    assert t_state == 10.99 and math.isclose(row[8], -0.5 * 0.99)
    row, t_state = ring.at(11.5)  # newer than every state: the newest (carried by attitude_at_frame)
    assert t_state == 10.99 and ring.newest_t() == 10.99
    ring.push(np.r_[math.nan, np.zeros(3), 1, 0, 0, 0, 0, np.zeros(6), 0])  # a state of unknown time
    row, t_state = ring.at(10.695)
    assert t_state is None and row[4] == 1.0 and ring.newest_t() is None  # the newest, as is
