"""Adaptive K per pixel (``render(k_min=...)``): each pixel attends over the candidates within a radius,
and gets exactly what a fixed-K render with that pixel's K gives it."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from pointweave.errors import PointWeaveError
from pointweave.model import PointWeave
from pointweave.model.budget import apply_budget, budget_setting
from pointweave.model.stages import k_levels as _k_levels
from pointweave.model.synthetic import toy_views
from pointweave.options import RenderOptions

PER_PIXEL = ("depth", "mass", "entropy", "gap", "perp", "features")


@pytest.fixture(scope="module")
def scene():
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=3)
    with torch.no_grad():
        points = model.encode(ctx)
    return model, points, tgt


def test_levels_count_the_candidates_inside_the_radius_rounded_up_and_clamped():
    uv = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 0.0], [9.0, 9.0], [0.5, 0.5]]])
    idx = torch.tensor([[[0, 5, 1, 2, 3, 4]]])  # nearest first, for the query at the origin
    valid = torch.ones(1, 1, 6, dtype=torch.bool)
    q = torch.zeros(1, 2)
    levels = lambda r2, kmin, K: int(_k_levels(uv, idx[..., :K], valid[..., :K], q, torch.tensor([r2]), kmin, K))
    assert levels(1.0, 1, 6) == 3  # (0,0), (0.5,0.5), (1,0) lie within radius 1
    assert levels(4.0, 1, 6) == 4
    assert levels(4.0, 3, 6) == 6  # 4 rounded up to a multiple of 3
    assert levels(1e6, 1, 5) == 5  # clamped to K
    assert levels(1e-6, 2, 6) == 2  # at least k_min
    valid[..., 1] = False
    assert levels(1.0, 1, 6) == 2  # masked candidates do not count


def test_kmin_equal_to_k_or_a_huge_radius_is_the_fixed_k_render(scene):
    model, points, tgt = scene
    with torch.no_grad():
        ref = model.render(points, tgt, K=12)
        for out in (model.render(points, tgt, K=12, k_min=12), model.render(points, tgt, K=12, k_min=3, k_radius=1e4)):
            for name in (*PER_PIXEL, "count", "image"):
                torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=1e-5, atol=1e-5)


def test_every_pixel_gets_the_fixed_k_result_for_its_own_k(scene):
    model, points, tgt = scene
    K, kmin = 12, 4
    with torch.no_grad():
        out = model.render(points, tgt, K=K, k_min=kmin, k_radius=1.2)
        fixed = {k: model.render(points, tgt, K=k) for k in (4, 8, 12)}
    # the count of valid candidates tells each pixel's level (the toy scene has >= K points in front)
    levels = out.count[0, 0]
    assert set(levels.unique().tolist()) <= {4, 8, 12} and len(levels.unique()) >= 2, levels.unique()
    for k, ref in fixed.items():
        sel = levels == k
        for name in PER_PIXEL:
            a, b = getattr(out, name)[0, 0], getattr(ref, name)[0, 0]
            if a.ndim == 3:  # features (C, H, W)
                a, b = a[:, sel], b[:, sel]
            else:
                a, b = a[sel], b[sel]
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=f"{name} at K={k}")
    assert torch.isfinite(out.image).all()


def test_thinner_points_get_fewer_candidates(scene):
    model, points, tgt = scene
    thin = apply_budget(points, budget_setting("stride8"))
    with torch.no_grad():
        dense = model.render(points, tgt, K=20, k_min=5).count.float().mean()
        sparse = model.render(thin, tgt, K=20, k_min=5).count.float().mean()
    assert sparse < dense


def test_adaptive_k_arguments_are_checked(scene):
    model, points, tgt = scene
    for kw in ({"K": 5, "k_min": -1}, {"K": 5, "k_min": 2, "k_radius": 0.0}):
        with pytest.raises(PointWeaveError, match="render option k_(min|radius)"):
            model.render(points, tgt, **kw)
    with torch.no_grad():  # 0 and k_min >= K mean a fixed K
        ref = model.render(points, tgt, K=5)
        for k_min in (0, 5, 9):
            assert torch.equal(model.render(points, tgt, K=5, k_min=k_min).image, ref.image)


def test_k_min_in_the_options_is_adaptive_k_and_zero_turns_it_off(scene):
    model, points, tgt = scene
    with torch.no_grad():
        fixed = model.render(points, tgt, K=12)
        explicit = model.render(points, tgt, K=12, k_min=4, k_radius=1.2)
        adaptive = RenderOptions(K=12, k_min=4, k_radius=1.2)
        by_options = model.render(points, tgt, adaptive)
        off = model.render(points, tgt, adaptive, k_min=0)  # the keyword overrides the options' field
    assert torch.equal(by_options.image, explicit.image) and torch.equal(off.image, fixed.image)
    assert not torch.equal(explicit.count, fixed.count)


def test_adaptive_k_is_chunk_invariant(scene):
    model, points, tgt = scene
    with torch.no_grad():
        whole = model.render(points, tgt, K=12, k_min=4, chunk=32 * 32)
        part = model.render(points, tgt, K=12, k_min=4, chunk=100)
    for f in dataclasses.fields(whole):
        torch.testing.assert_close(getattr(part, f.name), getattr(whole, f.name), rtol=1e-5, atol=1e-5)


def test_the_decoder_sees_the_entropy_rescaled_to_the_presets_k(scene, monkeypatch):
    model, points, tgt = scene
    monkeypatch.setenv("POINTWEAVE_NO_KERNELS", "1")  # the module forward, where the spy sits (not the CPU fast path)
    seen = []
    forward = type(model.decoder).forward
    monkeypatch.setattr(type(model.decoder), "forward", lambda self, x, w: seen.append(x) or forward(self, x, w))
    C = model.cfg.point_dim
    with torch.no_grad():
        for K in (model.cfg.knn_k, 7):
            out = model.render(points, tgt, RenderOptions(decoder_border=0), K=K)  # unpadded: pixel for pixel
            entropy_in = seen[-1][:, C + 2]
            factor = 1.0 if K == model.cfg.knn_k else math.log(model.cfg.knn_k + 1) / math.log(K + 1)
            if K == model.cfg.knn_k:  # exactly the raw cue at the preset's K: the trained behaviour is unchanged
                assert torch.equal(entropy_in, out.entropy[:, 0])
            torch.testing.assert_close(entropy_in, out.entropy[:, 0] * factor)
    assert out.entropy.max() <= math.log(7 + 1) + 1e-5  # the returned cue stays the raw entropy
