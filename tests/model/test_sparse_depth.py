"""Per-view scale/shift alignment of predicted depth to SfM points (issue #17)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pointweave.model import PointWeave
from pointweave.model.synthetic import toy_views
from pointweave.sparse_depth import align_point_set, fit_scale_shift, sample_depth


@pytest.fixture(scope="module")
def encoded():
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=3)
    with torch.no_grad():
        return model, model.encode(ctx), tgt


@settings(max_examples=60, deadline=None)
@given(scale=st.floats(1e-3, 1e3), shift_frac=st.floats(-0.5, 2.0), n=st.integers(8, 400),
       seed=st.integers(0, 2**31 - 1), depth_exp=st.floats(-6, 6))
def test_noiseless_fit_is_exact_at_any_scale(scale, shift_frac, n, seed, depth_exp):
    g = torch.Generator().manual_seed(seed)
    pred = (10.0 ** depth_exp) * (1.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64))
    shift = shift_frac * scale * float(pred.min())
    target = scale * pred + shift
    fit = fit_scale_shift(pred, target)
    assert math.isclose(fit.scale, scale, rel_tol=1e-6)
    assert abs(fit.shift - shift) <= 1e-6 * max(abs(shift), scale * float(pred.max()))
    assert fit.num_points == n


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), outlier_share=st.floats(0.0, 0.3))
def test_fit_ignores_thirty_percent_gross_outliers(seed, outlier_share):
    g = torch.Generator().manual_seed(seed)
    n = 300
    pred = 2.0 + 6.0 * torch.rand(n, generator=g, dtype=torch.float64)
    target = 1.7 * pred + 0.4
    bad = torch.rand(n, generator=g) < outlier_share
    target[bad] = target[bad] * (0.2 + 5.0 * torch.rand(int(bad.sum()), generator=g, dtype=torch.float64))
    fit = fit_scale_shift(pred, target)
    assert abs(fit.scale - 1.7) < 1e-3
    assert abs(fit.shift - 0.4) < 1e-2


def test_few_or_invalid_points_give_scale_only_or_nothing():
    pred = torch.tensor([1.0, 2.0, 4.0, float("nan"), -1.0])
    target = 2.0 * pred
    fit = fit_scale_shift(pred, target)  # 3 valid pairs: scale only
    assert fit.shift == 0.0 and math.isclose(fit.scale, 2.0) and fit.num_points == 3
    none = fit_scale_shift(torch.tensor([1.0]), torch.tensor([3.0]))
    assert none.is_identity and none.num_points == 1


def test_a_shift_that_would_flip_depth_falls_back_to_scale_only():
    pred = torch.linspace(1.0, 2.0, 50, dtype=torch.float64)
    target = 3.0 * pred - 2.9  # the nearest point ends at 0.1: fine
    assert fit_scale_shift(pred, target).shift < 0
    pred_wide = torch.cat([torch.tensor([0.01], dtype=torch.float64), pred])
    target_wide = torch.cat([torch.tensor([0.5], dtype=torch.float64), target])
    fit = fit_scale_shift(pred_wide, target_wide)
    assert fit.scale * 0.01 + fit.shift > 0


def test_sample_depth_reads_pixel_centres():
    depth = torch.arange(12.0).view(3, 4)
    uv = torch.tensor([[0.5, 0.5], [3.5, 2.5], [1.5, 1.5]])
    assert torch.allclose(sample_depth(depth, uv), torch.tensor([0.0, 11.0, 5.0]), atol=1e-5)


def test_alignment_to_a_scaled_copy_of_the_points_recovers_them(encoded):
    _, points, _ = encoded
    V = points.depths.shape[1]
    true_scale, true_shift = 1.3, 0.05
    # the "SfM" points: each view's own lifted points, pushed along their rays by z' = s z + t
    sparse = []
    for v in range(V):
        mine = points.source_view[0] == v
        c = points.cameras.centres[0, v].float()
        rel = points.positions[0, mine] - c
        z = rel @ points.cameras.w2c[0, v, 2, :3].float()
        sparse.append(c + rel * ((true_scale * z + true_shift) / z).unsqueeze(-1))
    aligned, fits = align_point_set(points, [sparse])
    for fit in fits[0]:
        assert abs(fit.scale - true_scale) < 0.05 and abs(fit.shift - true_shift) < 0.05 * points.depths.mean()
    # points move along their own rays: the direction from their source camera is unchanged
    assert torch.allclose(aligned.dirs, points.dirs)
    centers = points.cameras.centres[0].float()[points.source_view[0]]
    before = torch.nn.functional.normalize(points.positions[0] - centers, dim=-1)
    after = torch.nn.functional.normalize(aligned.positions[0] - centers, dim=-1)
    assert torch.allclose(before, after, atol=1e-5)
    assert not torch.allclose(aligned.positions, points.positions)


def test_no_points_leaves_the_point_set_and_the_render_unchanged(encoded):
    model, points, tgt = encoded
    aligned, fits = align_point_set(points, [[None] * points.depths.shape[1]])
    assert all(f.is_identity for f in fits[0])
    assert torch.equal(aligned.positions, points.positions) and torch.equal(aligned.depths, points.depths)
    with torch.no_grad():
        assert torch.equal(model.render(aligned, tgt).image, model.render(points, tgt).image)
