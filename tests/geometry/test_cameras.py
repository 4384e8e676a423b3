"""Camera geometry core: properties at the extremes and agreement with kornia; the numpy pose math
(pointweave.poses) against its torch counterparts."""

from __future__ import annotations

import kornia.geometry.camera as KC
import kornia.geometry.linalg as KL
import numpy as np
import pytest
import torch
from geometry_strategies import intrinsics, w2c_matrices
from hypothesis import given
from hypothesis import strategies as st

from pointweave import poses
from pointweave.cameras import (
    Cameras,
    c2w_from_w2c,
    camera_centres,
    crop_intrinsics,
    look_at_w2c,
    pixel_grid,
    project,
    rays,
    relative_pose,
    resize_intrinsics,
    unproject_depth,
    unproject_pixels,
)

H, W = 12, 16


@given(w2c=w2c_matrices(), K=intrinsics(W, H), log_depth=st.floats(-3, 3), spread=st.floats(0, 2))
def test_project_unproject_returns_pixel_grid(w2c, K, log_depth, spread):
    gen = torch.Generator().manual_seed(0)
    depth = (10.0 ** log_depth) * (1 + spread * torch.rand(H, W, generator=gen, dtype=torch.float64))
    points = unproject_depth(depth, K, w2c)
    pixels, z = project(points.reshape(-1, 3), K, w2c)
    grid = pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2)
    assert torch.allclose(z, depth.reshape(-1), rtol=1e-9, atol=0)
    assert torch.allclose(pixels, grid, atol=1e-6 * max(W, H))


def test_pixel_centres_are_half_integers_and_stride_centres():
    grid = pixel_grid(4, 8)
    assert grid[0, 0].tolist() == [0.5, 0.5]
    assert grid[3, 7].tolist() == [7.5, 3.5]
    strided = pixel_grid(8, 8, stride=4)
    assert strided.shape == (2, 2, 2)
    assert strided[0, 0].tolist() == [2.0, 2.0] and strided[1, 1].tolist() == [6.0, 6.0]


@given(w2c=w2c_matrices(), K=intrinsics(W, H))
def test_matches_kornia_projection(w2c, K):
    pts = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 3
    cam = KL.transform_points(w2c[None], pts[None])[0]
    keep = cam[:, 2] > 0.1
    pixels, depth = project(pts, K, w2c)
    expected = KC.project_points(cam[keep], K)
    assert torch.allclose(pixels[keep], expected, atol=1e-6 * K[0, 0].item())
    assert torch.allclose(depth, cam[:, 2], atol=1e-10)
    # unprojection agrees with kornia's (normalize=False means depth is z-depth)
    back = unproject_pixels(pixels[keep], depth[keep], K, w2c)
    cam_back = KC.unproject_points(pixels[keep], depth[keep, None], K, normalize=False)
    assert torch.allclose(back, pts[keep], atol=1e-6 * (1 + pts.abs().max().item()))
    assert torch.allclose(KL.transform_points(w2c[None], back[None])[0], cam_back, atol=1e-6)


@given(w2c=w2c_matrices())
def test_inverse_centres_and_relative_pose(w2c):
    c2w = c2w_from_w2c(w2c)
    assert torch.allclose(c2w, torch.linalg.inv(w2c), atol=1e-9)
    assert torch.allclose(camera_centres(w2c), c2w[:3, 3], atol=1e-9)
    other = w2c.clone()
    other[:3, 3] += torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    rel = relative_pose(w2c, other)
    assert torch.allclose(rel @ w2c, other, atol=1e-9)
    # kornia's relative_transformation works on c2w poses: inv(c2w_a) @ c2w_b is cam b in cam a
    assert torch.allclose(KL.relative_transformation(c2w[None], c2w_from_w2c(other)[None])[0],
                          torch.linalg.inv(rel), atol=1e-9)


@given(w2c=w2c_matrices(), K=intrinsics(W, H))
def test_rays_are_unit_and_hit_their_pixels(w2c, K):
    origins, dirs = rays(K, w2c, H, W)
    assert origins.shape == dirs.shape == (H, W, 3)
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(H, W, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(origins[0, 0], camera_centres(w2c), atol=1e-9)
    pixels, depth = project((origins + 2.5 * dirs).reshape(-1, 3), K, w2c)
    assert (depth > 0).all()
    assert torch.allclose(pixels, pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2), atol=1e-5)


@given(w2c=w2c_matrices(), K=intrinsics(W, H), sx=st.floats(0.1, 8), sy=st.floats(0.1, 8),
       left=st.integers(0, W // 2), top=st.integers(0, H // 2))
def test_resize_and_crop_keep_projection_consistent(w2c, K, sx, sy, left, top):
    pts = torch.randn(20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + \
        camera_centres(w2c) + 5 * c2w_from_w2c(w2c)[:3, 2]
    pixels, _ = project(pts, K, w2c)
    resized, _ = project(pts, resize_intrinsics(K, sx, sy), w2c)
    assert torch.allclose(resized, pixels * torch.tensor([sx, sy], dtype=torch.float64), rtol=1e-9, atol=1e-6)
    cropped, _ = project(pts, crop_intrinsics(K, left, top), w2c)
    assert torch.allclose(cropped, pixels - torch.tensor([left, top], dtype=torch.float64), atol=1e-6)


def test_resize_maps_pixel_centres_to_pixel_centres():
    # A 2x downscale maps the centre of a 2x2 block (1.0, 1.0) to the centre of pixel 0 (0.5, 0.5).
    K = torch.tensor([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    cams = Cameras(K, torch.eye(4), 48, 64).resized(24, 32)
    assert cams.K[0, 2] == 16 and cams.K[1, 2] == 12 and cams.K[0, 0] == 25
    point = unproject_pixels(torch.tensor([[1.0, 1.0]]), torch.tensor([3.0]), K, torch.eye(4))
    pix, _ = cams.project(point)
    assert torch.allclose(pix, torch.tensor([[0.5, 0.5]]), atol=1e-6)


def test_cameras_any_batch_shape_and_fov():
    fx = float(32 / np.tan(np.deg2rad(45)))
    K = torch.tensor([[fx, 0, 32], [0, fx, 32], [0, 0, 1]]).expand(2, 3, 3, 3)
    w2c = torch.eye(4).expand(2, 3, 4, 4)
    cams = Cameras(K, w2c, 64, 64)
    assert cams.batch_shape == (2, 3)
    assert cams[1].batch_shape == (3,)
    assert cams.reshape(6).batch_shape == (6,)
    fov_x, fov_y = cams.fov_degrees()
    assert torch.allclose(fov_x, torch.full((2, 3), 90.0), atol=1e-4)
    origins, dirs = cams.rays(stride=4)
    assert dirs.shape == (2, 3, 16, 16, 3)
    pts = cams.unproject(torch.ones(2, 3, 16, 16), stride=4)
    pix, depth = cams.project(pts.reshape(2, 3, -1, 3))
    assert torch.allclose(pix, pixel_grid(64, 64, stride=4).reshape(-1, 2).expand(2, 3, -1, 2), atol=1e-4)
    with pytest.raises(ValueError):
        Cameras(torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(3, 4, 4), 4, 4)


def test_points_behind_camera_report_negative_depth_without_inf():
    pixels, depth = project(torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]), torch.eye(3), torch.eye(4))
    assert depth[0] < 0 and depth[1] == 0
    assert torch.isfinite(pixels).all()


@given(w2c_matrices())
def test_numpy_centres_and_forwards_match_the_torch_camera(w2c):
    w2c = w2c.double()
    np.testing.assert_allclose(poses.centres(w2c.numpy()), camera_centres(w2c).numpy(), rtol=1e-9, atol=1e-9)
    fwd = poses.forwards(w2c.numpy())
    np.testing.assert_allclose(fwd, c2w_from_w2c(w2c)[..., :3, 2].numpy(), atol=1e-9)
    np.testing.assert_allclose(poses.w2c_from(w2c.numpy()[..., :3, :3], poses.centres(w2c.numpy())), w2c.numpy(),
                               atol=1e-9)


def test_look_at_constructions_agree():
    rng = np.random.default_rng(0)
    eyes, targets = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    up = np.array([0.0, -1.0, 0.0])
    batched = poses.look_at_w2c(eyes, targets, up)
    for eye, target, M in zip(eyes, targets, batched, strict=True):
        np.testing.assert_allclose(poses.look_at_one(eye, target, up), M, atol=1e-12)
        np.testing.assert_allclose(look_at_w2c(torch.from_numpy(eye), torch.from_numpy(target)).numpy(), M, atol=1e-12)
        np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-12)
        assert (M[:3, :3] @ target + M[:3, 3])[2] > 0 and M[1, :3] @ up < 0  # looks at target, image up is `up`
    ring = poses.look_at_w2c(np.stack([np.cos(np.arange(6.0)), np.zeros(6), np.sin(np.arange(6.0))], -1) * 3,
                             np.zeros((6, 3)), up)
    np.testing.assert_allclose(poses.look_at_point(ring), np.zeros(3), atol=1e-9)
