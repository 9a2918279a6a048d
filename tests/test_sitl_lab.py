"""SITL lab world: boxes and walls rendered with exact depth (z-buffer), their texture, occlusion; lab scenarios."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from sitl.camera import R_C_CV, Camera, CameraSpec
from sitl.camera_errors import CameraErrors
from sitl.objects import GroundRobot, StaticMotion
from sitl.rotations import euler_zyx
from sitl.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_names
from sitl.world import WHITE, Box, WorldLayout, build_world

BOXES = (
    Box((0.0, 4.0), (8.0, 0.2, 2.5), "textured", 1),  # a wall to the north
    Box((1.5, 1.8), (0.8, 0.6, 0.7), "textured", 2),  # a crate
    Box((-0.6, 2.6), (0.5, 0.5, 1.2), "white", 3),  # a white cabinet
    Box((4.0, 0.0), (0.2, 8.0, 2.5), "white", 4),  # a white wall to the east
)
LAB = build_world(WorldLayout(extent_m=(-6.0, 6.0, -6.0, 6.0), m_per_px=0.02, boxes=BOXES))


def look_at(p_w, target_w) -> np.ndarray:
    d = np.asarray(target_w, float) - np.asarray(p_w, float)
    return euler_zyx(0.0, math.atan2(-d[2], math.hypot(d[0], d[1])), math.atan2(d[1], d[0]))


def _red(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(int)
    return c[:, :, 0] > 2 * c[:, :, 1] + 40


def _rays_w(cam: Camera, R_w_c, step: int = 5):
    """Pixel grid (v, u) and the world directions of its rays (a, b, 1) (optical-axis depth 1)."""
    v, u = np.mgrid[0 : cam.spec.height_px : step, 0 : cam.spec.width_px : step]
    s = cam.spec
    d_cv = np.stack([(u - s.cx_px) / s.fx_px, (v - s.cy_px) / s.fy_px, np.ones(u.shape)], -1)
    return v, u, d_cv @ (np.asarray(R_w_c) @ R_C_CV).T


def _ray_cast_depth(p, d_w, boxes) -> np.ndarray:
    """Reference: optical-axis depth of the nearest hit of rays p + z d_w (z > 0) on the ground z = 0 and on
    axis-aligned boxes (slab method), vectorized; inf where nothing is hit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d_w[..., 2] < 0, -p[2] / d_w[..., 2], np.inf)
        for b in boxes:
            lo = np.array([b.centre_m[0] - b.size_m[0] / 2, b.centre_m[1] - b.size_m[1] / 2, 0.0])
            hi = np.array([b.centre_m[0] + b.size_m[0] / 2, b.centre_m[1] + b.size_m[1] / 2, b.size_m[2]])
            t1, t2 = (lo - p) / d_w, (hi - p) / d_w
            t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            hit = (t_near <= t_far) & (t_near > 0)
            z = np.where(hit & (t_near < z), t_near, z)
    return z


@pytest.mark.parametrize(
    "p,target",
    [((-1.0, -1.5, 1.5), (1.0, 3.0, 0.8)), ((2.5, -1.0, 1.2), (3.9, 1.5, 1.0)), ((0.5, 0.2, 1.6), (-0.6, 2.6, 0.6))],
)
def test_depth_is_the_exact_depth_of_the_nearest_surface(p, target):
    cam = Camera(CameraSpec(), LAB, rng=np.random.default_rng(0), errors=CameraErrors.off())
    p = np.array(p)
    R = look_at(p, target)
    _, z = cam.render_clean(p, R, 0.0)
    v, u, d_w = _rays_w(cam, R, step=1)
    ref = _ray_cast_depth(p, d_w, BOXES)
    # silhouettes: pixels next to a depth jump (a face's rasterized edge may cover a pixel whose centre
    # lies up to half a pixel outside it)
    r = np.where(np.isfinite(ref), ref, 1e3)
    jump = np.zeros(r.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(r, axis=1)) > 0.02 * r[:, 1:]
    jump[1:, :] |= np.abs(np.diff(r, axis=0)) > 0.02 * r[1:, :]
    edge = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    got = z.astype(float)
    inner = ~edge
    assert inner.mean() > 0.9
    np.testing.assert_array_equal(np.isfinite(got[inner]), np.isfinite(ref[inner]))  # hit where the reference hits
    both = inner & np.isfinite(ref)
    err = np.abs(got[both] - ref[both])
    assert np.all(err <= 1e-5 * ref[both] + 1e-6), f"max depth error {err.max():.2e} m"  # float32 exact
    assert (ref[both] < _ray_cast_depth(p, d_w, ())[both] - 1e-3).mean() > 0.2  # the boxes are in view


def test_faces_show_their_texture_at_the_hit_point():
    cam = Camera(CameraSpec(), LAB, rng=np.random.default_rng(0), errors=CameraErrors.off())
    p = np.array([0.3, 2.0, 1.3])  # 1.9 m from the north wall: the level-0 texture (< 1 texel per pixel)
    R = look_at(p, (0.0, 3.9, 1.3))
    rgb, z = cam.render_clean(p, R, 0.0)
    face = next(f for f in LAB.faces if f.normal_w[1] == -1.0 and f.corners_w_m[0, 1] == pytest.approx(3.9))
    v, u, d_w = _rays_w(cam, R, step=3)
    X = p + d_w * z[v, u][..., None]
    on = np.isfinite(z[v, u]) & (np.abs(X[..., 1] - 3.9) < 1e-4)
    c = face.corners_w_m
    c0, e_u, e_v = c[0], c[1] - c[0], c[3] - c[0]
    tex = face.pyramid[0]
    s = (X[on] - c0) @ e_u / (e_u @ e_u) * tex.shape[1] - 0.5
    t = (X[on] - c0) @ e_v / (e_v @ e_v) * tex.shape[0] - 0.5
    ref = cv2.remap(tex, np.float32(s).reshape(-1, 1), np.float32(t).reshape(-1, 1), cv2.INTER_LINEAR).ravel()
    img = rgb[v, u, 0][on]
    assert on.sum() > 5000
    err = np.abs(img.astype(float) - ref)
    assert np.median(err) < 4.0 and np.corrcoef(img, ref)[0, 1] > 0.95
    assert np.all(rgb[v, u][on].max(axis=-1) < WHITE)  # textured faces never reach the white grey level


def test_boxes_and_walls_hide_the_object_behind_them():
    robot = GroundRobot(motion=StaticMotion((1.5, 2.6), 0.0))  # just north of the crate (1.5, 1.8)
    p = np.array([1.5, 0.0, 0.45])  # low, south of the crate: the crate is between the camera and the object
    R = look_at(p, robot.position_w_m(0.0))
    tag = robot.position_w_m(0.0) + [0.0, -robot.size_m[1] / 2, 0.0]  # the centre of its south side
    hidden = Camera(CameraSpec(), LAB, [robot], errors=CameraErrors.off())
    rgb, z = hidden.render_clean(p, R, 0.0)
    uv, zo = hidden.project(tag, p, R)
    uu, vv = np.round(uv[0]).astype(int)
    assert z[vv, uu] == pytest.approx(1.8 - 0.3 - p[1], rel=0.05)  # the crate's south face, not the object
    assert _red(rgb).sum() == 0
    no_crate = build_world(WorldLayout(extent_m=(-6.0, 6.0, -6.0, 6.0), m_per_px=0.02, boxes=(BOXES[0],)))
    rgb2, z2 = Camera(CameraSpec(), no_crate, [robot], errors=CameraErrors.off()).render_clean(p, R, 0.0)
    assert z2[vv, uu] == pytest.approx(zo[0], abs=0.02)  # without the crate the object is seen there
    assert _red(rgb2).sum() > 200


def test_the_object_hides_the_wall_behind_it():
    robot = GroundRobot(motion=StaticMotion((0.0, 3.5), 0.0))  # in front of the north wall
    cam = Camera(CameraSpec(), LAB, [robot], errors=CameraErrors.off())
    p = np.array([0.0, 2.2, 0.3])
    R = look_at(p, robot.position_w_m(0.0))
    rgb, z = cam.render_clean(p, R, 0.0)
    uv, zo = cam.project(robot.position_w_m(0.0) - [0.0, robot.size_m[1] / 2, 0.0], p, R)
    uu, vv = np.round(uv[0]).astype(int)
    assert z[vv, uu] == pytest.approx(zo[0], abs=0.01) and z[vv, uu] < 3.9 - p[1] - 0.3
    r, g, b = rgb[vv, uu].astype(int)
    assert r > 3 * g and r > 3 * b


def test_sky_only_where_nothing_is_hit():
    cam = Camera(CameraSpec(), LAB, errors=CameraErrors.off())
    p = np.array([0.0, 0.0, 1.5])
    rgb, z = cam.render_clean(p, euler_zyx(0.0, -0.3, math.pi / 2), 0.0)  # looking north and up, over the wall
    sky = np.all(rgb == [190, 210, 235], axis=-1)
    assert sky.any() and np.all(np.isinf(z[sky]))
    assert not np.any(sky & np.isfinite(z))


def test_lab_scenarios_load_with_walls_boxes_and_the_l515_errors():
    names = set(scenario_names())
    assert {"lab_station", "lab_line", "lab_ellipse", "station", "line", "ellipse"} <= names
    motions = {}
    for name in ("lab_station", "lab_line", "lab_ellipse"):
        sc = load_scenario(name)
        w = sc.world()
        assert len(sc.layout.boxes) == 10 and len(w.faces) == 50 and w.ground_uniform
        assert sc.errors == CameraErrors.l515() and sc.attitude_error(np.random.default_rng(0)) is not None
        textured = [b for b in sc.layout.boxes if b.texture == "textured"]
        assert textured and all(b.centre_m[1] > 2.5 for b in textured)  # texture to the north only
        motions[name] = sc.robot.motion
    for name in ("station", "line", "ellipse"):  # today's ground-only layouts unchanged: no boxes, legacy noise
        sc = load_scenario(name)
        assert sc.layout.boxes == () and sc.camera_errors is None and sc.errors == CameraErrors.legacy(sc.camera)
        assert sc.attitude_error(np.random.default_rng(0)) is None
        assert motions[f"lab_{name}"] == sc.robot.motion  # the same object motion as the ground-only case


def test_centred_view_in_the_lab_is_mostly_white_turning_north_finds_texture():
    sc = load_scenario("lab_ellipse")
    cam = Camera(sc.camera, sc.world(), [sc.robot], errors=CameraErrors.off())
    t = 25.0
    o = sc.robot.position_w_m(t)
    shares = {"centred": [], "north": []}
    for a in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
        p = o + np.array([1.5 * math.cos(a), 1.5 * math.sin(a), 1.4])
        for key, R in (("centred", look_at(p, o)), ("north", euler_zyx(0.0, 0.25, math.pi / 2))):
            rgb, _ = cam.render_clean(p, R, t)
            grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            eig = cv2.cornerMinEigenVal(grey, 3)
            shares[key].append(float(np.mean(eig > 1e-3)))
    assert np.mean(shares["centred"]) < 0.1
    assert min(shares["north"]) > 0.1 and np.mean(shares["north"]) > 3 * np.mean(shares["centred"])


def test_bad_walls_and_boxes_name_the_key():
    base = {"object": {"motion": {"type": "static"}}}
    for world, words in (
        ({"walls": [{"position_m": [0, 1], "size_m": [1, 0, 2]}]}, "world.walls[0].size_m"),
        ({"boxes": [{"position_m": [0, 1, 2], "size_m": [1, 1, 1]}]}, "world.boxes[0].position_m"),
        ({"boxes": [{"position_m": [0, 1], "size_m": [1, 1, 1], "texture": "bricks"}]}, "world.boxes[0].texture"),
        ({"boxes": [{"position_m": [0, 1], "size_m": [1, 1, 1], "colour": 3}]}, "world.boxes[0].colour"),
        ({"walls": {"position_m": [0, 1]}}, "world.walls"),
    ):
        with pytest.raises(ScenarioError, match=words.replace("[", r"\[").replace("]", r"\]")):
            scenario_from_dict({**base, "world": world})
