"""Points for Scenes with known cameras: two-view triangulation with the known poses (issue #17)."""

from __future__ import annotations

import json

import cv2
import numpy as np

from ingest.triangulate import SparsePoints, TriangulationConfig, fill_near_far, triangulate_known_poses
from pointweave.scene import Scene, View

PLANE_Z = 5.0


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((size // 8, size // 8)).astype(np.float32)
    tex = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    tex += 0.5 * cv2.resize(rng.random((size // 32, size // 32)).astype(np.float32), (size, size))
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return np.dstack([tex, tex[::-1], tex[:, ::-1]])


def _plane_scene(tmp_path, n_views: int = 4, size: int = 320) -> Scene:
    """Cameras looking at a textured plane z = PLANE_Z (the texture spans x, y in [-4, 4])."""
    tex = _texture(0)
    T = tex.shape[0]
    # texture pixel (a, b) <-> world (x, y, PLANE_Z) with x = -4 + 8 a / T
    world_from_tex = np.array([[8 / T, 0, -4], [0, 8 / T, -4], [0, 0, 1]])
    K = np.array([[300.0, 0, size / 2], [0, 300.0, size / 2], [0, 0, 1]])
    views = []
    (tmp_path / "images").mkdir()
    for i in range(n_views):
        angle = np.radians(-12 + 8 * i)
        R = cv2.Rodrigues(np.array([0.0, angle, 0.0]))[0]
        center = np.array([0.6 * i - 0.9, 0.1 * i, 0.0])
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ center
        # plane points (x, y, Z): camera = R [x, y, Z] + t = [r1 r2 (Z r3 + t)] [x, y, 1]
        H_cam_from_plane = np.c_[R[:, 0], R[:, 1], PLANE_Z * R[:, 2] + w2c[:3, 3]]
        H = K @ H_cam_from_plane @ world_from_tex
        # pixel centres at +0.5: OpenCV's warp works on integer pixel coordinates
        shift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
        image = cv2.warpPerspective(tex, shift @ H, (size, size), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(tmp_path / "images" / f"{i}.png"), (image[..., ::-1] * 255).astype(np.uint8))
        views.append(View(f"{i}.png", f"images/{i}.png", size, size, K, w2c))
    scene = Scene(tmp_path, views, {"importer": "test"})
    scene.save(tmp_path)
    return Scene.load(tmp_path)


def test_triangulated_points_lie_on_the_known_plane(tmp_path):
    scene = _plane_scene(tmp_path)
    points = triangulate_known_poses(scene, progress=False)
    assert len(points.xyz) > 200
    err = np.abs(points.xyz[:, 2] - PLANE_Z)
    assert np.median(err) < 0.005 * PLANE_Z
    assert np.percentile(err, 95) < 0.01 * PLANE_Z
    # every view observes points, and what it observes projects inside it, in front of it
    for v, view in enumerate(scene.views):
        seen = points.visible(v)
        assert len(seen) > 20
        cam = seen @ view.w2c[:3, :3].T + view.w2c[:3, 3]
        assert (cam[:, 2] > 0).all()
        uv = (cam @ view.K.T)[:, :2] / cam[:, 2:3]
        assert ((uv > -1) & (uv < view.width + 1)).all()


def test_near_far_from_triangulated_points_bracket_the_plane(tmp_path):
    scene = _plane_scene(tmp_path)
    points = triangulate_known_poses(scene, progress=False)
    assert fill_near_far(scene, points) == len(scene.views)
    for view in scene.views:
        assert 0 < view.near < PLANE_Z * 0.95 and view.far > PLANE_Z and view.far < PLANE_Z * 3


def test_points_file_round_trips(tmp_path):
    pts = SparsePoints(np.arange(12.0).reshape(4, 3), [np.array([0, 2]), np.array([], dtype=np.int64),
                                                        np.array([1, 2, 3])])
    pts.save(tmp_path / "p.npz")
    back = SparsePoints.load(tmp_path / "p.npz")
    assert np.allclose(back.xyz, pts.xyz)
    assert [o.tolist() for o in back.observed] == [[0, 2], [], [1, 2, 3]]


def test_textureless_views_give_no_points_and_no_bounds(tmp_path):
    (tmp_path / "images").mkdir()
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    views = []
    for i in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"{i}.png"), np.full((64, 64, 3), 128, np.uint8))
        w2c = np.eye(4)
        w2c[0, 3] = -0.2 * i
        views.append(View(f"{i}.png", f"images/{i}.png", 64, 64, K, w2c))
    Scene(tmp_path, views, {}).save(tmp_path)
    scene = Scene.load(tmp_path)
    points = triangulate_known_poses(scene, progress=False)
    assert len(points.xyz) == 0
    assert fill_near_far(scene, points) == 0
    assert all(v.near is None for v in scene.views)


def test_an_angle_floor_above_every_pair_keeps_no_point(tmp_path):
    # a triangulation angle floor above every pair's angle keeps no point (a parallax-free capture)
    scene = _plane_scene(tmp_path)
    points = triangulate_known_poses(scene, TriangulationConfig(min_angle_deg=60.0), progress=False)
    assert len(points.xyz) == 0


def test_an_import_without_bounds_gets_them_and_its_points(tmp_path):
    from ingest import ingest_any

    src = tmp_path / "src"
    src.mkdir()
    scene = _plane_scene(src)
    frames = []
    for view in scene.views:
        c2w = np.linalg.inv(view.w2c)
        c2w_gl = c2w @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV -> OpenGL camera axes
        frames.append({"file_path": view.image, "transform_matrix": c2w_gl.tolist()})
    K = scene.views[0].K
    (src / "transforms.json").write_text(json.dumps({
        "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": 320, "h": 320, "frames": frames}))
    (src / "scene.json").unlink()
    out_scene, report = ingest_any(src, tmp_path / "out", fmt="transforms_json")
    assert all(v.near is not None and v.near < PLANE_Z < v.far for v in out_scene.views)
    assert (tmp_path / "out" / "sparse_points.npz").is_file()
    assert report.details["triangulated"]["views_given_near_far"] == len(out_scene.views)


def test_replace_takes_point_bounds_only_where_a_view_sees_enough(tmp_path):
    scene = _plane_scene(tmp_path)
    for view in scene.views:
        view.near, view.far = 0.01, 1000.0  # a loose "bounding box"
    points = triangulate_known_poses(scene, progress=False)
    assert fill_near_far(scene, points) == 0  # without replace, given bounds stay
    assert all(v.near == 0.01 for v in scene.views)
    assert fill_near_far(scene, points, replace=True) == len(scene.views)
    assert all(0.01 < v.near < PLANE_Z < v.far < 1000.0 for v in scene.views)
    tight = SparsePoints(points.xyz, [points.observed[0]] + [points.observed[0][:3]] * (len(scene.views) - 1))
    for view in scene.views:
        view.near, view.far = 0.01, 1000.0
    assert fill_near_far(scene, tight, replace=True) == 1  # only view 0 sees >= min_points itself
    assert scene.views[0].near > 0.01 and all(v.near == 0.01 for v in scene.views[1:])
