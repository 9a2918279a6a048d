"""SITL camera error sources: each matches its documented model over seeded samples, repeats with a seed,
and is exact when off."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from sitl import mavlink_server as sm
from sitl.camera import Camera, CameraSpec
from sitl.camera_errors import (
    AttitudeError,
    AttitudeErrorProcess,
    BlurError,
    CameraErrors,
    DepthError,
    FrameDelay,
    LatencyError,
    apply_blur,
    so3_log,
)
from sitl.objects import GroundRobot, StaticMotion
from sitl.rotations import euler_zyx, quat_to_rot
from sitl.scenario import ScenarioError, load_scenario, scenario_from_dict
from sitl.vehicle import SimVehicle
from sitl.world import WorldLayout, build_world

SPEC = CameraSpec()
FLOOR = build_world(WorldLayout(extent_m=(-30.0, 30.0, -30.0, 30.0), m_per_px=0.05, seed=0))  # all white
DOWN = euler_zyx(0.0, math.pi / 2, 0.0)
L515 = CameraErrors.l515()
ONLY = {  # one source on, the others off
    "depth": CameraErrors(depth=DepthError()),
    "pixel": CameraErrors(pixel_noise_std_dn=2.0),
    "blur": CameraErrors(blur=BlurError()),
}


def look_at(p_w, target_w) -> np.ndarray:
    d = np.asarray(target_w, float) - np.asarray(p_w, float)
    return euler_zyx(0.0, math.atan2(-d[2], math.hypot(d[0], d[1])), math.atan2(d[1], d[0]))


# -- depth -------------------------------------------------------------------------------------------


def test_l515_depth_numbers_are_the_documented_ones():
    d = DepthError()
    np.testing.assert_allclose(d.std_m([1.0, 4.0, 9.0]), [0.00246, 0.00486, 0.01526], atol=1e-6)  # 2.5 / 4.9 / 15.3 mm
    np.testing.assert_allclose(d.bias_m([1.0, 9.0]), [0.0015, 0.0135])  # 1.5 mm / 13.5 mm: reads long


def test_depth_error_mean_and_std_grow_with_range_as_configured():
    cam = Camera(SPEC, FLOOR, rng=np.random.default_rng(1), errors=ONLY["depth"])
    model = ONLY["depth"].depth
    for h in (0.6, 1.5, 3.0, 6.0, 8.5):
        true = cam.render_clean([0.0, 0.0, h], DOWN, 0.0)[1][200:280, 280:360].astype(float)
        err = np.stack([cam.render([0.0, 0.0, h], DOWN, 0.0)[1][200:280, 280:360] / 1000.0 - true for _ in range(4)])
        std, bias = float(model.std_m(h)), float(model.bias_m(h))
        # 25600 samples: the mean within 4 standard errors (+ mm rounding), the std within 5 %
        assert abs(err.mean() - bias) < 4 * std / math.sqrt(err.size) + 2e-4, h
        assert math.sqrt(err.var() - 1e-6 / 12) == pytest.approx(std, rel=0.05), h


def test_depth_error_off_is_exact_to_the_millimetre():
    cam = Camera(SPEC, FLOOR, rng=np.random.default_rng(1), errors=CameraErrors.off())
    p, R = [0.3, 0.1, 1.7], euler_zyx(0.1, 1.0, 0.4)
    depth = cam.render(p, R, 0.0)[1]
    z = cam.render_clean(p, R, 0.0)[1]
    valid = (z >= SPEC.depth_min_m) & (z <= SPEC.depth_max_m)
    np.testing.assert_array_equal(depth[valid], np.round(z[valid] * 1000.0).astype(np.uint16))
    assert not depth[~valid].any()


# -- pixel noise and blur ---------------------------------------------------------------------------------


def test_pixel_noise_is_gaussian_with_the_configured_std():
    for std in (1.0, 3.0):
        errors = CameraErrors(pixel_noise_std_dn=std)
        cam = Camera(SPEC, FLOOR, rng=np.random.default_rng(2), errors=errors)
        clean = cam.render_clean([0.0, 0.0, 1.5], DOWN, 0.0)[0].astype(float)  # white: no saturation
        diff = cam.render([0.0, 0.0, 1.5], DOWN, 0.0)[0] - clean
        # whole DN: N(0, std^2) rounded, variance std^2 + 1/12
        assert abs(diff.mean()) < 0.02 and diff.std() == pytest.approx(math.sqrt(std**2 + 1 / 12), rel=0.02)
        tail = math.erfc((math.floor(2 * std) + 0.5) / (std * math.sqrt(2)))  # P(|round(n)| > 2 std)
        assert float(np.mean(np.abs(diff) > 2 * std)) == pytest.approx(tail, rel=0.05)


def _impulse_spread(out: np.ndarray) -> tuple[float, float, float, float]:
    v, u = np.mgrid[0 : out.shape[0], 0 : out.shape[1]]
    s = out.sum()
    cu, cv = (out * u).sum() / s, (out * v).sum() / s
    return cu, cv, math.sqrt((out * (u - cu) ** 2).sum() / s), math.sqrt((out * (v - cv) ** 2).sum() / s)


def test_defocus_is_a_gaussian_of_the_configured_sigma():
    img = np.zeros((121, 161), np.float32)
    img[60, 80] = 1000.0
    for sigma in (0.7, 1.5):
        out = apply_blur(img, SPEC.K, [0.0, 0.0, 0.0], BlurError(defocus_sigma_px=sigma, exposure_s=0.0))
        cu, cv, su, sv = _impulse_spread(out)
        assert (cu, cv) == pytest.approx((80.0, 60.0), abs=1e-3)
        assert su == pytest.approx(sigma, rel=0.05) and sv == pytest.approx(sigma, rel=0.05)


@pytest.mark.parametrize("omega_cv", [[0.0, 4.0, 0.0], [2.5, 0.0, 0.0], [2.0, 2.0, 0.0]])
def test_motion_blur_smears_by_the_rotation_over_the_exposure(omega_cv):
    blur = BlurError(defocus_sigma_px=0.0, exposure_s=0.008)
    img = np.zeros((480, 640), np.float32)
    img[239:241, 319:321] = 250.0  # at the image centre: the smear is f * |w_perp| * T long
    out = apply_blur(img, SPEC.K, omega_cv, blur)
    cu, cv, su, sv = _impulse_spread(out)
    assert out.sum() == pytest.approx(img.sum(), rel=1e-3) and (cu, cv) == pytest.approx((319.5, 239.5), abs=0.05)
    L = SPEC.fx_px * math.hypot(omega_cv[0], omega_cv[1]) * blur.exposure_s  # px
    n = 16  # samples for L ~ 14.6 px
    spread = math.hypot(su, sv)
    expect = math.sqrt(L**2 * (n + 1) / (12 * (n - 1)) + 2 * (0.25 + 1 / 6))  # sampled uniform + the 2 px square
    assert spread == pytest.approx(expect, rel=0.06)
    # along the flow: a rotation about the OpenCV y axis moves the image along u, about x along v
    direction = np.array([omega_cv[1], -omega_cv[0]]) / math.hypot(omega_cv[0], omega_cv[1])
    assert abs(direction[0]) * su + abs(direction[1]) * sv > 0.9 * spread


def test_motion_blur_rate_is_estimated_from_the_previous_pose_or_given():
    sc = load_scenario("lab_station")
    blur_only = CameraErrors(blur=BlurError(defocus_sigma_px=0.0))
    p = np.array([0.0, 1.0, 1.4])
    R0 = euler_zyx(0.0, 0.25, math.pi / 2)  # at the textured north wall and boxes
    R1 = R0 @ euler_zyx(0.0, 0.0, 1.0 / 30.0)  # 1 rad/s yaw over one frame
    cam = Camera(sc.camera, sc.world(), errors=blur_only)
    sharp = cam.render(p, R0, 0.0)[0]  # first frame: no previous pose, no blur
    np.testing.assert_array_equal(sharp, cam.render_clean(p, R0, 0.0)[0])
    est = cam.render(p, R1, 1.0 / 30.0)[0]
    given = Camera(sc.camera, sc.world(), errors=blur_only).render(p, R1, 1.0 / 30.0, omega_c_rad_s=[0.0, 0.0, 1.0])[0]
    np.testing.assert_array_equal(est, given)
    grey = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(float) for x in (sharp, est)]
    grad = [float(np.abs(np.diff(g, axis=1)).mean()) for g in grey]
    assert grad[1] < 0.8 * grad[0]  # blurred along u


def test_aruco_corners_jitter_with_noise_and_blur_and_are_exact_without():
    robot = GroundRobot(motion=StaticMotion((0.0, 0.0), 0.3))
    world = build_world(WorldLayout(seed=7))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR  # as the companion's detector
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    tag = robot.tag_centre_w_m(0.0)
    p = tag + np.array([-1.6, -0.4, 1.5])
    R = look_at(p, tag)

    def corners(errors: CameraErrors, n: int) -> np.ndarray:
        cam = Camera(SPEC, world, [robot], rng=np.random.default_rng(8), errors=errors)
        out = []
        for _ in range(n):  # consecutive frames of a static view: independent noise
            grey = cv2.cvtColor(cam.render(p, R, 0.0, [0.0, 0.0, 0.0])[0], cv2.COLOR_RGB2GRAY)
            c, ids, _ = detector.detectMarkers(grey)
            assert ids is not None and 0 in ids.ravel()
            out.append(c[list(ids.ravel()).index(0)][0])
        return np.stack(out)

    exact = corners(CameraErrors.off(), 3)
    assert np.ptp(exact, axis=0).max() == 0.0  # off: the same corners every frame
    noisy = corners(dataclasses.replace(L515, latency=None, attitude=None), 16)
    jitter = noisy.std(axis=0).mean()  # px, per corner coordinate
    print(f"ArUco corner jitter {jitter:.3f} px (std per coordinate, 16 frames)")
    assert 0.02 < jitter < 0.5
    assert np.abs(noisy.mean(axis=0) - exact[0]).max() < 0.5  # jitter, not a shift


# -- latency -------------------------------------------------------------------------------------------


def test_latency_is_uniform_in_the_configured_band_and_keeps_order():
    lat = LatencyError(0.030, 0.005)
    q = FrameDelay(lat, np.random.default_rng(3))
    ts = np.arange(3000) / 30.0
    d = np.array([q.push(t, None, None) for t in ts]) - ts
    assert d.min() >= 0.025 - 1e-12 and d.max() <= 0.035 + 1e-12
    assert d.mean() == pytest.approx(0.030, abs=3e-4) and d.std() == pytest.approx(0.010 / math.sqrt(12), rel=0.05)
    frames = q.pop_due(ts[-1] + 1.0)
    assert [f.t_capture_s for f in frames] == list(ts) and np.all(np.diff([f.t_delivery_s for f in frames]) >= 0)


def test_camera_delivers_frames_after_their_latency_stamped_with_the_capture_time():
    sc = load_scenario("lab_station")
    cam = sc.make_camera(np.random.default_rng(4))
    p, R = np.array([-1.6, 0.0, 1.5]), look_at([-1.6, 0.0, 1.5], [0.0, 0.0, 0.1])
    got = []
    for k in range(240):  # 100 Hz control loop, 30 Hz capture
        t = k * 0.01
        if k % 3 == 0:
            cam.capture(p, R, t)
        got += [(t, f) for f in cam.delivered(t)]
    lat = np.array([t - f.t_capture_s for t, f in got])
    true_lat = np.array([f.t_delivery_s - f.t_capture_s for _, f in got])
    assert len(got) >= 75 and np.all(true_lat >= 0.025 - 1e-9) and np.all(true_lat <= 0.035 + 1e-9)
    assert np.all(lat >= true_lat - 1e-9) and np.all(lat < true_lat + 0.01 + 1e-9)  # served on the first cycle due
    assert {round(f.t_capture_s * 100) % 3 for _, f in got} == {0}  # timestamps are capture times
    off = Camera(sc.camera, sc.world(), [sc.robot], errors=CameraErrors.off())
    assert off.capture(p, R, 0.5) == 0.5 and [f.t_capture_s for f in off.delivered(0.5)] == [0.5]


# -- attitude-estimate error --------------------------------------------------------------------------


def test_attitude_error_is_gauss_markov_with_the_configured_std_and_time_constant():
    spec = AttitudeError(tilt_std_rad=math.radians(0.5), yaw_std_rad=math.radians(1.0), tau_s=20.0)
    proc = AttitudeErrorProcess(spec, np.random.default_rng(5), shape=(4000,))
    d0 = proc.d_w_rad.copy()
    for _ in range(50):  # 20 s (one tau) in 0.4 s steps
        proc.step(0.4)
    d1 = proc.d_w_rad
    for d in (d0, d1):  # stationary: the std at start and after tau, within 4 % (4000 chains)
        np.testing.assert_allclose(d.std(axis=0), spec.std_w_rad, rtol=0.04)
        np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=4 * spec.std_w_rad.max() / math.sqrt(4000))
    corr = (d0 * d1).mean(axis=0) / (d0.std(axis=0) * d1.std(axis=0))
    np.testing.assert_allclose(corr, math.exp(-1.0), atol=0.04)  # correlation exp(-dt / tau) at one tau


def test_vehicle_reports_the_attitude_estimate_over_mavlink_and_keeps_the_truth():
    spec = AttitudeError(tilt_std_rad=math.radians(0.5), yaw_std_rad=math.radians(1.0))
    veh = SimVehicle(start_pos_w_m=(0.0, 0.0, 1.5), in_air=True,
                     attitude_error=AttitudeErrorProcess(spec, np.random.default_rng(6)))  # fmt: skip
    srv = sm.MavlinkServer(veh, ())
    angles = []
    try:
        for _ in range(20):
            veh.step(0.1)
            err = so3_log(veh.R_wb_est @ veh.R_wb.T)
            np.testing.assert_allclose(err, veh.attitude_error_w_rad, atol=1e-9)
            q_msg = srv._attitude_quaternion()
            q_ned = np.array([q_msg.q1, q_msg.q2, q_msg.q3, q_msg.q4])
            np.testing.assert_allclose(quat_to_rot(sm.quat_ned_frd_to_enu_flu(q_ned)), veh.R_wb_est, atol=1e-6)
            np.testing.assert_allclose(veh.R_w_c_est, veh.R_err_w @ veh.R_w_c, atol=1e-12)
            angles.append(np.linalg.norm(err))
    finally:
        srv.close()
    assert 0.05 < math.degrees(np.mean(angles)) < 5.0  # a small error, present
    exact = SimVehicle(start_pos_w_m=(0.0, 0.0, 1.5), in_air=True)
    exact.step(0.5)
    np.testing.assert_array_equal(exact.q_wb_est, exact.q_wb)  # off: the truth, bit for bit
    np.testing.assert_array_equal(exact.attitude_error_w_rad, 0.0)


def test_autopilot_flies_on_its_estimate_so_the_true_attitude_is_off_by_the_error():
    spec = AttitudeError(tilt_std_rad=math.radians(1.0), yaw_std_rad=math.radians(1.0), tau_s=1e4)  # ~constant
    veh = SimVehicle(start_pos_w_m=(0.0, 0.0, 1.5), in_air=True,
                     attitude_error=AttitudeErrorProcess(spec, np.random.default_rng(7)))  # fmt: skip
    q_sp = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(150):
        veh.set_attitude_target(q_sp, 0.45)
        veh.set_mode("OFFBOARD")
        veh.step(0.01)
    tilt_est = so3_log(veh.R_wb_est)[:2]  # the estimate tracks the level setpoint ...
    tilt_true = so3_log(veh.R_wb)[:2]  # ... so the true attitude carries minus the error
    assert np.abs(tilt_est).max() < 0.2 * np.abs(veh.attitude_error_w_rad[:2]).max()
    np.testing.assert_allclose(tilt_true, -veh.attitude_error_w_rad[:2], atol=0.25 * np.abs(tilt_true).max())


# -- seeds, scenario keys --------------------------------------------------------------------------------


def test_same_seed_same_frames_other_seed_other_frames():
    sc = load_scenario("lab_ellipse")
    p, R = np.array([-1.5, -1.0, 1.5]), look_at([-1.5, -1.0, 1.5], [1.0, 3.0, 0.8])

    def run(seed):
        cam = sc.make_camera(np.random.default_rng(seed))
        out = []
        for k in range(3):
            cam.capture(p, R @ euler_zyx(0.0, 0.0, 0.01 * k), k / 30.0)
            out += cam.delivered(k / 30.0 + 0.04)
        return out

    a, b, c = run(0), run(0), run(1)
    assert len(a) == 3
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_mm, fb.depth_mm)
        assert fa.t_delivery_s == fb.t_delivery_s
    assert not np.array_equal(a[0].rgb, c[0].rgb) and not np.array_equal(a[0].depth_mm, c[0].depth_mm)
    pa = sc.attitude_error(np.random.default_rng(0)).step(1.0)
    np.testing.assert_array_equal(pa, sc.attitude_error(np.random.default_rng(0)).step(1.0))


def test_camera_errors_keys_in_a_scenario():
    base = {"object": {"motion": {"type": "static"}}}
    assert scenario_from_dict(base).camera_errors is None  # legacy
    assert scenario_from_dict({**base, "camera_errors": "l515"}).errors == L515
    assert scenario_from_dict({**base, "camera_errors": "off"}).errors == CameraErrors.off()
    e = scenario_from_dict({**base, "camera_errors": {"latency": {"mean_s": 0.05}, "attitude": "off",
                                                      "pixel_noise": {"std_dn": 3.0}}}).errors  # fmt: skip
    assert e.latency == LatencyError(0.05, 0.005) and e.attitude is None and e.pixel_noise_std_dn == 3.0
    assert e.depth == DepthError() and e.blur == BlurError()  # the rest: the l515 values
    for bad, words in (
        ({"camera_errors": {"depth": {"std0": 1}}}, "camera_errors.depth.std0"),
        ({"camera_errors": {"latency": {"mean_s": 0.01, "jitter_s": 0.02}}}, "jitter_s must be <= mean_s"),
        ({"camera_errors": {"blur": {"exposure_s": "long"}}}, "camera_errors.blur.exposure_s"),
        ({"camera_errors": "l515", "camera": {"rgb_noise_std": 1.0}}, "camera.rgb_noise_std"),
    ):
        with pytest.raises(ScenarioError, match=words):
            scenario_from_dict({**base, **bad})


def test_runner_serves_frames_late_stamped_at_capture_and_logs_the_true_attitude():
    import socket

    from sitl.runner import RunnerOptions, SitlRunner

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # a companion port nobody reads
    port = s.getsockname()[1]
    runner = SitlRunner(RunnerOptions(scenario="lab_station", endpoints=(f"udpout:127.0.0.1:{port}",), speed=4.0,
                                      duration_s=0.5, camera_port=0, seed=2))  # fmt: skip
    served = []
    publish = runner.camera_server.publish
    runner.camera_server.publish = lambda t, rgb, d: served.append((runner.vehicle.t_s, t)) or publish(t, rgb, d)
    try:
        runner.run()
        gt = runner.ground_truth()
        veh = runner.vehicle
        np.testing.assert_array_equal(gt["q_wb"], veh.q_wb.tolist())  # the log keeps the TRUE attitude
        assert np.linalg.norm(gt["attitude_error_w_rad"]) > 0 and not np.allclose(veh.q_wb_est, veh.q_wb)
    finally:
        runner.close()
        s.close()
    assert len(served) >= 12
    stamps = np.array([t for _, t in served])
    late = np.array([now - t for now, t in served])
    assert np.all(late >= 0.025 - 1e-9) and np.all(late <= 0.035 + veh.control_dt_s + 1e-9)
    np.testing.assert_allclose(np.diff(stamps), 1.0 / 30.0, atol=veh.control_dt_s + 1e-9)  # capture times
