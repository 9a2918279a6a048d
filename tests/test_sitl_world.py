"""SITL world: object motions, ground layout and texture, scenario files and their validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from sitl.objects import EllipseMotion, GroundRobot, LineMotion, StaticMotion, WaypointMotion
from sitl.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_names
from sitl.world import WHITE, Area, WorldLayout, build_world, procedural_texture

ROOT = Path(__file__).resolve().parents[1]


def _num_velocity(robot: GroundRobot, t: float, h: float = 1e-4) -> np.ndarray:
    return (robot.position_w_m(t + h) - robot.position_w_m(t)) / h


# -- object motion ---------------------------------------------------------------------------------


def test_static_object_stays_put():
    robot = GroundRobot(motion=StaticMotion((1.0, -2.0), 0.7))
    for t in (0.0, 3.3, 100.0):
        np.testing.assert_allclose(robot.position_w_m(t), [1.0, -2.0, robot.height_m / 2])
        np.testing.assert_allclose(robot.velocity_w_m_s(t), 0.0)
        assert robot.yaw_rad(t) == pytest.approx(0.7)
    np.testing.assert_allclose(robot.tag_centre_w_m(1.0), [1.0, -2.0, robot.height_m])


def test_line_waits_moves_and_stops():
    robot = GroundRobot(motion=LineMotion((-3.0, 1.0), math.radians(30), 0.25, length_m=2.0, t_start_s=5.0))
    u = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    start = np.array([-3.0, 1.0, robot.height_m / 2])
    np.testing.assert_allclose(robot.position_w_m(2.0), start)
    np.testing.assert_allclose(robot.velocity_w_m_s(2.0), 0.0)
    for t in (5.0, 6.0, 9.5, 12.9):
        np.testing.assert_allclose(robot.position_w_m(t), start + 0.25 * (t - 5.0) * u, atol=1e-12)
        np.testing.assert_allclose(robot.velocity_w_m_s(t), 0.25 * u, atol=1e-12)
        np.testing.assert_allclose(_num_velocity(robot, t), robot.velocity_w_m_s(t), atol=1e-6)
        assert robot.yaw_rad(t) == pytest.approx(math.radians(30))
    np.testing.assert_allclose(robot.position_w_m(20.0), start + 2.0 * u, atol=1e-12)  # 2 m, then stopped
    np.testing.assert_allclose(robot.velocity_w_m_s(20.0), 0.0)


@pytest.mark.parametrize("clockwise", [False, True])
def test_ellipse_constant_speed_on_the_curve(clockwise):
    m = EllipseMotion((1.0, 2.0), (2.0, 1.2), rotation_rad=0.4, speed_m_s=0.25, phase_rad=0.3, clockwise=clockwise)
    robot = GroundRobot(motion=m)
    c, s = math.cos(0.4), math.sin(0.4)
    ts = np.linspace(0.0, m.period_s, 97)
    pos = np.array([robot.position_w_m(t) for t in ts])
    local = (pos[:, :2] - [1.0, 2.0]) @ np.array([[c, -s], [s, c]])  # back to the ellipse's own axes
    np.testing.assert_allclose((local[:, 0] / 2.0) ** 2 + (local[:, 1] / 1.2) ** 2, 1.0, atol=1e-5)
    np.testing.assert_allclose(local[0], [2.0 * math.cos(0.3), 1.2 * math.sin(0.3)], atol=1e-4)  # phase
    np.testing.assert_allclose(pos[-1], pos[0], atol=1e-6)  # one period closes the loop
    for t in ts[:-1:8]:
        v = robot.velocity_w_m_s(t)
        assert np.linalg.norm(v) == pytest.approx(0.25, rel=1e-9)
        np.testing.assert_allclose(_num_velocity(robot, t), v, atol=2e-4)
        assert robot.yaw_rad(t) == pytest.approx(math.atan2(v[1], v[0]))
    # direction: angular momentum about the centre has the sign of the turning sense
    r = pos[5, :2] - [1.0, 2.0]
    v = robot.velocity_w_m_s(ts[5])[:2]
    assert (r[0] * v[1] - r[1] * v[0] < 0) == clockwise
    # Ramanujan's perimeter agrees with the arc-length table
    a, b = 2.0, 1.2
    h = ((a - b) / (a + b)) ** 2
    assert m.perimeter_m == pytest.approx(math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h))), rel=1e-6)


def test_waypoints_piecewise_linear_with_holds_and_heading():
    pts = ((1.0, 0.0, 0.0), (3.0, 2.0, 0.0), (4.0, 2.0, 0.0), (6.0, 2.0, 2.0))  # east, stop, north
    robot = GroundRobot(motion=WaypointMotion(pts, t_start_s=10.0))
    h = robot.height_m / 2
    for t, x, y in pts:
        np.testing.assert_allclose(robot.position_w_m(10.0 + t), [x, y, h], atol=1e-12)
    np.testing.assert_allclose(robot.position_w_m(12.0), [1.0, 0.0, h])  # mid first segment
    np.testing.assert_allclose(robot.position_w_m(15.5), [2.0, 1.5, h])
    np.testing.assert_allclose(robot.position_w_m(0.0), [0.0, 0.0, h])  # before: held at the first
    np.testing.assert_allclose(robot.position_w_m(99.0), [2.0, 2.0, h])  # after: held at the last
    np.testing.assert_allclose(robot.velocity_w_m_s(12.0), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(robot.velocity_w_m_s(13.0), [0.0, 0.0, 0.0])  # right derivative: the stop
    np.testing.assert_allclose(robot.velocity_w_m_s(14.0), [0.0, 1.0, 0.0])
    np.testing.assert_allclose(robot.velocity_w_m_s(99.0), 0.0)
    assert robot.yaw_rad(12.0) == pytest.approx(0.0)
    assert robot.yaw_rad(13.5) == pytest.approx(0.0)  # the stop keeps the heading
    assert robot.yaw_rad(15.0) == pytest.approx(math.pi / 2)
    assert robot.yaw_rad(99.0) == pytest.approx(math.pi / 2)
    R = robot.R_w_o(15.0)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_motion_rejects_bad_parameters():
    with pytest.raises(ValueError, match="strictly increasing"):
        WaypointMotion(((0.0, 0.0, 0.0), (0.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="semi_axes_m"):
        EllipseMotion(semi_axes_m=(0.0, 1.0))
    with pytest.raises(ValueError, match="finite"):
        GroundRobot().position_w_m(float("nan"))


# -- ground ----------------------------------------------------------------------------------------


def test_layout_areas_paint_in_order_and_texture_matches():
    areas = (Area("textured", (0.0, 4.0, -3.0, 3.0)), Area("white", (1.0, 2.0, -1.0, 1.0)))
    layout = WorldLayout(extent_m=(-4.0, 4.0, -3.0, 3.0), m_per_px=0.02, base="white", seed=3, areas=areas)
    world = build_world(layout)
    assert world.texture.shape == (300, 400)
    assert not world.texture.flags.writeable
    assert bool(layout.is_textured(3.0, 2.0)) and not layout.is_textured(-1.0, 0.0)
    assert not layout.is_textured(1.5, 0.0)  # the later white area wins
    assert not layout.is_textured(5.0, 0.0)  # beyond the extent: white
    assert world.textured_fraction() == pytest.approx((4 * 6 - 1 * 2) / 48, abs=0.01)
    # texture pixel <-> world mapping: white where the layout is white, textured (not white) elsewhere
    A = world.texture_to_world
    v, u = np.mgrid[0:300:7, 0:400:7]
    x, y, _ = A @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    tex = world.texture[v.ravel(), u.ravel()]
    textured = layout.is_textured(x, y)
    assert np.all(tex[~textured] == WHITE)
    assert np.mean(tex[textured] != WHITE) > 0.97  # only the 0.6 px blur seam may touch white
    assert tex[textured].std() > 50  # high contrast


def test_texture_is_seeded_and_not_periodic():
    a = procedural_texture(600, 600, 0.01, np.random.default_rng(11))
    b = procedural_texture(600, 600, 0.01, np.random.default_rng(11))
    c = procedural_texture(600, 600, 0.01, np.random.default_rng(12))
    np.testing.assert_array_equal(a, b)  # same seed, same texture
    assert np.mean(a != c) > 0.5
    # normalized autocorrelation: one peak at zero shift, nothing comparable at any other shift
    crop = a[:512, :512].astype(float)
    crop -= crop.mean()
    f = np.fft.fft2(crop)
    ac = np.real(np.fft.ifft2(f * np.conj(f)))
    ac /= ac[0, 0]
    ac = np.fft.fftshift(ac)
    yy, xx = np.mgrid[-256:256, -256:256]
    assert np.abs(ac[np.hypot(xx, yy) > 12]).max() < 0.25


# -- scenarios -------------------------------------------------------------------------------------


def test_bundled_scenarios_load_by_name_and_path():
    assert {"station", "line", "ellipse", "textured", "featureless"} <= set(scenario_names())
    for name in ("station", "line", "ellipse", "textured", "featureless"):
        by_name = load_scenario(name)
        by_path = load_scenario(ROOT / "config" / "scenarios" / f"{name}.yaml")
        assert by_name == by_path and by_name.name == name
        assert by_name.duration_s > 0 and by_name.vehicle_position_w_m[2] >= 0
        assert by_name.camera.width_px == 640 and by_name.camera.fx_px == 457.0


def test_paper_cases_and_vision_worlds():
    station, line, ellipse = (load_scenario(n) for n in ("station", "line", "ellipse"))
    assert isinstance(station.robot.motion, StaticMotion)
    assert isinstance(line.robot.motion, LineMotion) and 0.2 <= line.robot.motion.speed_m_s <= 0.3
    m = ellipse.robot.motion
    assert (
        isinstance(m, EllipseMotion)
        and 0.2 <= m.speed_m_s <= 0.3
        and 1.0 <= min(m.semi_axes_m) <= max(m.semi_axes_m) <= 4.0
    )
    for sc in (station, line, ellipse):
        assert sc.layout.base == "white"
        # the object's ground and its surroundings are white; there is texture to look at 2-7 m away
        for t in np.linspace(0, sc.duration_s, 20):
            o = sc.robot.position_w_m(t)
            assert not sc.layout.is_textured(o[0], o[1])
        frac = sc.world().textured_fraction()
        assert 0.05 < frac < 0.4
    assert load_scenario("textured").world().textured_fraction() == 1.0
    assert load_scenario("featureless").world().textured_fraction() == pytest.approx(0.10, abs=0.005)


def _base() -> dict:
    return yaml.safe_load((ROOT / "config" / "scenarios" / "line.yaml").read_text())


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d["object"]["motion"].update(speed_m_s="fast"), "object.motion.speed_m_s"),
        (lambda d: d["object"]["motion"].update(type="spiral"), "object.motion.type"),
        (lambda d: d["object"]["motion"].update(radius_m=2.0), "object.motion.radius_m"),
        (lambda d: d["object"].pop("motion"), "object.motion"),
        (
            lambda d: d["object"].update(motion={"type": "waypoints", "points": [[1, 0, 0], [0, 1, 1]]}),
            "object.motion.points",
        ),
        (lambda d: d["object"]["aruco"].update(id=99), "object.aruco.id"),
        (lambda d: d["object"]["aruco"].update(dictionary="DICT_9X9"), "object.aruco.dictionary"),
        (lambda d: d["object"].update(colour_rgb=[300, 0, 0]), "object.colour_rgb"),
        (lambda d: d["world"].update(base="grass"), "world.base"),
        (lambda d: d["world"]["areas"].append({"kind": "textured", "rect_m": [1, 0, 0, 1]}), "world.areas[3].rect_m"),
        (lambda d: d["world"].update(m_per_px=-1), "world.m_per_px"),
        (lambda d: d["vehicle"].update(position_m=[0, 0]), "vehicle.position_m"),
        (lambda d: d.update(duration_s=True), "duration_s"),
        (lambda d: d.update(camera={"fx_px": 0.0}), "camera.fx_px"),
        (lambda d: d.update(camera={"width_px": 64.5}), "camera.width_px"),
        (lambda d: d.update(cameras={}), "cameras"),
    ],
)
def test_malformed_scenario_names_the_key(mutate, key):
    d = _base()
    mutate(d)
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(d, source="bad.yaml")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("scenario bad.yaml: ") and key in msg, msg


def test_scenario_file_errors_are_one_line(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("object: {motion: {type: static\n")
    for arg, fragment in (
        (bad, "YAML syntax error"),
        ("nosuch", "unknown scenario"),
        (tmp_path / "x.yaml", "not found"),
    ):
        with pytest.raises(ScenarioError) as err:
            load_scenario(arg)
        assert fragment in str(err.value) and "\n" not in str(err.value)
    ok = tmp_path / "mine.yaml"
    ok.write_text("object: {motion: {type: line, speed_m_s: 2e-1}}\n")  # YAML 1.2 exponent is a number
    sc = load_scenario(ok)
    assert sc.name == "mine" and sc.robot.motion.speed_m_s == pytest.approx(0.2)


def _textured_share(sc, p_w, yaw, pitch) -> float:
    """Share of the image (sampled every 8 px) that shows textured ground within 9 m."""
    from sitl.camera import R_C_CV
    from sitl.rotations import euler_zyx

    c = sc.camera
    u, v = np.meshgrid(np.arange(0, c.width_px, 8), np.arange(0, c.height_px, 8))
    d = np.stack([(u - c.cx_px) / c.fx_px, (v - c.cy_px) / c.fy_px, np.ones(u.shape)], -1)
    dw = d @ (euler_zyx(0.0, pitch, yaw) @ R_C_CV).T
    with np.errstate(divide="ignore"):
        lam = -p_w[2] / dw[..., 2]
    hit = (dw[..., 2] < 0) & (lam < 9.0)
    return float((sc.layout.is_textured(p_w[0] + lam * dw[..., 0], p_w[1] + lam * dw[..., 1]) & hit).mean())


@pytest.mark.parametrize("name", ["station", "line", "ellipse"])
def test_features_are_found_by_looking_to_the_side(name):
    """Paper Fig. 6: centred on the object the camera sees mostly white ground; turned to the side it finds texture."""
    sc = load_scenario(name)
    centred, side = [], []
    for t in np.linspace(10.0, sc.duration_s, 8):
        o = sc.robot.position_w_m(t)
        for ang in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            p = np.array([o[0] + 1.5 * np.cos(ang), o[1] + 1.5 * np.sin(ang), 1.5])  # 1.5 m away, 1.5 m up
            d = o - p
            yaw, pitch = math.atan2(d[1], d[0]), math.atan2(-d[2], math.hypot(d[0], d[1]))
            centred.append(_textured_share(sc, p, yaw, pitch))
            side.append(max(_textured_share(sc, p, yaw + dy, pitch - up) for dy in (-0.5, 0.5) for up in (0.2, 0.4)))
    assert np.mean(centred) < 0.1
    assert np.mean(np.array(side) > 0.1) > 0.5


def test_an_error_quotes_only_an_excerpt_of_a_bad_file(tmp_path):
    """A file that is not a scenario (here a long text) is named with its key and rule, and quoted only in part."""
    p = tmp_path / "passwd"
    p.write_text("\n".join(f"user{i}:x:{i}:{i}:User {i}:/home/user{i}:/bin/sh" for i in range(200)))
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert msg.startswith("scenario passwd: must be a mapping, got 'user0:x:0:0") and msg.endswith("...")
    assert len(msg) <= 160 + len("scenario passwd: ") and "user199" not in msg
