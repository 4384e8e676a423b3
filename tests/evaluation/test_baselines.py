"""Baselines on a synthetic scene with known geometry: splatting, its z-buffer, nearest view."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipelines.evaluation.baselines import camera_distance, fill_holes, forward_splat, nearest_view
from pointweave.cameras import Cameras

H = W = 48
K = torch.tensor([[50.0, 0.0, 24.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def pose(centre=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)) -> torch.Tensor:
    R = torch.from_numpy(Rotation.from_rotvec(rotvec).as_matrix())
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ torch.tensor(centre, dtype=torch.float64)
    return w2c


def texture(points: torch.Tensor) -> torch.Tensor:
    X, Y = points[..., 0], points[..., 1]
    return torch.stack([0.5 + 0.4 * torch.sin(0.7 * X), 0.5 + 0.4 * torch.cos(0.5 * Y),
                        0.5 + 0.2 * torch.sin(0.3 * (X + Y))], -1)


def render_scene(cams: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """A wall at z = 5 and an occluding square |X|, |Y| < 0.5 at z = 3 (ray casting).

    Returns images ``(..., 3, H, W)`` (the square is a flat dark grey) and z-depth ``(..., H, W)``.
    """
    origins, dirs = cams.rays()
    t_wall = (5.0 - origins[..., 2]) / dirs[..., 2]
    t_box = (3.0 - origins[..., 2]) / dirs[..., 2]
    hit_box = origins + t_box.unsqueeze(-1) * dirs
    in_box = (hit_box[..., 0].abs() < 0.5) & (hit_box[..., 1].abs() < 0.5) & (t_box > 0)
    t = torch.where(in_box, t_box, t_wall)
    hit = origins + t.unsqueeze(-1) * dirs
    colour = torch.where(in_box.unsqueeze(-1), torch.full_like(hit, 0.1), texture(hit))
    cam_z = (hit @ cams.w2c[..., :3, :3].transpose(-1, -2).unsqueeze(-3) + cams.w2c[..., None, None, :3, 3])[..., 2]
    return colour.movedim(-1, -3), cam_z


def cameras(w2c_list, height=H, width=W) -> Cameras:
    w2c = torch.stack(w2c_list).unsqueeze(0)
    return Cameras(K.expand(1, len(w2c_list), 3, 3).clone(), w2c, height, width)


def test_splat_into_the_context_camera_is_exact():
    ctx = cameras([pose()])
    images, depth = render_scene(ctx)
    out, cover, zbuf = forward_splat(ctx, images, depth, cameras([pose()]))
    assert cover.all()
    assert torch.allclose(out[0, 0], images[0, 0]) and torch.allclose(zbuf[0, 0], depth[0, 0], rtol=1e-6)


def test_splat_with_true_depth_reproduces_the_target_where_visible():
    ctx = cameras([pose((-0.3, 0.0, 0.0)), pose((0.3, 0.1, 0.0), (0.0, -0.05, 0.0))])
    images, depth = render_scene(ctx)
    tgt = cameras([pose((0.1, -0.1, -0.4), (0.02, 0.03, 0.05))])
    truth, truth_depth = render_scene(tgt)
    out, cover, zbuf = forward_splat(ctx, images, depth, tgt)
    assert out.shape == (1, 1, 3, H, W) and cover.shape == (1, 1, H, W)
    assert cover.float().mean() > 0.85
    err = (out - truth).abs().amax(2)[cover]
    assert err.mean() < 0.01 and torch.quantile(err.float(), 0.95) < 0.05
    # the winning depth is the target's true depth: the z-buffer kept front surfaces only
    assert ((zbuf - truth_depth).abs()[cover] < 0.1).float().mean() > 0.97
    assert (out[0, 0][:, ~cover[0, 0]] == 0).all()  # holes are black
    filled, cover2, _ = forward_splat(ctx, images, depth, tgt, fill=True)
    assert torch.equal(cover, cover2) and torch.equal(filled[..., cover[0, 0]], out[..., cover[0, 0]])
    assert (filled[0, 0].amax(0) > 0).all() and (filled - truth).abs().mean() < 0.03


def test_splat_is_batched_and_handles_invalid_depth():
    ctx = cameras([pose()])
    images, depth = render_scene(ctx)
    ctx2 = Cameras(ctx.K.expand(2, 1, 3, 3), ctx.w2c.expand(2, 1, 4, 4), H, W)
    tgt2 = Cameras(K.expand(2, 3, 3, 3), torch.stack([pose(), pose((0.2, 0, 0)), pose((0, 0, -1))]).expand(2, 3, 4, 4),
                   32, 40)
    bad_depth = depth.expand(2, 1, H, W).clone()
    bad_depth[1, 0, :10] = float("nan")
    bad_depth[1, 0, 10:20] = -1.0
    out, cover, _ = forward_splat(ctx2, images.expand(2, 1, 3, H, W), bad_depth, tgt2)
    assert out.shape == (2, 3, 3, 32, 40) and torch.isfinite(out).all()
    assert cover[1].sum() < cover[0].sum()
    single, _, _ = forward_splat(ctx, images, depth, Cameras(K.expand(1, 1, 3, 3), pose((0.2, 0, 0)).expand(1, 1, 4, 4),
                                                             32, 40))
    assert torch.equal(out[0, 1], single[0, 0])


@pytest.mark.parametrize("near_first", [True, False])
def test_zbuffer_keeps_the_nearer_of_two_overlapping_points(near_first):
    """Two views from the same camera, one a wall at depth 1 (blue), one at depth 2 (red)."""
    red = torch.zeros(3, H, W, dtype=torch.float64)
    red[0] = 1
    blue = torch.zeros(3, H, W, dtype=torch.float64)
    blue[2] = 1
    near = (blue, torch.ones(H, W, dtype=torch.float64))
    far = (red, torch.full((H, W), 2.0, dtype=torch.float64))
    first, second = (near, far) if near_first else (far, near)
    images = torch.stack([first[0], second[0]]).unsqueeze(0)
    depth = torch.stack([first[1], second[1]]).unsqueeze(0)
    ctx = cameras([pose(), pose()])
    out, cover, zbuf = forward_splat(ctx, images, depth, cameras([pose()]))
    assert cover.all()
    assert torch.equal(out[0, 0], blue) and torch.allclose(zbuf, torch.ones_like(zbuf))
    # from a shifted camera the walls move apart (parallax): wherever the near wall lands, it
    # wins; the far wall shows only where the near one does not reach
    side = cameras([pose((0.05, 0, 0))])
    out_side, cover_side, _ = forward_splat(ctx, images, depth, side)
    k = 0 if near_first else 1
    _, near_cover, _ = forward_splat(ctx[:, k:k + 1], images[:, k:k + 1], depth[:, k:k + 1], side)
    assert near_cover.sum() > 0.9 * H * W and (cover_side & ~near_cover).any()
    assert torch.equal(out_side[0, 0][:, near_cover[0, 0]], blue[:, near_cover[0, 0]])
    assert (out_side[0, 0, 0][cover_side[0, 0] & ~near_cover[0, 0]] == 1).all()


def test_fill_holes_grows_from_known_pixels():
    img = torch.zeros(1, 3, 5, 5)
    known = torch.zeros(1, 5, 5, dtype=torch.bool)
    img[0, :, 2, 2] = torch.tensor([0.2, 0.4, 0.6])
    known[0, 2, 2] = True
    out = fill_holes(img, known)
    assert torch.allclose(out, torch.tensor([0.2, 0.4, 0.6]).view(1, 3, 1, 1).expand(1, 3, 5, 5))
    nothing = fill_holes(torch.rand(1, 3, 4, 4), torch.zeros(1, 4, 4, dtype=torch.bool))
    assert torch.equal(nothing, torch.zeros(1, 3, 4, 4))


def test_nearest_view_picks_the_closest_camera():
    centres = [(-1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0)]
    ctx = cameras([pose(c) for c in centres])
    images = torch.arange(4, dtype=torch.float64).view(1, 4, 1, 1, 1).expand(1, 4, 3, H, W)
    tgt = cameras([pose((0.9, 0.2, 0.0)), pose((-3.0, 0.0, 0.0)), pose((0.1, 0.0, 0.3))])
    out, choice = nearest_view(ctx, images, tgt)
    assert choice.tolist() == [[2, 0, 1]]
    assert torch.equal(out[0, :, 0, 0, 0], torch.tensor([2.0, 0.0, 1.0], dtype=torch.float64))


def test_nearest_view_rotation_term_breaks_position_ties():
    """Two views at the same distance from the target; one faces the other way."""
    ctx = cameras([pose((-0.5, 0, 0), (0, math.pi, 0)), pose((0.5, 0, 0))])
    images = torch.stack([torch.zeros(3, H, W), torch.ones(3, H, W)]).unsqueeze(0)
    _, choice = nearest_view(ctx, images, cameras([pose((0.0, 0, 0), (0, 0.1, 0))]))
    assert choice.item() == 1
    # and a much closer but turned-away view still loses to a slightly farther aligned one
    ctx = cameras([pose((0.1, 0, 0), (0, math.pi / 2, 0)), pose((0.6, 0, 0))])
    _, choice = nearest_view(ctx, images, cameras([pose()]))
    assert choice.item() == 1
    _, choice = nearest_view(ctx, images, cameras([pose()]), rotation_weight=0.0)
    assert choice.item() == 0


def test_nearest_view_resamples_to_the_target_size():
    ctx = cameras([pose()])
    images = torch.rand(1, 1, 3, H, W, dtype=torch.float64)
    out, _ = nearest_view(ctx, images, cameras([pose()], height=24, width=32))
    assert out.shape == (1, 1, 3, 24, 32)
    assert out.mean().item() == pytest.approx(images.mean().item(), abs=0.02)


def test_camera_distance_definition():
    a, b = pose((0, 0, 0)), pose((3.0, 4.0, 0.0), (0, 0, 0.5))
    assert camera_distance(a, b).item() == pytest.approx(5.0 + 0.5)
    assert camera_distance(a, b, rotation_weight=2.0, length_scale=5.0).item() == pytest.approx(1.0 + 1.0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_depth_range=st.sampled_from([(-2.0, 2.0), (0.0, 1e-6), (3.0, 6.0)]),
       shift=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3))
def test_zbuffer_matches_brute_force(seed, log_depth_range, shift):
    """Every covered target pixel holds the colour of the nearest point that lands in it."""
    gen = torch.Generator().manual_seed(seed)
    h = w = 8
    lo, hi = log_depth_range
    depth = 10 ** (lo + (hi - lo) * torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64))
    images = torch.rand(1, 2, 3, h, w, generator=gen, dtype=torch.float64)
    K_small = torch.tensor([[6.0, 0, 4], [0, 6.0, 4], [0, 0, 1]], dtype=torch.float64)
    ctx = Cameras(K_small.expand(1, 2, 3, 3), torch.stack([pose(), pose((0.05, 0.02, 0))]).unsqueeze(0), h, w)
    tgt = Cameras(K_small.expand(1, 1, 3, 3), pose(tuple(shift), (0.02, -0.03, 0.01)).expand(1, 1, 4, 4), h, w)
    out, cover, zbuf = forward_splat(ctx, images, depth, tgt)
    points = ctx.unproject(depth).reshape(-1, 3)
    colours = images.permute(0, 1, 3, 4, 2).reshape(-1, 3)
    pix, z = tgt[0, 0].project(points)
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for i in range(len(points)):
        u, v = math.floor(pix[i, 0].item()), math.floor(pix[i, 1].item())
        if z[i] > 0 and 0 <= u < w and 0 <= v < h:
            key = (float(z[i].to(torch.float32)), i)
            best[(v, u)] = min(best.get((v, u), key), key)
    assert cover[0, 0].sum().item() == len(best)
    for (v, u), (zmin, i) in best.items():
        assert cover[0, 0, v, u] and torch.equal(out[0, 0, :, v, u], colours[i])
        assert zbuf[0, 0, v, u].item() == pytest.approx(zmin, rel=1e-6)
