"""SITL RGB-D camera: geometry of the ground and the object, corners, ArUco, depth noise."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from sitl.camera import R_C_CV, Camera, CameraSpec
from sitl.objects import GroundRobot, StaticMotion
from sitl.rotations import euler_zyx
from sitl.scenario import load_scenario
from sitl.world import WHITE, WorldLayout, build_world

TEXTURED = build_world(WorldLayout(extent_m=(-8.0, 8.0, -8.0, 8.0), base="textured", seed=21))


def look_at(p_w: np.ndarray, target_w: np.ndarray) -> np.ndarray:
    """R_w_c of a camera at p_w whose optical axis (+x of C) points at target_w, no roll."""
    d = np.asarray(target_w, float) - np.asarray(p_w, float)
    yaw = math.atan2(d[1], d[0])
    pitch = math.atan2(-d[2], math.hypot(d[0], d[1]))  # positive = looking down
    return euler_zyx(0.0, pitch, yaw)


def _sample_texture(world, x, y):
    """Bilinear texture grey value at world points."""
    inv = np.linalg.inv(world.texture_to_world)
    u, v, _ = inv @ np.stack([x, y, np.ones_like(x)])
    m = np.float32(u).reshape(-1, 1), np.float32(v).reshape(-1, 1)
    return cv2.remap(world.texture, m[0], m[1], cv2.INTER_LINEAR).ravel().astype(float)


def test_camera_frame_convention():
    # C: optical axis +x, y left, z up; R_C_CV's columns are the OpenCV axes (right, down, forward) in C
    np.testing.assert_array_equal(R_C_CV @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(R_C_CV @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_array_equal(R_C_CV @ [0, 1, 0], [0, 0, -1])
    cam = Camera(CameraSpec(), TEXTURED)
    R = euler_zyx(0.0, math.radians(30), math.radians(20))
    p = np.array([0.3, -0.2, 1.7])
    uv, z = cam.project(p + 2.0 * R[:, 0], p, R)  # on the optical axis
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-9)
    assert z[0] == pytest.approx(2.0)
    uv, _ = cam.project(p + 2.0 * R[:, 0] + 0.1 * R[:, 1], p, R)  # +y of C is image left
    assert uv[0, 0] < 319.5
    uv, _ = cam.project(p + 2.0 * R[:, 0] + 0.1 * R[:, 2], p, R)  # +z of C is image up
    assert uv[0, 1] < 239.5


def test_ground_point_projects_to_its_pixel_with_its_depth():
    cam = Camera(CameraSpec(), TEXTURED, rng=np.random.default_rng(1))
    p = np.array([0.4, -0.3, 1.6])
    R = euler_zyx(0.05, math.radians(50), math.radians(-25))
    rgb_clean, z_true = cam.render_clean(p, R, 0.0)
    rgb, depth_mm = cam.render(p, R, 0.0)
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-3, 3, 4000), rng.uniform(-3, 3, 4000), np.zeros(4000)])
    uv, z = cam.project(pts, p, R)
    inside = (z > 0.3) & (uv[:, 0] > 1) & (uv[:, 0] < 638) & (uv[:, 1] > 1) & (uv[:, 1] < 478)
    pts, uv, z = pts[inside], uv[inside], z[inside]
    assert len(pts) > 300
    # image content at the projected pixel is the texture at that ground point (bilinear both ways)
    img = cv2.remap(rgb_clean[:, :, 0], np.float32(uv[:, :1]), np.float32(uv[:, 1:]), cv2.INTER_LINEAR).ravel()
    tex = _sample_texture(TEXTURED, pts[:, 0], pts[:, 1])
    err = np.abs(img.astype(float) - tex)
    assert np.median(err) < 6.0 and np.corrcoef(img, tex)[0, 1] > 0.9
    # depth at the nearest pixel: the true depth of the plane there, and the noisy one within noise
    iu, iv = np.round(uv).astype(int).T
    zpix = z_true[iv, iu]
    # the plane depth at the pixel centre differs from z of the point by the sub-pixel offset only
    X = (pts - p) @ (R @ R_C_CV)
    d_pix = np.column_stack([(iu - 319.5) / 457.0, (iv - 239.5) / 457.0, np.ones(len(iu))])
    den = d_pix @ (R @ R_C_CV)[2]
    np.testing.assert_allclose(zpix, -p[2] / den, rtol=1e-5)
    assert np.all(np.abs(zpix - X[:, 2]) < 0.05)
    noisy = depth_mm[iv, iu] / 1000.0
    std = cam.spec.depth_noise_std_m(zpix)
    valid = noisy > 0
    assert valid.mean() > 0.99
    assert np.all(np.abs(noisy[valid] - zpix[valid]) < 5 * std[valid] + 0.0006)
    # every valid ground pixel back-projects onto z = 0
    v, u = np.mgrid[0:480:13, 0:640:13]
    zz = z_true[v, u]
    ok = np.isfinite(zz)
    rays = np.stack([(u - 319.5) / 457.0, (v - 239.5) / 457.0, np.ones_like(u, float)], -1)[ok] * zz[ok, None]
    Xw = rays @ (R @ R_C_CV).T + p
    np.testing.assert_allclose(Xw[:, 2], 0.0, atol=1e-4)


def test_sky_above_the_horizon_and_nothing_below_the_ground():
    cam = Camera(CameraSpec(), TEXTURED, rng=np.random.default_rng(3))
    rgb, depth = cam.render([0.0, 0.0, 1.5], euler_zyx(0.0, 0.0, 0.0), 0.0)  # level camera
    assert np.all(depth[:235] == 0)  # rows above the horizon (v < cy)
    assert np.abs(rgb[:200].astype(int) - [190, 210, 235]).max() <= 12
    # ground below the horizon; valid where nearer than 9 m: v > cy + fy * 1.5 / 9 = 315.7
    assert np.mean(depth[318:] > 0) > 0.99
    assert np.all(depth[245:314] == 0)
    rgb, depth = cam.render([0.0, 0.0, -0.5], euler_zyx(0.0, 0.5, 0.0), 0.0)
    assert not depth.any()


def test_object_appears_where_projected_and_occludes_the_ground():
    robot = GroundRobot(motion=StaticMotion((0.5, 0.2), 0.6))
    cam = Camera(CameraSpec(), build_world(WorldLayout(seed=2)), [robot], rng=np.random.default_rng(4))
    p = np.array([-1.2, -0.6, 1.4])
    R = look_at(p, robot.position_w_m(0.0))
    rgb, z = cam.render_clean(p, R, 0.0)
    _, depth = cam.render(p, R, 0.0)
    # the tag centre: black or white tag pixels at its projection, at its depth (not the ground's)
    uv, ztag = cam.project(robot.tag_centre_w_m(0.0), p, R)
    u, v = np.round(uv[0]).astype(int)
    assert z[v, u] == pytest.approx(ztag[0], abs=0.01)
    assert abs(depth[v, u] / 1000.0 - ztag[0]) < 0.02
    ground = -p[2] / ((R @ R_C_CV)[2] @ [(u - 319.5) / 457.0, (v - 239.5) / 457.0, 1.0])
    assert ground > z[v, u] + 0.1  # the object hides the ground behind it
    assert np.ptp(rgb[v - 1 : v + 2, u - 1 : u + 2], axis=2).max() < 40  # grey (tag), not red
    # the centre of the side facing the camera is red and at its depth
    R_w_o = robot.R_w_o(0.0)
    toward = -(R_w_o.T @ (robot.position_w_m(0.0) - p))[:2]
    axis = int(np.argmax(np.abs(toward)))
    n_o = np.zeros(3)
    n_o[axis] = np.sign(toward[axis])
    side_centre = robot.position_w_m(0.0) + R_w_o @ (n_o * np.array(robot.size_m) / 2)
    uv, zs = cam.project(side_centre, p, R)
    u, v = np.round(uv[0]).astype(int)
    r, g, b = rgb[v, u].astype(int)
    assert r > 100 and r > 3 * g and r > 3 * b
    assert z[v, u] == pytest.approx(zs[0], abs=0.01)
    # red pixels only inside the projected box
    corners = (
        robot.position_w_m(0.0)
        + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        * np.array(robot.size_m)
        / 2
        @ R_w_o.T
    )
    cuv, _ = cam.project(corners, p, R)
    red = rgb[:, :, 0].astype(int) > 2 * rgb[:, :, 1] + 40
    ys, xs = np.nonzero(red)
    assert len(xs) > 100
    assert xs.min() >= cuv[:, 0].min() - 1.5 and xs.max() <= cuv[:, 0].max() + 1.5
    assert ys.min() >= cuv[:, 1].min() - 1.5 and ys.max() <= cuv[:, 1].max() + 1.5


def test_nearer_object_hides_the_farther_one():
    near = GroundRobot(motion=StaticMotion((1.0, 0.0), 0.0), colour_rgb=(220, 30, 20))
    far = GroundRobot(motion=StaticMotion((2.0, 0.2), 0.0), colour_rgb=(20, 30, 220))  # partly behind it
    p = np.array([0.0, 0.0, 0.15])  # low, so that the near box covers most of the far one
    R = euler_zyx(0.0, 0.0, 0.0)
    for order in ([near, far], [far, near]):  # independent of drawing order
        cam = Camera(CameraSpec(), build_world(WorldLayout(seed=2)), order, rng=np.random.default_rng(5))
        rgb, z = cam.render_clean(p, R, 0.0)
        # the far box's front face centre lies behind the near box: red there, at the near box's depth
        uv, _ = cam.project(far.position_w_m(0.0) - [far.size_m[0] / 2, 0.0, 0.0], p, R)
        u, v = np.round(uv[0]).astype(int)
        _, zn = cam.project([near.position_w_m(0.0)[0] - near.size_m[0] / 2, 0.0, 0.1], p, R)
        assert z[v, u] == pytest.approx(zn[0], abs=0.02)
        assert rgb[v, u, 0] > 3 * rgb[v, u, 2]
        blue = (rgb[:, :, 2] > 90) & (rgb[:, :, 0] < 40) & (rgb[:, :, 1] < 40)
        ys, xs = np.nonzero(blue)
        assert len(xs) > 20 and xs.max() < u  # only its left part (toward +y) shows beside the near box
        assert np.all(z[ys, xs] > zn[0] + 0.5)


def test_object_partly_behind_the_camera_is_clipped():
    robot = GroundRobot(motion=StaticMotion((0.0, 0.0), 0.0))
    cam = Camera(CameraSpec(), build_world(WorldLayout(seed=2)), [robot], rng=np.random.default_rng(5))
    # camera just above the robot's top, looking forward and down: the box straddles the image plane
    rgb, z = cam.render_clean([0.0, 0.0, 0.35], euler_zyx(0.0, math.radians(60), 0.0), 0.0)
    assert np.isfinite(z).all() and (z > 0).all()
    rgb2, z2 = cam.render_clean([0.05, 0.02, 0.25], euler_zyx(0.0, math.radians(80), 0.0), 0.0)
    assert (z2 > 0).all() and np.isfinite(z2).all()


def test_white_ground_has_almost_no_corners_textured_many():
    white = Camera(CameraSpec(), load_scenario("featureless").world(), rng=np.random.default_rng(6))
    textured = Camera(CameraSpec(), load_scenario("textured").world(), rng=np.random.default_rng(6))
    p = np.array([-1.0, 0.3, 1.5])
    R = euler_zyx(0.0, math.radians(45), math.radians(170))  # over the white part, looking away from x > 8 m
    counts = {}
    for name, cam in (("white", white), ("textured", textured)):
        rgb, _ = cam.render(p, R, 0.0)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        assert name == "textured" or abs(float(np.median(grey)) - WHITE) < 3
        # Shi-Tomasi with an absolute floor on the min eigenvalue (a relative quality level picks the
        # sensor noise on a blank image): OpenCV's scale for 8-bit input, blockSize 3
        eig = cv2.cornerMinEigenVal(grey, 3)
        quality = min(1.0, 1e-3 / max(float(eig.max()), 1e-9))
        pts = cv2.goodFeaturesToTrack(grey, maxCorners=500, qualityLevel=quality, minDistance=8)
        if pts is None:
            counts[name] = 0
        else:
            u, v = pts[:, 0, 0].astype(int), pts[:, 0, 1].astype(int)
            counts[name] = int(np.sum(eig[v, u] >= 1e-3))
    assert counts["white"] <= 5
    assert counts["textured"] >= 300


@pytest.mark.parametrize("range_m", [1.0, 2.0, 3.0, 4.0])
def test_aruco_tag_is_detected_from_a_tilted_camera(range_m):
    robot = GroundRobot(motion=StaticMotion((0.0, 0.0), 0.4))
    cam = Camera(CameraSpec(), build_world(WorldLayout(seed=7)), [robot], rng=np.random.default_rng(7))
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    tag = robot.tag_centre_w_m(0.0)
    found = 0
    cases = [(elev, az, off) for elev in (45, 65) for az in (0, 100, 220) for off in ((0, 0), (0.25, 0.15))]
    for elev_deg, az_deg, (off_yaw, off_pitch) in cases:
        e, a = math.radians(elev_deg), math.radians(az_deg)
        p = tag + range_m * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        d = tag - p
        # looking at the tag, or past it so that the tag is off-centre in the image
        pitch = math.atan2(-d[2], math.hypot(d[0], d[1])) + off_pitch * 0.5
        R = euler_zyx(0.0, pitch, math.atan2(d[1], d[0]) + off_yaw * 0.8)
        rgb, _ = cam.render(p, R, 0.0)
        corners, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        if ids is None or 0 not in ids.ravel():
            continue
        uv, _ = cam.project(tag, p, R)
        c = corners[list(ids.ravel()).index(0)][0].astype(float)
        # the projected centre of a square is the intersection of its diagonals
        l1, l2 = np.cross([*c[0], 1.0], [*c[2], 1.0]), np.cross([*c[1], 1.0], [*c[3], 1.0])
        x = np.cross(l1, l2)
        assert np.linalg.norm(x[:2] / x[2] - uv[0]) < 1.0  # the detection sits on the projected tag centre
        found += 1
    assert found == len(cases), f"tag found in {found}/{len(cases)} views at {range_m} m"


def test_depth_noise_statistics_match_the_documented_model():
    spec = CameraSpec()
    white = build_world(WorldLayout(extent_m=(-30.0, 30.0, -30.0, 30.0), m_per_px=0.05, seed=0))
    cam = Camera(spec, white, rng=np.random.default_rng(8))
    down = euler_zyx(0.0, math.pi / 2, 0.0)
    for h in (0.5, 1.0, 2.0, 4.0, 8.0):
        depth = np.stack([cam.render([0.0, 0.0, h], down, 0.0)[1] for _ in range(3)]).astype(float) / 1000.0
        true = cam.render_clean([0.0, 0.0, h], down, 0.0)[1]
        err = (depth - true[None])[:, 200:280, 280:360]  # central patch: true depth ~ h
        std_model = float(spec.depth_noise_std_m(h))
        assert abs(err.mean()) < 0.1 * std_model + 3e-4, h  # unbiased (mm rounding adds <= 0.5 mm)
        std_meas = float(np.sqrt(err.var() - 1e-6 / 12))  # minus the 1 mm quantization variance
        assert std_meas == pytest.approx(std_model, rel=0.08), h
    # outside [0.25, 9] m: invalid
    assert not cam.render([0.0, 0.0, 0.2], down, 0.0)[1].any()
    assert not cam.render([0.0, 0.0, 9.5], down, 0.0)[1].any()
    # the documented values
    np.testing.assert_allclose(spec.depth_noise_std_m([1.0, 2.0, 4.0, 9.0]), [0.0027, 0.0039, 0.0063, 0.0123])


def test_frames_are_repeatable_with_a_seed_and_rgb_noise_is_as_specified():
    sc = load_scenario("station")
    p, R = np.array([-1.6, 0.0, 1.5]), look_at([-1.6, 0.0, 1.5], [0.0, 0.0, 0.1])
    a = sc.make_camera(np.random.default_rng(9)).render(p, R, 0.0)
    b = sc.make_camera(np.random.default_rng(9)).render(p, R, 0.0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    cam = sc.make_camera(np.random.default_rng(10))
    clean, _ = cam.render_clean(p, R, 0.0)
    noisy, _ = cam.render(p, R, 0.0)
    diff = noisy.astype(float) - clean
    assert abs(diff.mean()) < 0.05 and diff.std() == pytest.approx(cam.spec.rgb_noise_std, rel=0.05)
    assert a[0].dtype == np.uint8 and a[0].shape == (480, 640, 3) and a[1].dtype == np.uint16


def test_bad_pose_is_rejected():
    cam = Camera(CameraSpec(), TEXTURED)
    with pytest.raises(ValueError, match="finite"):
        cam.render([0.0, float("nan"), 1.0], np.eye(3), 0.0)
    with pytest.raises(ValueError, match="rotation"):
        cam.render([0.0, 0.0, 1.0], 2.0 * np.eye(3), 0.0)


def _reference_convex_mask(x, y, w, h):
    """The coverage rule of sitl.camera._convex_mask written plainly (float spans, no clipping)."""
    x0, y0 = np.asarray(x, float), np.asarray(y, float)
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    keep = y1 != y0
    x0, y0, x1, dy = x0[keep], y0[keep], x1[keep], (y1 - y0)[keep]
    t = (np.arange(h, dtype=float)[None, :] - y0[:, None]) / dy[:, None]
    xs = x0[:, None] + t * (x1 - x0)[:, None]
    ok = (t >= 0.0) & (t <= 1.0)
    lo = np.ceil(np.where(ok, xs, np.inf).min(axis=0) - 1e-9)
    hi = np.floor(np.where(ok, xs, -np.inf).max(axis=0) + 1e-9)
    cols = np.arange(w, dtype=float)
    return ((cols[None, :] >= lo[:, None]) & (cols[None, :] <= hi[:, None])).view(np.uint8)


def test_convex_mask_is_the_exact_coverage_rule():
    from sitl.camera import _convex_mask

    rng = np.random.default_rng(3)
    for i in range(400):
        n, w, h = int(rng.integers(3, 7)), int(rng.integers(1, 200)), int(rng.integers(1, 200))
        ang = np.sort(rng.uniform(0.0, 2.0 * math.pi, n))
        r = rng.uniform(0.2, 1.5)  # polygons partly outside the ROI too
        x, y = w / 2 + r * w * np.cos(ang), h / 2 + r * h * np.sin(ang)
        if i % 3 == 0:
            x, y = np.round(x), np.round(y)  # vertices and edges on pixel centres
        if i % 5 == 0:
            y[1] = y[0]  # a horizontal edge
        if np.all(y == y[0]):
            continue
        np.testing.assert_array_equal(_convex_mask(x, y, w, h), _reference_convex_mask(x, y, w, h))


def test_face_preculling_keeps_every_face_the_exact_tests_keep():
    from sitl.camera import _near_clipped

    sc = load_scenario("lab_ellipse")
    cam = sc.make_camera(np.random.default_rng(0))
    s, rng = cam.spec, np.random.default_rng(4)
    for _ in range(200):
        p = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(0.2, 3.0)])
        R_w_c = euler_zyx(rng.uniform(-0.5, 0.5), rng.uniform(-1.4, 0.6), rng.uniform(-math.pi, math.pi))
        R_cv_w = (R_w_c @ R_C_CV).T
        kept = set(cam._candidate_faces(R_cv_w, p).tolist())
        for i, face in enumerate(cam.world.faces):  # the per-face tests of Camera._draw_faces
            if face.normal_w @ (p - face.corners_w_m[0]) <= 1e-9:
                continue
            P = _near_clipped((face.corners_w_m - p) @ R_cv_w.T)
            if P is None:
                continue
            u = s.fx_px * P[:, 0] / P[:, 2] + s.cx_px
            v = s.fy_px * P[:, 1] / P[:, 2] + s.cy_px
            in_u = max(math.floor(u.min()), 0) < min(math.ceil(u.max()) + 1, s.width_px)
            in_v = max(math.floor(v.min()), 0) < min(math.ceil(v.max()) + 1, s.height_px)
            if in_u and in_v:
                assert i in kept


@pytest.mark.parametrize("rows", [1, 4])
def test_a_face_whose_image_region_is_one_pixel_wide_is_drawn(rows):
    """A face that reaches into the image up to the centres of its first column at the top-left corner, ``rows``
    of them: its ROI is one column wide, and OpenCV's Python binding reads a (1, 1) or (4, 1) array as a
    scalar (a lockstep table cell raised in ``copyTo`` on one). Those pixels take its value and depth, and
    nothing else is drawn. The face stands fx m away so that its corners project exactly."""
    from sitl.world import Face

    spec = CameraSpec()
    W, H, z_m = spec.width_px, spec.height_px, spec.fx_px
    us, vs = (-3.0, 0.0), (-3.0, rows - 1.0)  # px: the region's edges pass through the pixel centres
    corners_cv = np.array([[u - spec.cx_px, v - spec.cy_px, z_m]
                           for u, v in ((us[0], vs[0]), (us[1], vs[0]), (us[1], vs[1]), (us[0], vs[1]))])  # fmt: skip
    R_w_cv = R_C_CV  # camera at the origin, optical axis along world +x
    face = Face(corners_w_m=corners_cv @ R_w_cv.T, normal_w=np.array([-1.0, 0.0, 0.0]), pyramid=(), value=77,
                m_per_px=0.01)  # fmt: skip
    cam = Camera(spec, build_world(WorldLayout(seed=2)))
    cam.world = type("OneFace", (), {"faces": (face,)})()
    grey, z = np.full((H, W), 255, np.uint8), np.full((H, W), np.inf, np.float32)
    cam._draw_faces(R_w_cv.T, np.zeros(3), grey, z)
    assert np.all(grey[:rows, 0] == 77) and np.allclose(z[:rows, 0], z_m)
    assert np.count_nonzero(grey != 255) == rows and np.count_nonzero(np.isfinite(z)) == rows
