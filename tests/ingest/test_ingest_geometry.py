"""Convention conversions, projection decomposition, near/far, pose accuracy and context selection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from geometry_strategies import rotations
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ingest.accuracy import pose_accuracy, rotation_angle_deg
from ingest.convert import c2w_opengl_from_llff, nearest_rotation, w2c_from_c2w_opengl
from ingest.errors import IngestError
from ingest.formats.dtu import decompose_projection
from ingest.nearfar import NearFarConfig, near_far_for_views, near_far_from_depths
from ingest.select import overlap_matrix, select_context
from ingest.sfm import exhaustive_pairs, sequential_pairs
from pointweave.scene import Scene, View

finite = dict(allow_nan=False, allow_infinity=False)


def _w2c(R, t):
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = t
    return w2c


# ----------------------------------------------------------------------------- conventions
@given(rotations(), st.lists(st.floats(-100, 100, **finite), min_size=3, max_size=3))
def test_opengl_c2w_converts_to_a_camera_looking_along_its_minus_z(R, centre):
    c2w_gl = np.eye(4)
    c2w_gl[:3, :3] = R
    c2w_gl[:3, 3] = centre
    w2c = w2c_from_c2w_opengl(c2w_gl)
    # A point 1 unit along OpenGL's viewing direction (-z), 0.3 along its +y (up) ...
    point = np.array(centre) + R @ np.array([0.0, 0.3, -1.0])
    cam = w2c[:3, :3] @ point + w2c[:3, 3]
    # ... is in front (z = +1) and above the centre (OpenCV y down -> negative y).
    np.testing.assert_allclose(cam, [0.0, -0.3, 1.0], atol=1e-8)


@given(rotations(), st.lists(st.floats(-50, 50, **finite), min_size=3, max_size=3))
def test_llff_columns_down_right_back_map_to_opengl_right_up_back(R, centre):
    right, up, back = R[:, 0], R[:, 1], R[:, 2]
    llff = np.stack([-up, right, back, np.array(centre)], axis=1)  # [down, right, back, centre]
    c2w = c2w_opengl_from_llff(llff)
    np.testing.assert_allclose(c2w[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 3], centre)


@given(rotations(), st.floats(1e-3, 1e3), st.floats(-1e-3, 1e-3, **finite))
def test_nearest_rotation_removes_scale_and_drift(R, scale, drift):
    noisy = scale * (R + drift)  # drift relative to the scale, as float error is
    out = nearest_rotation(noisy)
    np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(out) > 0
    assert rotation_angle_deg(out @ R.T) < 0.5


@given(rotations(), st.lists(st.floats(-20, 20, **finite), min_size=3, max_size=3),
       st.floats(50, 5000), st.floats(0.5, 2.0), st.floats(-2000, 2000, **finite).filter(lambda s: abs(s) > 1e-3))
def test_projection_decomposition_recovers_K_R_t_at_any_scale_and_sign(R, t, fx, aspect, scale):
    K = np.array([[fx, 0.0, 320.5], [0.0, fx * aspect, 240.25], [0.0, 0.0, 1.0]])
    P = scale * K @ _w2c(R, t)[:3]
    K_out, w2c = decompose_projection(P)
    np.testing.assert_allclose(K_out, K, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(w2c[:3, :3], R, atol=1e-7)
    np.testing.assert_allclose(w2c[:3, 3], t, atol=1e-6 * max(1.0, np.abs(t).max()))


def test_projection_decomposition_refuses_a_singular_matrix():
    with pytest.raises(ValueError, match="singular"):
        decompose_projection(np.zeros((3, 4)))


# ----------------------------------------------------------------------------- near / far
@given(st.lists(st.floats(1e-6, 1e6, **finite), min_size=1, max_size=200), st.floats(0.0, 1.0))
def test_near_far_is_positive_ordered_and_holds_the_robust_range(depths, margin):
    config = NearFarConfig(margin=margin)
    near, far = near_far_from_depths(np.array(depths), config)
    assert 0 < near < far
    lo, hi = np.percentile(depths, [config.low, config.high])
    assert near <= lo * (1 + 1e-9) and far >= hi * (1 - 1e-9)


@given(st.lists(st.floats(0.01, 100, **finite), min_size=2, max_size=50), st.floats(1e-4, 1e4))
def test_near_far_scales_with_the_scene(depths, s):
    near, far = near_far_from_depths(np.array(depths))
    near_s, far_s = near_far_from_depths(np.array(depths) * s)
    np.testing.assert_allclose([near_s, far_s], [near * s, far * s], rtol=1e-9)


def test_near_far_ignores_points_behind_and_stray_points():
    depths = np.concatenate([np.linspace(2.0, 4.0, 1000), [-5.0, np.nan, np.inf, 1e6]])
    near, far = near_far_from_depths(depths, NearFarConfig(low=1, high=99, margin=0.1))
    assert 1.7 < near < 2.0 and 4.0 < far < 4.6
    assert near_far_from_depths(np.array([-1.0, 0.0])) is None


def test_views_with_few_points_fall_back_to_all_points():
    w2c = np.stack([np.eye(4), np.eye(4)])
    many = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(1, 3, 50)])
    config = NearFarConfig(min_points=8)
    bounds = near_far_for_views(w2c, [many, many[:2]], config)
    assert bounds[0] == near_far_from_depths(many[:, 2], config)
    assert bounds[1] == near_far_from_depths(np.concatenate([many, many[:2]])[:, 2], config)


# ----------------------------------------------------------------------------- pose accuracy
@given(rotations(), st.floats(0.01, 100), st.lists(st.floats(-10, 10, **finite), min_size=3, max_size=3))
def test_pose_accuracy_is_zero_for_a_similar_copy_and_sees_a_rotation_error(R_sim, s, t_sim):
    rng = np.random.default_rng(0)
    true = np.stack([_w2c(Rotation.random(random_state=int(k)).as_matrix(), rng.normal(size=3)) for k in range(8)])
    # Same cameras in a world related by X_est = s R X + t.
    est = true.copy()
    for k in range(len(est)):
        R_k, t_k = true[k, :3, :3], true[k, :3, 3]
        est[k, :3, :3] = R_k @ R_sim.T
        est[k, :3, 3] = s * t_k - R_k @ R_sim.T @ np.array(t_sim)
    acc = pose_accuracy(est, true)
    assert acc.rotation_deg.max() < 1e-5 and acc.center_rel.max() < 1e-6
    centre = -est[0, :3, :3].T @ est[0, :3, 3]
    est[0, :3, :3] = Rotation.from_euler("z", 5, degrees=True).as_matrix() @ est[0, :3, :3]
    est[0, :3, 3] = -est[0, :3, :3] @ centre  # turn the camera about its own centre
    assert abs(pose_accuracy(est, true).rotation_deg[0] - 5.0) < 1e-4


# ----------------------------------------------------------------------------- pairs
@given(st.integers(1, 80), st.integers(1, 15))
def test_sequential_pairs_cover_neighbours_without_duplicates(n, overlap):
    pairs = sequential_pairs(n, overlap)
    assert len(pairs) == len(set(pairs)) and all(0 <= i < j < n for i, j in pairs)
    assert all((i, i + 1) in pairs for i in range(n - 1))
    assert len(pairs) <= len(exhaustive_pairs(n)) == n * (n - 1) // 2


# ----------------------------------------------------------------------------- context selection
def _ring_scene(tmp_path, angles_deg, radius=2.0, width=64, height=48):
    views = []
    for k, a in enumerate(np.radians(angles_deg)):
        centre = radius * np.array([np.cos(a), np.sin(a), 0.0])
        forward = -centre / np.linalg.norm(centre)
        down = np.array([0.0, 0.0, -1.0])
        right = np.cross(down, forward)
        R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        K = np.array([[50.0, 0, width / 2], [0, 50.0, height / 2], [0, 0, 1]])
        views.append(View(f"v{k}", f"images/v{k}.png", width, height, K, _w2c(R, -R @ centre), 1.0, 3.0))
    return Scene(tmp_path, views, {})


def test_context_views_spread_around_a_ring(tmp_path):
    scene = _ring_scene(tmp_path, np.arange(0, 360, 10))
    chosen = select_context(scene, 4)
    assert len(set(chosen)) == 4
    angles = np.sort(np.array(chosen) * 10.0)
    gaps = np.diff(np.concatenate([angles, angles[:1] + 360]))
    assert gaps.min() >= 45, f"views too close: {angles}"


def test_context_views_pick_one_per_cluster(tmp_path):
    # Three tight clusters 40° apart on an arc: 3 views should take one from each.
    angles = [0, 1, 2, 40, 41, 42, 80, 81, 82]
    scene = _ring_scene(tmp_path, angles)
    chosen = select_context(scene, 3)
    assert sorted({angles[c] // 40 for c in chosen}) == [0, 1, 2]


def test_overlap_is_symmetric_and_falls_with_angle(tmp_path):
    scene = _ring_scene(tmp_path, [0, 10, 60, 180])
    O = overlap_matrix(scene)
    np.testing.assert_allclose(O, O.T)
    assert O[0, 1] > O[0, 2] > O[0, 3]


def test_selection_refuses_bad_view_counts(tmp_path):
    scene = _ring_scene(tmp_path, [0, 30, 60])
    with pytest.raises(IngestError, match="2-8"):
        select_context(scene, 9)
    with pytest.raises(IngestError, match="fewer"):
        select_context(scene, 4)
    assert select_context(scene, 3) == [0, 1, 2]


def test_context_views_are_normalized_and_map_back_to_the_world(tmp_path):
    from ingest.select import context_views
    from ingest.writer import PosedImage, write_scene

    ring = _ring_scene(tmp_path, np.arange(0, 360, 30))
    rng = np.random.default_rng(0)
    posed = [PosedImage(v.name, v.K, v.w2c, v.width, v.height, near=v.near, far=v.far,
                        pixels=lambda: rng.random((48, 64, 3)).astype(np.float32)) for v in ring.views]
    scene = write_scene(tmp_path / "scene", posed, {"importer": "test"}, progress=False)
    ctx, _, sim, chosen = context_views(scene, 3)
    assert len(chosen) == 3 and ctx.images.shape == (1, 3, 3, 48, 64)
    np.testing.assert_allclose(ctx.cameras.w2c[0, 0].numpy(), np.eye(4), atol=1e-5)  # first view = identity
    back = sim.w2c_to_world(ctx.cameras.w2c[0].double()).numpy()
    np.testing.assert_allclose(back, scene.w2c_array()[chosen], atol=1e-5)
    np.testing.assert_allclose(ctx.near[0].numpy(), [scene.views[i].near / sim.scale for i in chosen], rtol=1e-5)


@given(st.lists(st.floats(0, 359, **finite), min_size=2, max_size=30, unique=True), st.integers(2, 8),
       st.floats(0.01, 1e4))
def test_selection_returns_distinct_views_at_any_scene_scale(angles, V, radius):
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        scene = _ring_scene(Path(tmp), angles, radius=radius)
        for view in scene.views:  # near/far scale with the scene
            view.near, view.far = 0.5 * radius, 1.5 * radius
        if V > len(angles):
            with pytest.raises(IngestError):
                select_context(scene, V)
            return
        chosen = select_context(scene, V)
        assert len(chosen) == V == len(set(chosen)) and all(0 <= c < len(angles) for c in chosen)
