"""Image features with depth (outside the object's region) and the bounded world feature map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slot_companion.config import load_config
from slot_companion.geometry import rot_y, rot_z
from slot_companion.perception.feature_map import FeatureMap
from slot_companion.perception.features import depth_at, exclusion_mask, extract_features_cfg
from slot_companion.perception.frames import Frame, Intrinsics

CFG = load_config([])


def _render(scenario: str, p, R, seed: int = 0):
    from sitl.scenario import load_scenario

    sc = load_scenario(scenario)
    rgb, depth = sc.make_camera(np.random.default_rng(seed)).render(p, R, 0.0)
    return sc, Frame(0.0, Intrinsics.from_config(CFG.camera), rgb, depth)


def test_corners_back_project_onto_the_ground_and_avoid_the_object_box():
    p = np.array([-1.5, 0.0, 1.5])
    R = rot_y(math.atan2(1.4, 1.5))  # looking east, down at the object at the origin
    sc, frame = _render("textured", p, R)
    box = (260, 160, 380, 300)
    f = extract_features_cfg(frame, CFG.perception, CFG.camera, exclude_boxes=[box])
    assert 100 <= len(f) <= CFG.perception.max_corners
    inside = (f.uv_px[:, 0] >= box[0] - 6) & (f.uv_px[:, 0] < box[2] + 6)
    inside &= (f.uv_px[:, 1] >= box[1] - 6) & (f.uv_px[:, 1] < box[3] + 6)
    assert not inside.any()
    # paper camera frame: optical axis +x; in the world the points lie on the ground (or the robot)
    assert np.all(f.p_c_m[:, 0] > 0)
    p_w = f.to_world(R, p)
    on_ground = np.abs(p_w[:, 2]) < 0.02
    assert on_ground.mean() > 0.95


def test_blank_ground_makes_no_corners():
    """90 % white ground with sensor noise: no corner passes the absolute eigenvalue floor."""
    sc, frame = _render("featureless", np.array([-3.0, 2.0, 1.5]), rot_z(math.pi) @ rot_y(1.2))
    f = extract_features_cfg(frame, CFG.perception, CFG.camera)
    assert len(f) == 0
    no_depth = Frame(0.0, frame.intrinsics, frame.rgb, None)
    assert len(extract_features_cfg(no_depth, CFG.perception, CFG.camera)) == 0


def test_depth_at_rejects_invalid_and_edges():
    d = np.full((20, 20), 2000, np.uint16)
    d[:, 10:] = 3000  # a depth edge at column 10
    d[5, 5] = 0
    z = depth_at(np.array([[3.0, 3.0], [5.0, 5.0], [10.0, 15.0], [15.0, 15.0], [-5.0, 3.0]]), d, 0.25, 9.0)
    assert z[0] == pytest.approx(2.0)
    assert np.isnan(z[1]) and np.isnan(z[2]) and np.isnan(z[4])
    assert z[3] == pytest.approx(3.0)
    m = exclusion_mask((20, 20), [(5, 5, 8, 8)], margin_px=1)
    assert m[4:9, 4:9].max() == 0 and m[10, 10] == 255


def test_feature_map_thins_ages_and_bounds():
    fmap = FeatureMap(voxel_m=0.1, max_features=50, max_age_s=2.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.0, 0.5, (400, 3))  # 5 x 5 x 5 voxels
    fmap.insert(pts, 0.0)
    assert len(fmap) == 50  # 125 voxels, bounded to 50
    fmap.clear()
    fmap.insert(pts[:, :2].repeat(1, axis=0).reshape(-1, 2) @ np.eye(2, 3), 0.0)  # z = 0: 25 voxels
    assert len(fmap) == 25
    p = fmap.points_w_m()
    assert np.all((p >= 0) & (p <= 0.5))
    # re-observation keeps a voxel alive; the others age out
    fmap.insert(np.array([[0.05, 0.05, 0.0]]), 1.9)
    fmap.insert(np.array([[3.05, 0.05, 0.0], [np.nan, 0, 0]]), 2.5)  # NaN ignored
    assert len(fmap) == 2
    assert set(np.round(fmap.last_seen_s(), 3)) == {1.9, 2.5}
    # running mean inside a voxel
    fmap.clear()
    fmap.insert(np.array([[0.01, 0.01, 0.01]]), 0.0)
    fmap.insert(np.array([[0.03, 0.03, 0.03]]), 0.1)
    assert np.allclose(fmap.points_w_m(), [[0.02, 0.02, 0.02]])
    with pytest.raises(ValueError):
        FeatureMap(0.0, 10, 1.0)


def test_feature_map_from_a_flight_is_what_the_view_planner_reads():
    from slot_companion.evaluation.perception_bench import run_perception

    run = run_perception(CFG, "textured", 15.0, 2.0, seed=1)
    assert not run.lost.any()
    assert 100 < run.n_map <= CFG.perception.map_max_features


def test_the_minimum_eigenvalue_at_corners_is_opencvs_whole_image_value():
    """Away from the image border (where the whole-image call reflects the gradients, not the image), at any
    set of pixels, spread or clustered."""
    import cv2

    from slot_companion.perception.features import _BLOCK, _min_eigenvalue_at

    rng = np.random.default_rng(1)
    gray = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (5, 5), 1.5)
    full = cv2.cornerMinEigenVal(gray, _BLOCK, 3)
    for u, v in ((rng.integers(4, 156, 50), rng.integers(4, 116, 50)), (np.array([40, 41]), np.array([30, 30]))):
        np.testing.assert_allclose(_min_eigenvalue_at(gray, u, v), full[v, u], rtol=1e-5, atol=1e-9)
