"""Trajectories: keys hit exactly, no kinks, orbit/spiral geometry, layout choice; camera files; pose math."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from pipelines.render import camera_files as F
from pipelines.render import trajectories as T
from pointweave import poses
from pointweave.cameras import camera_centres, project
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity

UP = np.array([0.0, 0.0, 1.0])
K0 = torch.tensor([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def look_at_w2c(eye, target, up) -> torch.Tensor:
    return torch.from_numpy(poses.look_at_w2c(eye, target, up))


def look_at_point(w2c) -> torch.Tensor:
    return torch.from_numpy(poses.look_at_point(w2c))


def world_up(w2c) -> torch.Tensor:
    return torch.from_numpy(poses.world_up(w2c))


def ring_cameras(n=12, radius=3.0, height=1.0, arc=2 * math.pi):
    ang = np.linspace(0, arc, n, endpoint=arc < 2 * math.pi)
    eyes = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, height)], -1)
    return look_at_w2c(eyes, np.zeros_like(eyes), UP)


def forward_cameras(seed=0):
    g = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 4), np.linspace(-0.2, 0.2, 3)), -1).reshape(-1, 2)
    eyes = np.stack([g[:, 0], np.full(len(g), -5.0), g[:, 1] + 1], -1)
    targets = eyes + np.array([0.0, 10.0, 0.0]) + np.random.default_rng(seed).normal(0, 0.3, eyes.shape)
    return look_at_w2c(eyes, targets, UP)


def walk_cameras(n=10):
    eyes = np.stack([np.zeros(n), np.linspace(0, 5, n), np.ones(n)], -1)
    return look_at_w2c(eyes, eyes + np.array([0.3, 1.0, 0.0]), UP)


def position_kink(w2c: torch.Tensor, keys: np.ndarray) -> float:
    """Largest change of the second difference of centres at an inner key, per mean step.

    Smooth (C2) paths give ~1e-4; a polyline turning by θ at a key gives about θ.
    """
    C = camera_centres(w2c).numpy()
    step = np.linalg.norm(np.diff(C, axis=0), axis=-1).mean()
    d2 = np.diff(C, n=2, axis=0)  # d2[f - 1] is centred on frame f
    return max(float(np.linalg.norm(d2[k - 1] - 0.5 * (d2[k - 2] + d2[k]))) for k in keys[1:-1]) / step


def rotation_kink(w2c: torch.Tensor, keys: np.ndarray) -> float:
    """Largest jump of the per-frame angular velocity at an inner key, per mean angular step."""
    R = Rotation.from_matrix(w2c[:, :3, :3].numpy())
    omega = (R[1:] * R[:-1].inv()).as_rotvec()
    scale = np.linalg.norm(omega, axis=-1).mean()
    d = np.diff(omega, axis=0)  # d[f - 1]: change of angular velocity at frame f
    return max(float(np.linalg.norm(d[k - 1] - 0.5 * (d[k - 2] + d[k]))) for k in keys[1:-1]) / scale


def random_keys(seed: int, n: int):
    """Keys along a wobbly path with rotations within ~40° of each other (a plausible capture)."""
    rng = np.random.default_rng(seed)
    centres = np.cumsum(rng.normal(0, 1, (n, 3)) + np.array([1.0, 0, 0]), axis=0)
    rotvecs = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    R = Rotation.from_rotvec(rotvecs).as_matrix()
    w2c = np.zeros((n, 4, 4))
    w2c[:, :3, :3] = R
    w2c[:, :3, 3] = -np.einsum("nij,nj->ni", R, centres)
    w2c[:, 3, 3] = 1
    K = np.repeat(K0.numpy()[None], n, 0)
    K[:, 0, 0] = K[:, 1, 1] = rng.uniform(80, 120, n)
    return torch.from_numpy(w2c), torch.from_numpy(K)


# ---------------------------------------------------------------------------------------------- interpolate

def test_interpolation_passes_through_keys_exactly():
    w2c_keys, K_keys = random_keys(0, 5)
    w2c, K = T.interpolate(w2c_keys, K_keys, 123)
    keys = T.key_frame_indices(w2c_keys, 123)
    assert w2c.shape == (123, 4, 4) and K.shape == (123, 3, 3)
    assert keys[0] == 0 and keys[-1] == 122 and np.all(np.diff(keys) > 0)
    assert torch.equal(w2c[keys], w2c_keys) and torch.equal(K[keys], K_keys)


def test_interpolation_is_smooth_where_piecewise_slerp_kinks():
    w2c_keys, _ = random_keys(3, 6)  # turning path, rotation axis and rate change at every key
    w2c, _ = T.interpolate(w2c_keys, K0, 301)
    keys = T.key_frame_indices(w2c_keys, 301)
    assert position_kink(w2c, keys) < 1e-2
    assert rotation_kink(w2c, keys) < 1e-2
    # the measures do detect kinks: the same keys joined by lerp + piecewise slerp
    t = np.arange(301.0)
    R_keys = Rotation.from_matrix(w2c_keys[:, :3, :3].numpy())
    R_lin = Slerp(keys.astype(float), R_keys)(t).as_matrix()
    C_lin = np.stack([np.interp(t, keys, camera_centres(w2c_keys).numpy()[:, i]) for i in range(3)], -1)
    poly = torch.zeros(301, 4, 4, dtype=torch.float64)
    poly[:, :3, :3] = torch.from_numpy(R_lin)
    poly[:, :3, 3] = -torch.einsum("nij,nj->ni", poly[:, :3, :3], torch.from_numpy(C_lin))
    poly[:, 3, 3] = 1
    assert position_kink(poly, keys) > 0.2
    assert rotation_kink(poly, keys) > 0.5


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 7), per_segment=st.integers(40, 80))
def test_interpolation_properties(seed, n, per_segment):
    w2c_keys, K_keys = random_keys(seed, n)
    frames = per_segment * (n - 1) + 1
    w2c, K = T.interpolate(w2c_keys, K_keys, frames)
    keys = T.key_frame_indices(w2c_keys, frames)
    assert torch.allclose(w2c[keys], w2c_keys) and torch.allclose(K[keys], K_keys)
    R = w2c[:, :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(frames, dtype=R.dtype), atol=1e-9)
    assert torch.equal(w2c[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=w2c.dtype).expand(frames, 4))
    assert position_kink(w2c, keys) < 2e-2
    assert rotation_kink(w2c, keys) < 2e-2
    # PCHIP: focal lengths never leave the range of the keys
    assert K[:, 0, 0].min() >= K_keys[:, 0, 0].min() - 1e-9 and K[:, 0, 0].max() <= K_keys[:, 0, 0].max() + 1e-9


def test_interpolation_edge_cases():
    w2c_keys, K_keys = random_keys(1, 3)
    one, k_one = T.interpolate(w2c_keys[:1], K_keys[:1], 4)
    assert torch.equal(one, w2c_keys[:1].expand(4, 4, 4)) and k_one.shape == (4, 3, 3)
    two, _ = T.interpolate(w2c_keys[:2], K_keys[:2], 5)
    C = camera_centres(two)
    assert torch.allclose(C[2], 0.5 * (C[0] + C[4]), atol=1e-9)  # a straight line between two keys
    # pure rotation about a fixed centre still gets frames between the keys and stays put
    spin = w2c_keys.clone()
    centre = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    spin[:, :3, 3] = -torch.einsum("nij,j->ni", spin[:, :3, :3], centre)
    path, _ = T.interpolate(spin, K_keys, 20)
    assert torch.allclose(camera_centres(path), centre.expand(20, 3), atol=1e-9)
    assert len(set(T.key_frame_indices(spin, 20).tolist())) == 3
    with pytest.raises(ValueError, match="at least 3 frames"):
        T.interpolate(w2c_keys, K_keys, 2)


# ---------------------------------------------------------------------------------------------- orbit, spiral

def test_look_at_point_is_the_common_target():
    w2c = ring_cameras(8)
    assert torch.allclose(look_at_point(w2c), torch.zeros(3, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(world_up(ring_cameras(4, arc=math.pi / 3)), torch.from_numpy(UP), atol=1e-9)
    assert torch.allclose(world_up(forward_cameras()), torch.from_numpy(UP), atol=0.05)
    shifted = look_at_w2c(camera_centres(w2c) + 5, torch.full((8, 3), 5.0, dtype=torch.float64), UP)
    assert torch.allclose(look_at_point(shifted), torch.full((3,), 5.0, dtype=torch.float64), atol=1e-9)


def test_look_at_w2c_is_opencv():
    w2c = look_at_w2c(np.array([0.0, -5.0, 0.0]), np.zeros(3), UP)
    pix, depth = project(torch.tensor([[0.0, 0, 0], [0, 0, 1], [1, 0, 0]], dtype=torch.float64), K0, w2c)
    assert torch.allclose(pix[0], K0[:2, 2]) and depth[0] == pytest.approx(5.0)
    assert pix[1, 1] < K0[1, 2]  # world up is image up (smaller v)
    assert pix[2, 0] > K0[0, 2]  # +x is on the right seen from -y


@pytest.mark.parametrize("turns", [1.0, 0.5])
def test_orbit_constant_distance_and_looks_at_centre(turns):
    keys = ring_cameras(10, radius=2.5, height=0.7, arc=math.pi / 2)
    centre = look_at_point(keys)
    w2c, K = T.orbit(keys, K0, 40, turns=turns)
    dist = (camera_centres(w2c) - centre).norm(dim=-1)
    assert torch.allclose(dist, dist[0].expand(40), atol=1e-9)
    assert dist[0].item() == pytest.approx(math.hypot(2.5, 0.7), rel=1e-6)
    pix, depth = project(centre.expand(40, 1, 3), K, w2c)
    assert torch.allclose(pix[:, 0], K[:, :2, 2], atol=1e-6) and (depth > 0).all()
    # starts at the first key, keeps the height, stays upright
    assert torch.allclose(camera_centres(w2c)[0], camera_centres(keys)[0], atol=1e-9)
    heights = camera_centres(w2c)[:, 2]
    assert torch.allclose(heights, torch.full_like(heights, 0.7), atol=1e-9)
    assert (-w2c[:, 1, :3] @ torch.from_numpy(UP) > 0).all()


def test_spiral_stays_forward_facing():
    keys = forward_cameras()
    mean_fwd = keys[:, 2, :3].sum(0)
    mean_fwd = mean_fwd / mean_fwd.norm()
    w2c, K = T.spiral(keys, K0, 60)
    fwd = w2c[:, 2, :3]
    angles = torch.rad2deg(torch.arccos((fwd @ mean_fwd).clamp(-1, 1)))
    assert angles.max() < 20
    centres = camera_centres(w2c)
    key_centres = camera_centres(keys)
    spread = (key_centres - key_centres.mean(0)).norm(dim=-1).max()
    assert (centres - key_centres.mean(0)).norm(dim=-1).max() <= 1.5 * spread
    assert not torch.allclose(centres[0], centres[15])  # it does move
    near_far, _ = T.spiral(keys, K0, 10, near=1.0, far=10.0)
    assert torch.isfinite(near_far).all()


def test_layout_classification_and_auto():
    assert T.classify_layout(ring_cameras(12)) == "object"
    assert T.classify_layout(ring_cameras(5, arc=math.pi / 2)) == "object"
    assert T.classify_layout(forward_cameras()) == "forward"
    assert T.classify_layout(walk_cameras()) == "walk"
    # a walk round a block, looking ahead and 30° inwards: the axes span 180° and their
    # least-squares point (the block's centre) is in front of every camera, but no camera
    # looks at it
    ang = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    eyes = np.stack([3 * np.cos(ang), 3 * np.sin(ang), np.ones(10)], -1)
    tangent = np.stack([-np.sin(ang), np.cos(ang), np.zeros(10)], -1)
    inward = -eyes * [1, 1, 0] / 3
    street = look_at_w2c(eyes, eyes + math.cos(math.radians(30)) * tangent + 0.5 * inward, UP)
    x = look_at_point(street)
    assert ((x - camera_centres(street)) * street[:, 2, :3]).sum(-1).min() > 0
    assert T.classify_layout(street) == "walk"
    w2c, K, layout = T.auto_trajectory(ring_cameras(12), K0, 30)
    assert layout == "object" and w2c.shape == (30, 4, 4)
    _, _, layout = T.auto_trajectory(forward_cameras(), K0, 30)
    assert layout == "forward"
    walk = walk_cameras()
    w2c, _, layout = T.auto_trajectory(walk, K0, 30)
    assert layout == "walk" and torch.allclose(w2c[0], walk[0])
    _, _, layout = T.auto_trajectory(walk, K0, 30, layout="forward")
    assert layout == "forward"
    with pytest.raises(ValueError, match="layout"):
        T.auto_trajectory(walk, K0, 30, layout="circle")


# ---------------------------------------------------------------------------------------------- files

def test_camera_path_opengl_to_opencv_geometry(tmp_path):
    """A GL camera at (0, 0, 5) with identity rotation looks down -z at the origin, y up."""
    c2w_gl = np.eye(4)
    c2w_gl[:3, 3] = [0, 0, 5]
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps({"render_height": 96, "render_width": 128,
                                "camera_path": [{"camera_to_world": c2w_gl.reshape(-1).tolist(), "fov": 90.0,
                                                 "aspect": 128 / 96}]}))
    w2c, K, size = F.load_camera_path(path)
    assert size == (96, 128)
    assert torch.allclose(K[0], torch.tensor([[48.0, 0, 64], [0, 48, 48], [0, 0, 1]], dtype=torch.float64))
    pts = torch.tensor([[0.0, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=torch.float64)
    pix, depth = project(pts, K[0], w2c[0])
    assert torch.allclose(pix[0], torch.tensor([64.0, 48.0], dtype=torch.float64))
    assert depth[0].item() == pytest.approx(5.0)
    assert pix[1, 1] < 48  # GL +y (up) is up in the image
    assert pix[2, 0] > 64  # GL +x is right
    # vertical fov of 90 degrees: a point at 45 degrees above the axis lands on the top edge
    top, _ = project(torch.tensor([[0.0, 5.0, 0.0]], dtype=torch.float64), K[0], w2c[0])
    assert top[0, 1].item() == pytest.approx(0.0, abs=1e-9)
    _, K_big, size_big = F.load_camera_path(path, image_size=(192, 256))
    assert size_big == (192, 256) and K_big[0, 1, 1].item() == pytest.approx(96.0)


def test_camera_path_round_trip(tmp_path):
    keys = ring_cameras(6, arc=math.pi)
    w2c, K = T.interpolate(keys, K0, 25)
    out = F.save_camera_path(tmp_path / "path.json", w2c, K, (96, 128), fps=24)
    back, K_back, size = F.load_camera_path(out)
    assert size == (96, 128)
    assert torch.allclose(back, w2c, atol=1e-9) and torch.allclose(K_back, K, atol=1e-9)
    data = json.loads(out.read_text())
    assert data["seconds"] == pytest.approx(25 / 24) and len(data["camera_path"]) == 25
    # with a similarity: written in the world, read back into the normalized frame
    sim = Similarity(torch.from_numpy(Rotation.from_rotvec([0.2, -0.4, 0.9]).as_matrix()),
                     torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64), 3.0)
    F.save_camera_path(tmp_path / "world.json", w2c, K, (96, 128), similarity=sim)
    world, _, _ = F.load_camera_path(tmp_path / "world.json")
    assert torch.allclose(world, sim.w2c_to_world(w2c), atol=1e-9)
    normalized, _, _ = F.load_camera_path(tmp_path / "world.json", similarity=sim)
    assert torch.allclose(normalized, w2c, atol=1e-9)
    assert not list(tmp_path.glob(".*partial*"))


def test_save_cameras_json_maps_back_to_world(tmp_path):
    w2c, K = T.orbit(ring_cameras(8), K0, 12)
    sim = Similarity(torch.from_numpy(Rotation.from_rotvec([0.3, 0.1, -0.5]).as_matrix()),
                     torch.tensor([1.0, 2.0, -3.0], dtype=torch.float64), 2.5)
    F.save_cameras_json(tmp_path / "cams.json", w2c, K, (96, 128), similarity=sim)
    world, K_back, size, frame = F.load_cameras_json(tmp_path / "cams.json")
    assert frame == "world" and size == (96, 128) and torch.allclose(K_back, K)
    # centres map with the similarity's inverse, and the world cameras see world points where
    # the normalized cameras see the normalized ones
    assert torch.allclose(camera_centres(world), sim.points_to_world(camera_centres(w2c)), atol=1e-9)
    X = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    p_norm, _ = project(X.expand(12, 1, 3), K, w2c)
    p_world, _ = project(sim.points_to_world(X).expand(12, 1, 3), K, world)
    assert torch.allclose(p_norm, p_world, atol=1e-7)
    F.save_cameras_json(tmp_path / "norm.json", w2c, K, (96, 128))
    same, _, _, frame = F.load_cameras_json(tmp_path / "norm.json")
    assert frame == "normalized" and torch.allclose(same, w2c)


GOOD_C2W = np.eye(4).reshape(-1).tolist()


@pytest.mark.parametrize("content", [
    "{not json",
    "[]",
    json.dumps({"render_height": 10, "render_width": 10}),
    json.dumps({"render_height": 10, "render_width": 10, "camera_path": []}),
    json.dumps({"camera_path": [{"camera_to_world": GOOD_C2W, "fov": 50}]}),  # no size
    json.dumps({"render_height": 10, "render_width": 10, "camera_path": [{"fov": 50}]}),
    json.dumps({"render_height": 10, "render_width": 10, "camera_path": [{"camera_to_world": [1, 2], "fov": 50}]}),
    json.dumps({"render_height": 10, "render_width": 10,
                "camera_path": [{"camera_to_world": GOOD_C2W[:5] + [float("nan")] + GOOD_C2W[6:], "fov": 50}]}),
    json.dumps({"render_height": 10, "render_width": 10, "camera_path": [{"camera_to_world": GOOD_C2W,
                                                                          "fov": float("nan")}]}),
    json.dumps({"render_height": 10, "render_width": 10, "camera_path": [{"camera_to_world": GOOD_C2W, "fov": 180}]}),
    json.dumps({"render_height": 10, "render_width": 10,
                "camera_path": [{"camera_to_world": (2 * np.eye(4)).reshape(-1).tolist(), "fov": 50}]}),
    json.dumps({"render_height": -3, "render_width": 10, "camera_path": [{"camera_to_world": GOOD_C2W, "fov": 50}]}),
    json.dumps({"camera_type": "fisheye", "render_height": 10, "render_width": 10,
                "camera_path": [{"camera_to_world": GOOD_C2W, "fov": 50}]}),
])
def test_malformed_camera_path_raises_project_error(tmp_path, content):
    path = tmp_path / "bad_path.json"
    path.write_text(content)
    with pytest.raises(PointWeaveError) as info:
        F.load_camera_path(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    assert isinstance(info.value, F.CameraPathError)


def test_missing_camera_files_raise_project_error(tmp_path):
    with pytest.raises(F.CameraPathError, match="not found"):
        F.load_camera_path(tmp_path / "nope.json")
    bad = tmp_path / "cams.json"
    bad.write_text(json.dumps({"schema": "pointweave.cameras", "cameras": [{"w2c": [[float("nan")] * 4] * 4,
                                                                            "K": np.eye(3).tolist()}],
                               "height": 4, "width": 4}))
    with pytest.raises(F.CameraPathError, match=str(bad)):
        F.load_cameras_json(bad)


def test_capture_order_recovers_a_shuffled_path():
    keys = walk_cameras(8)
    perm = torch.tensor([3, 0, 6, 1, 7, 2, 5, 4])
    order = T.capture_order(keys[perm])
    recovered = perm[order].tolist()
    assert recovered in (list(range(8)), list(range(7, -1, -1)))


def test_single_camera_gets_a_small_finite_spiral():
    w2c, K, layout = T.auto_trajectory(walk_cameras(1), K0, 12)
    assert layout == "forward" and torch.isfinite(w2c).all()
    moved = (camera_centres(w2c) - camera_centres(walk_cameras(1))).norm(dim=-1)
    assert 0 < moved.max() < 0.2


@settings(max_examples=30, deadline=None)
@given(rotvec=st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3),
       centre=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
       fov=st.floats(0.5, 179.0), height=st.integers(2, 4000), width=st.integers(2, 4000))
def test_camera_path_round_trip_property(tmp_path_factory, rotvec, centre, fov, height, width):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ np.array(centre)
    focal = height / (2 * math.tan(math.radians(fov) / 2))
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    path = tmp_path_factory.mktemp("cp") / "p.json"
    F.save_camera_path(path, torch.from_numpy(w2c)[None], torch.from_numpy(K)[None], (height, width))
    back, K_back, size = F.load_camera_path(path)
    assert size == (height, width)
    assert torch.allclose(back[0], torch.from_numpy(w2c), atol=1e-9 * (1 + max(map(abs, centre))))
    assert torch.allclose(K_back[0], torch.from_numpy(K), rtol=1e-9)
    # GL -> CV: the file's camera looks down its -z; ours down +z, at the same world point
    c2w_gl = np.array(json.loads(path.read_text())["camera_path"][0]["camera_to_world"]).reshape(4, 4)
    ahead = c2w_gl[:3, 3] - c2w_gl[:3, 2]
    pix, depth = project(torch.from_numpy(ahead)[None], K_back[0], back[0])
    assert depth[0].item() == pytest.approx(1.0, rel=1e-6)
    assert torch.allclose(pix[0], K_back[0, :2, 2], atol=1e-6 * max(height, width))
