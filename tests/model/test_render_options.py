"""RenderOptions (issue 15): how to render is an argument, checked on construction; the config is what the model is."""

from __future__ import annotations

import dataclasses
import glob
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pointweave.checkpoint import save_checkpoint
from pointweave.config import LEGACY_OPTION_KEYS, ModelConfig, config_from_dict
from pointweave.errors import CheckpointError, PointWeaveError
from pointweave.model import PointWeave
from pointweave.model.budget import budget_setting
from pointweave.model.synthetic import toy_views
from pointweave.options import DEFAULT_CHUNK, PointBudget, RenderOptions
from pointweave.presets import POINT_BUDGETS, default_options, get_preset
from pointweave.pretrained import load_model, shipped_weights_path

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scene():
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    ctx, tgt = toy_views(height=32, width=32, targets=2, seed=4)
    return model, ctx, tgt


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kw, field", [
    ({"K": 0}, "K"), ({"K": -3}, "K"), ({"K": 2.5}, "K"), ({"K": True}, "K"),
    ({"chunk": 15}, "chunk"), ({"chunk": 0}, "chunk"), ({"chunk": 100.0}, "chunk"),
    ({"k_min": -1}, "k_min"), ({"k_min": 1.5}, "k_min"),
    ({"k_radius": 0.0}, "k_radius"), ({"k_radius": -1.0}, "k_radius"),
    ({"knn_backend": "faiss"}, "knn backend"), ({"point_budget": "stride8"}, "point_budget"),
])
def test_bad_options_raise_one_line_naming_the_option(kw, field):
    with pytest.raises(PointWeaveError) as err:
        RenderOptions(**kw)
    message = str(err.value)
    assert field in message and "\n" not in message and repr(next(iter(kw.values()))) in message


@given(K=st.integers(-10**6, 10**6), chunk=st.integers(-10**6, 10**6), k_min=st.integers(-10**3, 10**3))
def test_the_ranges_are_exactly_k_at_least_1_chunk_at_least_16_k_min_at_least_0(K, chunk, k_min):
    for kw, ok in (({"K": K}, K >= 1), ({"chunk": chunk}, chunk >= 16), ({"k_min": k_min}, k_min >= 0)):
        if ok:
            RenderOptions(**kw)
        else:
            with pytest.raises(PointWeaveError):
                RenderOptions(**kw)


def test_options_and_configs_are_frozen():
    options = RenderOptions(K=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.K = 5
    cfg = get_preset("cpu")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.knn_k = 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.backbone.feature_channels = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        POINT_BUDGETS["cpu"].grid_step = 1
    assert dataclasses.replace(cfg, knn_k=10).knn_k == 10 and cfg.knn_k == 20


def test_the_plan_resolves_the_models_defaults():
    plan = RenderOptions().plan(20, "cpu")
    assert (plan.K, plan.trained_k, plan.chunk, plan.k_min) == (20, 20, DEFAULT_CHUNK["cpu"], None) and plan.retrieval
    assert RenderOptions().plan(20, torch.device("cuda", 0)).chunk == DEFAULT_CHUNK["cuda"]
    assert RenderOptions(K=7, chunk=64).plan(20, "cpu").K == 7
    for k_min, adaptive in ((0, None), (1, 1), (6, 6), (7, None), (30, None)):  # 0 and k_min >= K: a fixed K
        assert RenderOptions(K=7, k_min=k_min).plan(20, "cpu").k_min == adaptive
    assert RenderOptions(point_budget=dataclasses.asdict(budget_setting("stride8"))).point_budget == \
        budget_setting("stride8")  # from JSON


# ----------------------------------------------------------------------------- rendering never changes the config
def test_rendering_with_any_options_leaves_the_config_as_it_was(scene):
    model, ctx, tgt = scene
    before = model.cfg.to_dict()
    unusual = RenderOptions(K=5, k_min=2, k_radius=1.1, chunk=100, knn_backend="torch", retrieval=False,
                            point_budget=PointBudget(mode="merge+confidence", min_confidence=0.2))
    with torch.no_grad():
        points = model.encode(ctx, unusual)
        model.render(points, tgt, unusual, timings={})
        model.render(points, tgt, K=3, chunk=17, k_min=0, retrieval=True)
        model(ctx, tgt, unusual)
    assert model.cfg.to_dict() == before and model.cfg == get_preset("cpu")
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.cfg.knn_k = 5


def test_default_options_spelled_out_render_exactly_like_none(scene):
    model, ctx, tgt = scene
    with torch.no_grad():
        implicit = model.render(model.encode(ctx), tgt)
        options = default_options(model.cfg)
        explicit = model.render(model.encode(ctx, options), tgt, options)
    for f in dataclasses.fields(implicit):
        assert torch.equal(getattr(implicit, f.name), getattr(explicit, f.name)), f.name
    assert options.point_budget == POINT_BUDGETS["cpu"] and options.K == model.cfg.knn_k


def test_keywords_are_shorthand_for_the_options_fields(scene):
    model, ctx, tgt = scene
    with torch.no_grad():
        points = model.encode(ctx)
        by_keyword = model.render(points, tgt, K=6, chunk=300, k_min=3, retrieval=False)
        by_options = model.render(points, tgt, RenderOptions(K=6, chunk=300, k_min=3, retrieval=False))
        overridden = model.render(points, tgt, RenderOptions(K=9, retrieval=False), K=6, chunk=300, k_min=3)
    for f in dataclasses.fields(by_keyword):
        assert torch.equal(getattr(by_keyword, f.name), getattr(by_options, f.name)), f.name
        assert torch.equal(getattr(by_keyword, f.name), getattr(overridden, f.name)), f.name


# ----------------------------------------------------------------------------- old checkpoints
def _old_style_config(**options) -> dict:
    """A model config as checkpoints before issue 15 stored it: render options mixed in."""
    return {**get_preset("cpu").to_dict(), "knn_k_min": None, "render_chunk": 2048, "render_chunk_gpu": 65536,
            **options}


def test_old_config_keys_become_render_options(tmp_path):
    old = _old_style_config(knn_k_min=4, point_budget=dataclasses.asdict(budget_setting("stride8")))
    assert set(LEGACY_OPTION_KEYS) <= set(old)
    cfg, options = config_from_dict(old)
    assert cfg == get_preset("cpu")
    assert options == RenderOptions(k_min=4, point_budget=budget_setting("stride8"))
    assert config_from_dict(_old_style_config(render_chunk=512))[1].chunk == 512  # a chunk that was not the default
    assert config_from_dict(get_preset("cpu").to_dict()) == (get_preset("cpu"), RenderOptions())  # today's configs
    assert ModelConfig.from_dict(old) == cfg
    # through load_model: the options come back in ModelInfo, the model's config is the architecture only
    net = PointWeave("cpu")
    path = save_checkpoint(tmp_path / "old.pt", net.state_dict(), "cpu", old)
    model, info = load_model(checkpoint=path)
    assert model.cfg == get_preset("cpu") and info.options.k_min == 4
    assert info.options.point_budget == budget_setting("stride8")
    _, overridden = load_model(checkpoint=path, point_budget="merge", k_min=0)
    assert overridden.options.point_budget == budget_setting("merge") and overridden.options.k_min == 0


def test_a_config_from_another_version_is_refused_in_one_line(tmp_path):
    path = save_checkpoint(tmp_path / "odd.pt", PointWeave("cpu").state_dict(), "cpu",
                           {**get_preset("cpu").to_dict(), "warp_factor": 9})
    with pytest.raises(CheckpointError, match="model_config does not fit"):
        load_model(checkpoint=path)
    bad_budget = _old_style_config(point_budget={"mode": "sometimes"})
    path = save_checkpoint(tmp_path / "bad.pt", PointWeave("cpu").state_dict(), "cpu", bad_budget)
    with pytest.raises(CheckpointError, match="point budget mode"):
        load_model(checkpoint=path)


@pytest.mark.parametrize("path", [str(shipped_weights_path("cpu"))] + sorted(glob.glob(str(ROOT / "runs/*/last.pt"))))
def test_the_checkpoints_on_disk_still_load(path):
    if not Path(path).is_file():
        pytest.skip(f"{path} is not here")
    model, info = load_model(checkpoint=path)
    assert info.trained and model.cfg.name == info.preset
    assert model.budget_for(info.options) == POINT_BUDGETS[info.preset]  # what these were trained and shipped with


def test_decoder_precision_is_validated_and_reaches_the_plan():
    from pointweave.errors import PointWeaveError
    from pointweave.options import RenderOptions

    assert RenderOptions().plan(20, "cpu").decoder_precision == "float32"
    assert RenderOptions(decoder_precision="bfloat16").plan(20, "cpu").decoder_precision == "bfloat16"
    with pytest.raises(PointWeaveError, match="decoder precision"):
        RenderOptions(decoder_precision="float16")


def _toy_points(trained_looking_decoder: bool = False):
    """A seeded cpu model (optionally with non-zero residual scalers β, γ, which start at zero and would hide
    the decoder blocks), its points of a 32² toy scene and the target cameras."""
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    if trained_looking_decoder:
        with torch.no_grad():
            for blk in model.decoder.modules():
                if hasattr(blk, "beta"):
                    blk.beta.normal_(0, 0.3)
                    blk.gamma.normal_(0, 0.3)
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=0)
    with torch.inference_mode():
        return model, model.encode(ctx), tgt


def test_bfloat16_decoder_stays_close_to_float32_and_returns_float32():
    model, pts, tgt = _toy_points(trained_looking_decoder=True)
    with torch.inference_mode():
        full = model.render(pts, tgt).image
        half = model.render(pts, tgt, RenderOptions(decoder_precision="bfloat16")).image
    assert half.dtype == torch.float32 and half.shape == full.shape
    assert torch.isfinite(half).all()
    err = (half - full).abs()
    scale = full.abs().max().item()
    assert err.max().item() > 0  # it did run in bfloat16
    assert err.max().item() < 0.05 * max(scale, 1e-3)  # bfloat16 keeps ~3 significant digits per product


def test_decoder_border_changes_the_frame_edge_most_and_is_validated():
    model, pts, tgt = _toy_points()
    with torch.inference_mode():
        plain = model.render(pts, tgt, RenderOptions(decoder_border=0)).image
        padded = model.render(pts, tgt, RenderOptions(decoder_border=4)).image
    assert padded.shape == plain.shape and torch.isfinite(padded).all()
    diff = (padded - plain).abs().mean(2)[0, 0]  # (H, W)
    edge = torch.zeros_like(diff, dtype=torch.bool)
    edge[:1], edge[-1:], edge[:, :1], edge[:, -1:] = True, True, True, True
    assert diff[edge].mean() > 3 * diff[~edge].mean()  # the zero padding's fringe is what moves
    assert RenderOptions().plan(20, "cpu").decoder_border == 4
    for bad in (-1, 65, 2.5, True):
        with pytest.raises(PointWeaveError, match="decoder_border"):
            RenderOptions(decoder_border=bad)
