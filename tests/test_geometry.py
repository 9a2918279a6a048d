"""Property tests of rotations and frame conversions."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from slot_companion import geometry as g

angle = st.floats(-np.pi, np.pi, allow_nan=False)
coord = st.floats(-100.0, 100.0, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)
quat = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(g.quat_normalize)
)
settings.register_profile("ci", max_examples=150, deadline=None, derandomize=True)
settings.load_profile("ci")


def assert_same_rotation(qa, qb, atol=1e-9):
    """q and -q are the same rotation."""
    assert np.allclose(qa, qb, atol=atol) or np.allclose(qa, -np.asarray(qb), atol=atol), (qa, qb)


@given(quat)
def test_quaternion_matrix_round_trip(q):
    R = g.quat_to_rot(q)
    assert g.is_rotation(R)
    assert_same_rotation(g.rot_to_quat(R), q)
    assert g.rot_to_quat(R)[0] >= 0.0


@given(quat, quat, vec3)
def test_quaternion_product_composes_rotations(a, b, v):
    np.testing.assert_allclose(g.quat_to_rot(g.quat_mul(a, b)), g.quat_to_rot(a) @ g.quat_to_rot(b), atol=1e-9)
    np.testing.assert_allclose(g.quat_rotate(g.quat_mul(a, g.quat_conj(a)), v), v, atol=1e-9)


@given(angle, st.floats(-1.5, 1.5), angle)
def test_euler_round_trip(roll, pitch, yaw):
    np.testing.assert_allclose(g.quat_to_euler(g.euler_to_quat(roll, pitch, yaw)), [roll, pitch, yaw], atol=1e-8)


@given(vec3, vec3)
def test_skew_is_cross_product(a, b):
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-9)
    np.testing.assert_allclose(g.skew(a).T, -g.skew(a))


def test_axis_angle_and_elementary_rotations():
    np.testing.assert_allclose(g.quat_to_rot(g.quat_from_axis_angle([0, 0, 1], 0.3)), g.rot_z(0.3), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rot(g.quat_from_axis_angle([0, 1, 0], -0.7)), g.rot_y(-0.7), atol=1e-12)
    np.testing.assert_allclose(g.rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert abs(g.rotation_angle(g.rot_y(0.4)) - 0.4) < 1e-12


@given(vec3)
def test_enu_ned_and_flu_frd_round_trips(v):
    np.testing.assert_allclose(g.ned_to_enu(g.enu_to_ned(v)), v)
    np.testing.assert_allclose(g.frd_to_flu(g.flu_to_frd(v)), v)
    np.testing.assert_allclose(g.cv_to_cam(g.cam_to_cv(v)), v, atol=1e-12)


def test_frame_conventions():
    # east in ENU is +y in NED; up is -z.
    np.testing.assert_allclose(g.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])
    np.testing.assert_allclose(g.enu_to_ned([0.0, 0.0, 2.0]), [0.0, 0.0, -2.0])
    # the paper's optical axis (+x) is OpenCV's +z; its "left" (+y) is OpenCV's -x; "up" is -y.
    np.testing.assert_allclose(g.cam_to_cv([1.0, 0.0, 0.0]), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(g.cam_to_cv([0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(g.cam_to_cv([0.0, 0.0, 1.0]), [0.0, -1.0, 0.0])


@given(quat, vec3)
def test_attitude_conversion_matches_vector_conversions(q, v_body_flu):
    """R_NED^FRD applied to a FRD vector equals R_W^B applied to the FLU vector, seen in NED."""
    q_ned = g.quat_enu_flu_to_ned_frd(q)
    lhs = g.quat_rotate(q_ned, g.flu_to_frd(v_body_flu))
    rhs = g.enu_to_ned(g.quat_rotate(q, v_body_flu))
    np.testing.assert_allclose(lhs, rhs, atol=1e-8)
    assert_same_rotation(g.quat_ned_frd_to_enu_flu(q_ned), q)


def test_level_yaw_conventions():
    # Facing north in ENU (yaw +90 deg about up) is yaw 0 in NED; facing east is yaw +90 deg in NED.
    north = g.euler_to_quat(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(g.quat_to_euler(g.quat_enu_flu_to_ned_frd(north)), [0, 0, 0], atol=1e-9)
    east = g.euler_to_quat(0.0, 0.0, 0.0)
    np.testing.assert_allclose(g.quat_to_euler(g.quat_enu_flu_to_ned_frd(east)), [0, 0, np.pi / 2], atol=1e-9)
    # nose up in FLU (negative rotation about +y left) is positive pitch in FRD.
    nose_up = g.euler_to_quat(0.0, -0.2, 0.0)
    np.testing.assert_allclose(g.quat_to_euler(g.quat_enu_flu_to_ned_frd(nose_up))[1], 0.2, atol=1e-9)


@given(st.floats(-1.5, 1.5), angle)
def test_gimbal_rotation(tilt, pan):
    R1 = g.gimbal_rotation([tilt], ["tilt"])
    assert g.is_rotation(R1)
    c = R1[:, 0]
    # positive tilt looks down; the view stays in the body x-z plane.
    np.testing.assert_allclose(c, [np.cos(tilt), 0.0, -np.sin(tilt)], atol=1e-12)
    R2 = g.gimbal_rotation([pan, tilt], ["pan", "tilt"])
    np.testing.assert_allclose(R2, g.rot_z(pan) @ g.rot_y(tilt), atol=1e-12)
    np.testing.assert_allclose(g.view_vector(np.eye(3), [pan, tilt], ["pan", "tilt"]), R2[:, 0], atol=1e-12)


def test_gimbal_rejects_bad_axes():
    import pytest

    with pytest.raises(ValueError):
        g.gimbal_rotation([0.1], ["roll"])
    with pytest.raises(ValueError):
        g.gimbal_rotation([0.1, 0.2], ["tilt"])
    with pytest.raises(ValueError):
        g.quat_normalize([0.0, 0.0, 0.0, 0.0])
