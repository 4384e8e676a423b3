"""The training loss: SSIM fallback without VGG weights, VGG16 state dicts load, finite gradients."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import pipelines.training.losses as losses
from pipelines.evaluation.metrics import VGG16_HUB_NAME, _vgg16_features
from pipelines.training.losses import LossConfig, NVSLoss, PerceptualLoss, inverse_depth_l1
from pointweave.errors import CheckpointError


@pytest.fixture(autouse=True)
def empty_hub(tmp_path, monkeypatch):
    """No real weights: an empty torch hub cache and no lpips package."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setattr(losses, "find_lpips_heads", lambda path=None: None if path is None else path)
    losses._LOGGED.clear()


def synthetic_vgg16_state(seed: int = 0) -> dict:
    """A state dict with torchvision's vgg16 keys (features + classifier), small random values."""
    torch.manual_seed(seed)
    state = {f"features.{k}": v.normal_(0, 0.05) for k, v in _vgg16_features().state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(8, 8)  # torchvision's file has these too; they are ignored
    return state


def fake_batch(B=2, T=1, H=32, W=32, requires_grad=True):
    torch.manual_seed(1)
    gt = torch.rand(B, T, 3, H, W)
    pred = torch.rand(B, T, 3, H, W, requires_grad=requires_grad)
    gt_depth = torch.rand(B, T, H, W) + 0.5
    gt_depth[..., :4, :] = 0  # unknown depth (a backdrop)
    pred_depth = (torch.rand(B, T, H, W) + 0.5).requires_grad_(requires_grad)
    return SimpleNamespace(image=pred, depth=pred_depth), SimpleNamespace(target_images=gt, target_depth=gt_depth,
                                                                          context_depth=None)


def test_falls_back_to_ssim_without_weights_and_says_so_once(caplog):
    with caplog.at_level(logging.WARNING, logger="pipelines.training.losses"):
        a, b = PerceptualLoss(), PerceptualLoss()
    assert a.kind == b.kind == "ssim" and a.vgg is None
    assert sum("using an SSIM loss" in r.message for r in caplog.records) == 1
    x = torch.rand(2, 3, 24, 24)
    assert float(a(x, x)) == pytest.approx(0.0, abs=1e-6)
    assert float(a(x, torch.rand(2, 3, 24, 24))) > 0.1


def test_synthetic_vgg16_state_dict_loads_from_a_path(tmp_path):
    state = synthetic_vgg16_state()
    path = tmp_path / "my_vgg.pth"
    torch.save(state, path)
    loss = PerceptualLoss(vgg16_weights=path)
    assert loss.kind == "vgg_uniform"
    torch.testing.assert_close(loss.vgg.features[28].weight, state["features.28.weight"])
    x = torch.rand(2, 3, 32, 32)
    assert float(loss(x, x)) == pytest.approx(0.0, abs=1e-6)
    assert float(loss(x, torch.rand(2, 3, 32, 32))) > 0


def test_vgg16_found_in_the_hub_cache_and_lpips_heads_used(tmp_path, monkeypatch):
    hub = tmp_path / "torch_home" / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    torch.save(synthetic_vgg16_state(), hub / VGG16_HUB_NAME)
    assert PerceptualLoss().kind == "vgg_uniform"
    heads = {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1) for k, c in enumerate([64, 128, 256, 512, 512])}
    torch.save(heads, tmp_path / "vgg.pth")
    loss = PerceptualLoss(lpips_heads=tmp_path / "vgg.pth")
    assert loss.kind == "lpips_vgg"
    torch.testing.assert_close(loss.vgg.heads[4].data, heads["lin4.model.1.weight"])


def test_wrong_state_dict_is_refused_with_a_clear_error(tmp_path):
    torch.save({"features.0.weight": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match="not torchvision's VGG16"):
        PerceptualLoss(vgg16_weights=tmp_path / "bad.pth")


@pytest.mark.parametrize("with_vgg", [False, True])
def test_total_loss_has_finite_gradients(tmp_path, with_vgg):
    cfg = LossConfig(depth_weight=0.1)
    if with_vgg:
        torch.save(synthetic_vgg16_state(), tmp_path / "vgg.pth")
        cfg.vgg16_weights = str(tmp_path / "vgg.pth")
    loss_fn = NVSLoss(cfg)
    out, batch = fake_batch()
    loss, parts = loss_fn(out, batch)
    loss.backward()
    assert torch.isfinite(loss) and set(parts) >= {"l1", "inv_depth_l1"}
    assert any(k.startswith("perceptual_") for k in parts)
    assert torch.isfinite(out.image.grad).all() and out.image.grad.abs().sum() > 0
    assert torch.isfinite(out.depth.grad).all()
    assert torch.all(out.depth.grad[..., :4, :] == 0)  # no supervision where GT depth is unknown
    expected = parts["l1"] + 0.05 * next(v for k, v in parts.items() if k.startswith("perceptual_")) \
        + 0.1 * parts["inv_depth_l1"]
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("as_pair", [False, True])
def test_context_depth_supervision_uses_the_point_set(as_pair):
    out, batch = fake_batch()
    ctx_pred = (torch.rand(2, 2, 32, 32) + 0.5).requires_grad_(True)
    points = SimpleNamespace(depths=ctx_pred)  # a PointSet's per-view depth maps
    if as_pair:  # what the model's forward returns: (PointSet, RenderOutput)
        out = (points, out)
    else:
        out.points = points
    batch.context_depth = torch.rand(2, 2, 32, 32) + 0.5
    loss, parts = NVSLoss(LossConfig(perceptual_weight=0.0, context_depth_weight=0.5))(out, batch)
    loss.backward()
    assert "context_inv_depth_l1" in parts and ctx_pred.grad.abs().sum() > 0


@settings(max_examples=30, deadline=None)
@given(depth=st.floats(0.01, 1e3), factor=st.floats(0.1, 10.0))
def test_inverse_depth_l1_values(depth, factor):
    gt = torch.full((4, 4), depth, dtype=torch.float64)
    gt[0] = 0  # unknown: ignored
    pred = torch.full((4, 4), depth * factor, dtype=torch.float64)
    pred[0] = 1e-9  # would dominate if it were counted
    value = float(inverse_depth_l1(pred, gt))
    assert value == pytest.approx(abs(1 / (depth * factor) - 1 / depth), rel=1e-9, abs=1e-12)
    assert float(inverse_depth_l1(gt.clamp(min=1e-3), gt)) == pytest.approx(0.0, abs=1e-12)
    assert float(inverse_depth_l1(pred, torch.zeros_like(gt))) == 0.0
