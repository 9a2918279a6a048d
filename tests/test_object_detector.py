"""Object perception on rendered SITL frames: z of (5a) and its consistency with V of (6) (NEES)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.evaluation.calibrate import chi2_mean_band, flight_envelope_views
from slot_companion.geometry import rot_y, rot_z
from slot_companion.perception.frames import Frame, Intrinsics
from slot_companion.perception.object_detector import ArucoObjectDetector, ObjectPerception

ROOT = Path(__file__).resolve().parents[1]
#: the measured SITL noise of each detector (the defaults are chosen, not measured:
#: see docs/design/perception-and-vo.md)
SENSOR = {"aruco": ROOT / "config/sensor_sitl.yaml", "colour": ROOT / "config/sensor_sitl_colour.yaml"}


def _measure(detector: str, n: int, seed: int):
    """[(z_true, z, V)] over n rendered views of the textured scenario's object, and the misses."""
    from sitl.scenario import load_scenario

    cfg = load_config([SENSOR[detector]])
    assert cfg.perception.detector == detector
    sc = load_scenario("textured")
    cam = sc.make_camera(np.random.default_rng(seed))
    perc = ObjectPerception.from_config(cfg)
    intr = Intrinsics.from_config(cfg.camera)
    p_t = sc.robot.position_w_m(0.0)
    rows, misses = [], 0
    for r, d, R in flight_envelope_views(n, np.random.default_rng(seed + 1000)):
        p_c = p_t + r * d
        rgb, depth = cam.render(p_c, R, 0.0)
        perc.detector.reset()  # independent views: no search window carried over
        m = perc.measure(Frame(0.0, intr, rgb, depth), R)
        if m is None:
            misses += 1
            continue
        rows.append((R.T @ (p_t - p_c), m.z_c_m, m.V_c_m2))
    return rows, misses


@pytest.mark.parametrize("detector", ["aruco", "colour"])
def test_measures_the_object_centre_in_the_paper_camera_frame(detector):
    from sitl.scenario import load_scenario

    cfg = load_config([SENSOR[detector]])
    sc = load_scenario("textured")
    cam = sc.make_camera(np.random.default_rng(3))
    perc = ObjectPerception.from_config(cfg)
    p_t = sc.robot.position_w_m(0.0)
    p_c = p_t + np.array([-1.5, 0.4, 1.4])
    fwd = (p_t - p_c) / np.linalg.norm(p_t - p_c)
    R = rot_z(math.atan2(fwd[1], fwd[0])) @ rot_y(-math.asin(fwd[2]))  # optical axis (+x) on the object
    rgb, depth = cam.render(p_c, R, 0.0)
    m = perc.measure(Frame(0.0, Intrinsics.from_config(cfg.camera), rgb, depth), R)
    z_true = R.T @ (p_t - p_c)
    assert m is not None
    assert z_true[0] > 1.5  # paper camera frame: the object lies along +x
    assert np.linalg.norm(m.z_c_m - z_true) < 0.01
    assert np.allclose(m.V_c_m2, m.V_c_m2.T) and np.all(np.linalg.eigvalsh(m.V_c_m2) > 0)
    # the excluded region holds the whole object: its box corners project inside it
    uv, _ = cam.project(p_t + np.array([[sx, sy, sz] for sx in (-0.12, 0.12) for sy in (-0.12, 0.12)
                                         for sz in (-0.1, 0.1)]), p_c, R)  # fmt: skip
    u0, v0, u1, v1 = m.bbox_px
    assert np.all((uv[:, 0] >= u0) & (uv[:, 0] < u1) & (uv[:, 1] >= v0) & (uv[:, 1] < v1))


@pytest.mark.parametrize("detector", ["aruco", "colour"])
def test_no_object_no_measurement(detector):
    from sitl.scenario import load_scenario

    cfg = load_config([SENSOR[detector]])
    cam = load_scenario("textured").make_camera(np.random.default_rng(0))
    R = rot_y(1.2)  # looking east and down, away from the object at the origin
    rgb, depth = cam.render(np.array([0.5, 0.0, 1.5]), R, 0.0)
    intr = Intrinsics.from_config(cfg.camera)
    perc = ObjectPerception.from_config(cfg)
    assert perc.measure(Frame(0.0, intr, rgb, depth), R) is None
    assert perc.measure(Frame(0.0, intr, rgb, None), R) is None  # no depth: no range, no measurement


def test_unknown_aruco_dictionary_is_a_clear_error():
    with pytest.raises(ValueError, match="dictionary"):
        ArucoObjectDetector("DICT_NOPE", 0)


@pytest.mark.slow
@pytest.mark.parametrize("detector", ["aruco", "colour"])
def test_measurement_error_is_consistent_with_V_nees(detector):
    """NEES e^T V^-1 e over 900 views (3 render seeds, none of them the calibration seed 100) at 1-4 m,
    off-centre: the mean lies in the 95 % chi-square band; per 1-m range bin within a factor 3 of 3."""
    rows, misses = [], 0
    for seed in (7, 8, 9):
        r_, m_ = _measure(detector, 300, seed)
        rows += r_
        misses += m_
    n = len(rows)
    assert n >= (0.8 if detector == "aruco" else 0.98) * 900  # ArUco misses far grazing views
    rng_m = np.array([np.linalg.norm(zt) for zt, _, _ in rows])
    nees = np.array([(z - zt) @ np.linalg.solve(V, z - zt) for zt, z, V in rows])
    lo, hi = chi2_mean_band(3, n)
    assert lo <= nees.mean() <= hi, (nees.mean(), lo, hi)
    for r0 in (1.0, 2.0, 3.0):
        sel = (rng_m >= r0) & (rng_m < r0 + 1.0)
        assert sel.sum() > 50
        assert 1.0 <= nees[sel].mean() <= 9.0, (r0, nees[sel].mean())


def test_colour_range_wrapping_through_hue_zero():
    import cv2

    from slot_companion.perception.object_detector import ColourObjectDetector

    hsv = np.zeros((48, 64, 3), np.uint8)
    hsv[..., 2] = 200
    hsv[10:20, 10:20] = (176, 220, 200)  # red just below hue 180
    hsv[30:40, 40:52] = (2, 220, 200)  # red just above hue 0, the larger blob
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    frame = Frame(0.0, Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48), rgb)
    det = ColourObjectDetector((170, 150, 80), (10, 255, 255), radius_m=0.2).detect(frame)
    assert det is not None and det.bbox_px == (40, 30, 52, 40)
    only_high = ColourObjectDetector((170, 150, 80), (179, 255, 255), radius_m=0.2).detect(frame)
    assert only_high is not None and only_high.bbox_px == (10, 10, 20, 20)


def test_aruco_search_window_follows_the_tag():
    """Consecutive frames: the detector searches the last window first and still finds the moving tag."""
    from sitl.scenario import load_scenario

    cfg = load_config([SENSOR["aruco"]])
    sc = load_scenario("textured")
    cam = sc.make_camera(np.random.default_rng(4))
    perc = ObjectPerception.from_config(cfg)
    intr = Intrinsics.from_config(cfg.camera)
    p_t = sc.robot.position_w_m(0.0)
    for k in range(10):
        p_c = p_t + np.array([-1.6, 0.05 * k, 1.4])
        R = rot_z(-0.03 * k) @ rot_y(0.7)
        rgb, depth = cam.render(p_c, R, 0.0)
        m = perc.measure(Frame(k / 30, intr, rgb, depth), R)
        assert m is not None
        assert np.linalg.norm(m.z_c_m - R.T @ (p_t - p_c)) < 0.01
        assert perc.detector._last_box is not None


def test_colour_blob_split_across_far_apart_depths_gives_no_measurement():
    """A blob whose depths form two clusters metres apart (no point near their median) is rejected, not a crash."""
    from slot_companion.perception.object_detector import ColourObjectDetector, Detection

    intr = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    depth = np.zeros((48, 64), np.uint16)
    depth[10:30, 10:20] = 1000  # half the blob at 1 m
    depth[10:30, 20:30] = 5000  # the other half at 5 m
    det = Detection((10, 10, 30, 30), np.ones((20, 20), bool), np.array([19.5, 19.5]))
    up_cv = np.array([0.0, -1.0, 0.0])  # camera level: world up is OpenCV -y
    colour = ColourObjectDetector((170, 150, 80), (10, 255, 255), radius_m=0.2)
    assert colour.top_centre_cv(det, depth, intr, up_cv, (0.25, 9.0)) is None
