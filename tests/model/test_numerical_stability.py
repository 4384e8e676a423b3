"""No NaN or inf, forward and backward, at the extremes the issue lists."""

from __future__ import annotations

import pytest
import torch

from pointweave.cameras import Cameras, look_at_w2c
from pointweave.model import PointSet, PointWeave
from pointweave.model.synthetic import intrinsics, random_similarity, toy_views


@pytest.fixture(scope="module")
def model() -> PointWeave:
    torch.manual_seed(0)
    return PointWeave("cpu")


def _step(model: PointWeave, ctx, tgt, K=None, autocast: bool = False):
    """encode + render + backward; asserts every output and every gradient is finite."""
    model.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        pts, out = model(ctx, tgt, K=K)
        loss = (out.image.float() - 0.5).abs().mean() + 0.1 * pts.depths.float().log().abs().mean()
        loss = loss + out.depth.mean() * 1e-3 + out.perp.mean() + out.entropy.mean() * 1e-2
    loss.backward()
    for name in ("image", "depth", "mass", "entropy", "gap", "perp", "features", "context"):
        assert torch.isfinite(getattr(out, name)).all(), name
    assert torch.isfinite(pts.positions).all() and torch.isfinite(pts.depths).all()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    return pts, out


def test_no_point_in_front_of_the_target_falls_back_to_the_background(model):
    ctx, _ = toy_views(height=32, width=32, seed=0)
    # a target camera behind the context cameras, looking away from the scene
    w2c = look_at_w2c(torch.tensor([0.0, 0.0, -0.5]), torch.tensor([0.0, 0.0, -3.0])).float()
    tgt = Cameras(ctx.cameras.K[:, :1], w2c.expand(1, 1, 4, 4).contiguous(), 32, 32)
    pts, out = _step(model, ctx, tgt)
    assert int(out.count.max()) == 0
    assert torch.equal(out.mass, torch.zeros_like(out.mass))
    z = out.features[0, 0]
    assert torch.allclose(z, model.attention.bg_value.detach().view(-1, 1, 1).expand_as(z))


def test_k_larger_than_the_number_of_points(model):
    ctx, tgt = toy_views(height=8, width=8, seed=1)  # M = 2 · 2 · 2 = 8 points
    pts, out = _step(model, ctx, tgt, K=20)
    assert pts.num_points == 8 and int(out.count.max()) <= 8


def test_points_exactly_on_the_rays(model):
    """Every candidate lies on the ray (x = y = 0): finite geometry, cues and gradients."""
    H = W = 9
    K = intrinsics(H, W, 50.0).float()
    K[0, 2], K[1, 2] = 4.5, 4.5  # the centre pixel's ray is the optical axis
    target = Cameras(K[None, None], torch.eye(4)[None, None], H, W)
    o, d = target[0, 0].rays()
    pos = torch.cat([(d * t).reshape(-1, 3) for t in (1.0, 1.5, 2.0)])[None]  # 3 points on every ray
    M = pos.shape[1]
    C, R = model.cfg.point_dim, model.cfg.rank
    leaves = {"positions": pos.clone().requires_grad_(), "base": torch.randn(1, M, C).requires_grad_(),
              "mats": torch.randn(1, M, C, R).requires_grad_()}
    ctx = Cameras(K.expand(1, 2, 3, 3).contiguous(), torch.stack(
        [torch.eye(4), look_at_w2c(torch.tensor([0.3, 0.0, 0.0]), torch.tensor([0.0, 0.0, 2.0])).float()])[None],
        H, W)
    points = PointSet(positions=leaves["positions"], base=leaves["base"], mats=leaves["mats"],
                      dirs=torch.nn.functional.normalize(pos, dim=-1), colors=torch.rand(1, M, 3),
                      confidence=torch.ones(1, M), source_view=torch.zeros(1, M, dtype=torch.long),
                      images=torch.rand(1, 2, 3, H, W), cameras=ctx, depths=torch.full((1, 2, H, W), 1.5),
                      near=torch.full((1, 2), 0.5), far=torch.full((1, 2), 5.0))
    model.zero_grad(set_to_none=True)
    out = model.render(points, target, K=3)  # the 3 points of each pixel's own ray
    (out.image.mean() + out.perp.sum() + out.depth.mean() + out.entropy.mean()).backward()
    assert out.perp[0, 0, 4, 4] < 1e-6  # the on-axis ray: exactly zero offsets
    assert out.perp.max() < 1e-5
    for k, v in leaves.items():
        assert torch.isfinite(v.grad).all(), k
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_world_scale_extremes(model, scale):
    sim = random_similarity(torch.Generator().manual_seed(2), scale)
    ctx, tgt = toy_views(height=32, width=32, seed=2, similarity=sim)
    _step(model, ctx, tgt)


def test_near_far_span_1e_minus3_to_1e3(model):
    ctx, tgt = toy_views(height=32, width=32, seed=3, near=1e-3, far=1e3)
    pts, _ = _step(model, ctx, tgt)
    assert (pts.depths >= ctx.near.min() * 0.999).all() and (pts.depths <= ctx.far.max() * 1.001).all()


@pytest.mark.parametrize("fov", [5.0, 150.0])
def test_field_of_view_extremes(model, fov):
    ctx, tgt = toy_views(height=32, width=32, seed=4, fov_x_deg=fov)
    _step(model, ctx, tgt)


@pytest.mark.parametrize("aspect", [0.25, 4.0])
def test_pixel_aspect_extremes(model, aspect):
    ctx, tgt = toy_views(height=32, width=32, seed=5, aspect=aspect)
    _step(model, ctx, tgt)


def test_bf16_autocast_on_cpu(model):
    ctx, tgt = toy_views(height=32, width=32, seed=6)
    pts, out = _step(model, ctx, tgt, autocast=True)
    with torch.no_grad():
        ref = model.render(model.encode(ctx), tgt)
    assert (out.image.float() - ref.image).abs().mean() < 0.1  # bf16 tracks fp32
