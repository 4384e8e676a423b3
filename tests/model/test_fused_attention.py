"""The fused CPU attention + retrieval kernel against the PyTorch reference (RayPointAttention, retrieve_context)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from pointweave.cameras import pixel_grid
from pointweave.model import PointWeave, fused, kernels
from pointweave.model.attention import ray_frame
from pointweave.model.knn import ProjectedPointIndex
from pointweave.model.retrieval import retrieval_views, retrieve_context
from pointweave.model.synthetic import toy_views

pytestmark = pytest.mark.skipif(not fused.available(), reason="no C compiler: the fused kernel falls back")

FIELDS = ("z", "depth", "mass", "entropy", "gap", "perp", "alpha", "alpha_bg")


@pytest.fixture(scope="module")
def scene():
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    with torch.no_grad():  # trained-looking scores: spread the weights so the softmax is not flat
        model.attention.f_theta.weight.mul_(30)
        model.attention.u_theta.weight.mul_(10)
        model.attention.bg_score.fill_(0.5)
        model.attention.bg_value.normal_()
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=0)
    with torch.no_grad():
        pts = model.encode(ctx)
    return model, pts, tgt


def _inputs(pts, cam, K: int, drop: float = 0.0):
    uv, z = cam.project(pts.positions.float())
    valid = z > 1e-6
    if drop:
        valid &= torch.rand(valid.shape, generator=torch.Generator().manual_seed(1)) > drop
    H, W = cam.height, cam.width
    q = pixel_grid(H, W).reshape(-1, 2)
    idx, mask = ProjectedPointIndex(uv[0], valid[0]).query(q, K)
    o, d = cam.rays()
    o, d = o.reshape(1, -1, 3).float(), d.reshape(1, -1, 3).float()
    ex, ey = ray_frame(d, cam.w2c.float())
    return o, d, ex, ey, idx[None], mask[None]


def _compare(model, pts, rays, table_k: int | None = None, ramp: float = 0.0):
    from pointweave.model.stages import point_table

    o, d, ex, ey, idx, valid = rays
    K = idx.shape[-1]
    table = point_table(pts, table_k or K)
    log_depths = torch.log(pts.depths.float().clamp_min(1e-12)).unsqueeze(2)
    views = retrieval_views(pts.num_views, 2)
    retrieval = dict(images=pts.images, cameras=pts.cameras, log_depths=log_depths, views=views, clip=5.0,
                     ramp=ramp)
    with torch.no_grad():
        ref = model.attention(o, d, ex, ey, idx, valid, pts.positions, pts.dirs, table)
        got, w = fused.fused_attention(model.attention, o, d, ex, ey, idx, valid, pts.positions, pts.dirs, table,
                                       retrieval=retrieval)
        for name in FIELDS:
            assert torch.allclose(getattr(got, name), getattr(ref, name), atol=1e-5, rtol=1e-5), name
        assert torch.equal(got.count, ref.count)
        # W at the fused x_i equals the reference retrieval at that x_i (a 1e-7 change in d̂ moves x_i, and
        # colours at an image edge move with it: W is compared at the same point)
        x = o + got.depth.unsqueeze(-1) * d
        expected = retrieve_context(x, pts.images, pts.cameras, log_depths, views, clip=5.0, ramp=ramp)
        assert torch.allclose(w, expected, atol=1e-5)
    return ref, got, w


@pytest.mark.parametrize("K", [1, 2, 5, 20, 64])
def test_fused_equals_reference(scene, K):
    model, pts, tgt = scene
    _compare(model, pts, _inputs(pts, tgt[:, 0], K))


@pytest.mark.parametrize("ramp", [0.05, 0.25, 1.0])
def test_fused_validity_ramp_equals_reference(scene, ramp):
    """With a validity ramp the kernel's W is the reference's, and soft values really occur."""
    model, pts, tgt = scene
    _, _, w = _compare(model, pts, _inputs(pts, tgt[:, 0], 8), ramp=ramp)
    valid = w[..., 3::5]
    assert ((valid > 0) & (valid < 1)).any()


def test_masked_slots_and_rays_without_candidates(scene):
    model, pts, tgt = scene
    o, d, ex, ey, idx, valid = _inputs(pts, tgt[:, 0], 8, drop=0.5)
    valid[:, :40] = False  # rays with no valid candidate at all: background only
    ref, got, _ = _compare(model, pts, (o, d, ex, ey, idx, valid))
    assert torch.allclose(got.alpha_bg[:, :40], torch.ones(1, 40))
    assert got.perp[:, :40].eq(0).all() and got.depth[:, :40].eq(0).all()


def test_far_points_use_the_large_argument_path(scene):
    """Coordinates beyond 1e5 in a frequency's argument take libm's sin/cos: still equal."""
    import copy

    model, pts, tgt = scene
    model = copy.deepcopy(model)
    att = model.attention
    with torch.no_grad():  # no identity terms: with x ≈ 1e5 in them the scores would be ≈ 1e4 and ill-conditioned
        att.f_theta.weight[:, :3] = 0
        att.u_theta.weight[:, att.dim_d:att.dim_d + 3] = 0
    rays = list(_inputs(pts, tgt[:, 0], 5))
    far = pts.positions.clone()
    far[:, ::3] *= 3e5
    pts_far = type(pts)(**{**pts.__dict__, "positions": far})
    _compare(model, pts_far, tuple(rays))


def test_usable_only_without_autograd_and_on_supported_sizes(scene, monkeypatch):
    model, pts, _ = scene
    t = torch.zeros(1, requires_grad=True)
    assert fused.usable(model.attention, pts.positions, K=20)
    assert not fused.usable(model.attention, pts.positions, K=fused.KMAX + 1)
    with torch.enable_grad():
        assert not fused.usable(model.attention, t, K=20)
    monkeypatch.setattr(fused, "_lib", lambda: None)  # no compiler: the reference path
    assert not fused.usable(model.attention, pts.positions, K=20)


def test_a_failed_build_warns_once_and_returns_none(monkeypatch, tmp_path):
    monkeypatch.setenv("POINTWEAVE_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_loaded", {})
    monkeypatch.setattr(kernels, "_warned", set())
    with pytest.warns(RuntimeWarning, match="unavailable") as record:
        assert kernels.load("broken", "this is not C;", {}) is None
        assert kernels.load("broken", "this is not C;", {}) is None
    assert len(record) == 1
    monkeypatch.setenv(kernels.DISABLE_ENV, "1")
    assert kernels.load("other", "int f(void) { return 1; }", {}) is None


def test_no_compiler_is_one_warning_for_every_kernel(monkeypatch, tmp_path):
    monkeypatch.setenv("POINTWEAVE_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_loaded", {})
    monkeypatch.setattr(kernels, "_warned", set())
    monkeypatch.setattr(kernels, "_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler") as record:
        assert kernels.load("a", "int f(void) { return 1; }", {}) is None
        assert kernels.load("b", "int g(void) { return 2; }", {}) is None
    assert len(record) == 1


def test_the_point_major_cache_never_serves_another_tables_copy():
    """A freed table's address is reused by the next one of the same shape: the copy must still be the new one's."""
    for mode in (torch.inference_mode, torch.no_grad):
        with mode():
            fused._table_cache = None
            addresses = set()
            for seed in range(12):
                table = torch.rand(9, 700, 32, generator=torch.Generator().manual_seed(seed))
                addresses.add(table.data_ptr())
                got = fused._point_major(table)
                assert torch.equal(got, table.transpose(0, 1).contiguous()), (mode.__name__, seed)
                assert fused._point_major(table) is got  # the same table is served from the cache
                del table, got
    # the loop above only tests the bug when an address came round again
    assert len(addresses) < 12


def test_the_point_table_cache_serves_only_the_same_unchanged_point_set(scene):
    """Frames of one point set share one table; a new point set (even at a reused address) or changed features
    get their own, and training (autograd) never reads the cache."""
    from pointweave.model import stages

    pts = scene[1]
    with torch.no_grad():
        stages._table_cache = None
        first = stages.point_table(pts, 20)
        assert stages.point_table(pts, 20) is first
        assert stages.point_table(pts, 5) is not first and stages.point_table(pts, 5).shape[1] == first.shape[1] - 15
        for seed in range(6):  # new point sets of the same shape, the old one freed each time
            base = torch.rand(pts.base.shape, generator=torch.Generator().manual_seed(seed))
            other = dataclasses.replace(pts, base=base)
            got = stages.point_table(other, 20)
            assert torch.equal(got, stages._build_table(other, 20)), seed
            del other, got, base
        changed = dataclasses.replace(pts, base=pts.base.clone())
        before = stages.point_table(changed, 20)
        changed.base.add_(1.0)  # in place: a new version
        assert torch.equal(stages.point_table(changed, 20), stages._build_table(changed, 20))
        assert not torch.equal(before, stages._build_table(changed, 20))
    base = pts.base.clone().requires_grad_(True)
    with torch.enable_grad():
        trained = dataclasses.replace(pts, base=base)
        assert stages.point_table(trained, 20) is not stages.point_table(trained, 20)
