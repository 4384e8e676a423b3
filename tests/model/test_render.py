"""The full model: encode/render contracts, invariance, chunking, presets."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from pointweave.cameras import Cameras
from pointweave.errors import PointWeaveError
from pointweave.model import PointSet, PointWeave, describe_preset
from pointweave.model.cost_volume import neighbor_views
from pointweave.model.synthetic import random_similarity, toy_views
from pointweave.presets import get_preset, preset_names


@pytest.fixture(scope="module")
def cpu_model() -> PointWeave:
    torch.manual_seed(0)
    return PointWeave("cpu").eval()


def test_world_similarity_then_normalization_leaves_the_render_unchanged(cpu_model):
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, targets=1, seed=7)
        ref = cpu_model.render(cpu_model.encode(ctx), tgt)
        for scale in (1e-4, 0.37, 1e4):
            sim = random_similarity(g, scale)
            c2, t2 = toy_views(height=32, width=32, targets=1, seed=7, similarity=sim)
            out = cpu_model.render(cpu_model.encode(c2), t2)
            assert (out.image - ref.image).abs().max() <= 1e-4
            assert (out.depth - ref.depth).abs().max() <= 1e-4 * ref.depth.abs().max()
        # the control: the same moved world *without* normalization renders something else
        R, t, s = random_similarity(g, 3.0)
        moved = ctx.cameras.w2c.double().clone()
        moved[..., :3, :3] = moved[..., :3, :3] @ R.T
        moved[..., :3, 3] = s * moved[..., :3, 3] - (moved[..., :3, :3] @ t.view(3, 1)).squeeze(-1)
        tw = tgt.w2c.double().clone()
        tw[..., :3, :3] = tw[..., :3, :3] @ R.T
        tw[..., :3, 3] = s * tw[..., :3, 3] - (tw[..., :3, :3] @ t.view(3, 1)).squeeze(-1)
        raw = dataclasses.replace(ctx, cameras=Cameras(ctx.cameras.K, moved.float(), 32, 32), near=ctx.near * s,
                                  far=ctx.far * s)
        out = cpu_model.render(cpu_model.encode(raw), Cameras(tgt.K, tw.float(), 32, 32))
        assert (out.image - ref.image).abs().max() > 1e-3


def test_chunked_render_is_identical_to_the_whole_frame(cpu_model):
    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, targets=1, seed=1, target_size=(36, 44))
        pts = cpu_model.encode(ctx)
        whole = cpu_model.render(pts, tgt, chunk=36 * 44)
        for chunk in (100, 777):
            part = cpu_model.render(pts, tgt, chunk=chunk)
            for f in dataclasses.fields(whole):
                assert torch.equal(getattr(whole, f.name), getattr(part, f.name)), (chunk, f.name)
        assert whole.image.shape == (1, 1, 3, 36, 44)


def test_encode_once_render_many_equals_separate_calls(cpu_model):
    with torch.no_grad():
        ctx, tgt = toy_views(batch=2, height=32, width=32, targets=2, seed=2)
        many = cpu_model.render(cpu_model.encode(ctx), tgt)
        for t in range(2):
            one = cpu_model.render(cpu_model.encode(ctx), tgt[:, t:t + 1])
            assert torch.equal(one.image[:, 0], many.image[:, t])
            assert torch.equal(one.features[:, 0], many.features[:, t])
        # batch elements are independent too
        single = cpu_model.render(cpu_model.encode(_batch(ctx, 1)), tgt[1:2])
        assert torch.allclose(single.image[0], many.image[1], atol=1e-5)


def _batch(views, b):
    return dataclasses.replace(views, images=views.images[b:b + 1], cameras=views.cameras[b:b + 1],
                               near=views.near[b:b + 1], far=views.far[b:b + 1])


def test_k_is_a_render_time_dial_and_backends_agree(cpu_model):
    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, seed=3)
        pts = cpu_model.encode(ctx)
        o5 = cpu_model.render(pts, tgt, K=5)
        o20 = cpu_model.render(pts, tgt, K=20)
        assert int(o5.count.max()) == 5 and int(o20.count.max()) == 20
        assert not torch.equal(o5.image, o20.image)
        o20t = cpu_model.render(pts, tgt, K=20, knn_backend="torch")
        assert torch.equal(o20.image, o20t.image)


def test_point_set_contents_save_load_and_move(cpu_model, tmp_path):
    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, seed=4)
        pts = cpu_model.encode(ctx)
    cfg = cpu_model.cfg
    M = 2 * 8 * 8
    assert pts.positions.shape == (1, M, 3) and pts.base.shape == (1, M, cfg.point_dim)
    assert pts.mats.shape == (1, M, cfg.point_dim, cfg.rank) and pts.dirs.shape == (1, M, 3)
    assert torch.allclose(pts.dirs.norm(dim=-1), torch.ones(1, M), atol=1e-5)
    assert pts.source_view.tolist()[0] == [0] * 64 + [1] * 64
    assert pts.depths.shape == (1, 2, 32, 32) and ((pts.confidence > 0) & (pts.confidence <= 1)).all()
    assert ((pts.depths >= ctx.near[..., None, None] * 0.999) & (pts.depths <= ctx.far[..., None, None] * 1.001)).all()
    # the points lie on their source rays at the predicted depth
    uv, z = pts.cameras[:, 0].project(pts.positions[:, :64])
    assert torch.allclose(uv[0, :2], torch.tensor([[2.0, 2.0], [6.0, 2.0]]), atol=1e-3)
    path = tmp_path / "scene.points"
    pts.save(path)
    back = PointSet.load(path)
    with torch.no_grad():
        a = cpu_model.render(pts, tgt)
        b = cpu_model.render(back, tgt)
        c = cpu_model.render(back.to(torch.float64), tgt)
    assert torch.equal(a.image, b.image)
    assert torch.allclose(a.image, c.image, atol=1e-5)
    assert back.to(torch.float64).source_view.dtype == torch.long
    with pytest.raises(PointWeaveError):
        PointSet.load(tmp_path / "missing.points")
    torch.save({"hello": 1}, tmp_path / "bad.points")
    with pytest.raises(PointWeaveError):
        PointSet.load(tmp_path / "bad.points")


@pytest.mark.parametrize("views", [3, 5])
def test_more_context_views(cpu_model, views):
    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, views=views, seed=5)
        nb = neighbor_views(ctx.cameras, 2)
        assert nb.shape == (1, views, 2)
        centers = ctx.cameras.centres[0]
        for v in range(views):
            d = (centers - centers[v]).norm(dim=-1)
            d[v] = float("inf")
            assert set(nb[0, v].tolist()) == set(torch.argsort(d)[:2].tolist())
        out = cpu_model.render(cpu_model.encode(ctx), tgt)
        assert out.context.shape[2] == 10 and torch.isfinite(out.image).all()


def test_input_validation(cpu_model):
    ctx, tgt = toy_views(height=32, width=32, seed=6)
    with pytest.raises(PointWeaveError):
        cpu_model.encode(dataclasses.replace(ctx, images=ctx.images[:, :1], cameras=ctx.cameras[:, :1],
                                             near=ctx.near[:, :1], far=ctx.far[:, :1]))
    bad = dataclasses.replace(ctx, images=ctx.images[..., :30], cameras=ctx.cameras.cropped(0, 0, 32, 30))
    with pytest.raises(PointWeaveError):
        cpu_model.encode(bad)


def test_presets_and_info():
    for name in ("paper", "cpu"):
        cfg = get_preset(name)
        assert (cfg.point_dim, cfg.rank, cfg.knn_k, cfg.stride) == (32, 8, 20, 4)
        text = describe_preset(name)
        for part in ("backbone", "point heads", "attention", "decoder"):
            assert part in text
    assert get_preset("paper").decoder.width == 96
    with torch.device("meta"):
        paper = PointWeave("paper")
    n_dec = paper.parameter_counts()["decoder"]
    assert 14.5e6 < n_dec < 16e6  # the paper's NAFNet decoder: 15.2 M
    with pytest.raises(PointWeaveError, match=", ".join(preset_names())):
        get_preset("huge")
    cfg = get_preset("cpu")
    with pytest.raises(dataclasses.FrozenInstanceError):  # a preset cannot be changed by whoever holds it
        cfg.knn_k = 5
    assert get_preset("cpu").knn_k == 20
    assert type(cfg).from_dict(cfg.to_dict()) == cfg


def test_paper_preset_forward_and_backward_at_64px():
    torch.manual_seed(0)
    model = PointWeave("paper")
    ctx, tgt = toy_views(height=64, width=64, seed=8)
    pts, out = model(ctx, tgt)
    loss = (out.image - 0.5).abs().mean() + 0.1 * pts.depths.log().mean()
    loss.backward()
    assert torch.isfinite(out.image).all()
    named = dict(model.named_parameters())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in named.values())
    # gradient reaches every part (layers behind zero-initialized outputs, e.g. NAFNet's β/γ, get
    # theirs from the second step on)
    for name in ("backbone.cnn.conv1.weight", "backbone.transformer.cross_layers.0.q.weight",
                 "backbone.depth_head.2.weight", "backbone.upsampler.head.2.weight", "backbone.point_head.0.weight",
                 "point_heads.base.weight", "point_heads.mats.weight", "attention.f_theta.weight",
                 "attention.u_theta.weight", "attention.bg_value", "decoder.phi_z.weight", "decoder.phi_w.weight",
                 "decoder.encoders.0.0.beta", "decoder.middle.0.gamma", "decoder.ending.weight"):
        assert float(named[name].grad.abs().sum()) > 0, name


def test_info_command_prints_the_parameter_counts(capsys):
    from pipelines.cli import main

    assert main(["info", "--preset", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "preset cpu" in out and "decoder" in out and "total" in out
    assert main(["info", "--preset", "nope"]) == 2


def test_default_chunk_is_the_fused_one_for_inference_and_changes_nothing(cpu_model):
    from pointweave.model import fused
    from pointweave.options import DEFAULT_CHUNK, FUSED_CPU_CHUNK

    with torch.no_grad():
        ctx, tgt = toy_views(height=32, width=32, targets=1, seed=3, target_size=(140, 150))
        pts = cpu_model.encode(ctx)
        expected = FUSED_CPU_CHUNK if fused.available() else DEFAULT_CHUNK["cpu"]
        assert cpu_model.default_chunk("cpu", 20, pts.positions) == expected
        assert cpu_model.default_chunk("cpu", fused.KMAX + 1) == DEFAULT_CHUNK["cpu"]  # the reference path
        default = cpu_model.render(pts, tgt)
        small = cpu_model.render(pts, tgt, chunk=DEFAULT_CHUNK["cpu"])
        for f in dataclasses.fields(default):
            assert torch.equal(getattr(default, f.name), getattr(small, f.name)), f.name
    weight = next(cpu_model.parameters())
    assert cpu_model.default_chunk("cpu", 20, weight) == DEFAULT_CHUNK["cpu"]  # autograd: the reference path
