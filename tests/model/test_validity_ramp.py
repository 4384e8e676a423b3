"""The soft retrieval validity (``DecoderConfig.validity_ramp``) and the Sobel-gradient loss (issue #17)."""

from __future__ import annotations

import dataclasses

import kornia
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.training.losses import LossConfig, NVSLoss, gradient_l1
from pointweave.cameras import Cameras
from pointweave.config import ModelConfig
from pointweave.model import PointWeave, fused
from pointweave.model.retrieval import retrieve_context
from pointweave.model.synthetic import toy_views
from pointweave.presets import get_preset

H, W = 24, 40


def _camera_batch() -> Cameras:
    K = torch.tensor([[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]])
    return Cameras(K=K.expand(1, 1, 3, 3).clone(), w2c=torch.eye(4).expand(1, 1, 4, 4).clone(), height=H, width=W)


def _points_at(u: torch.Tensor, v: torch.Tensor, z: float) -> torch.Tensor:
    """World points (identity camera) that project to pixels (u, v) at depth z: ``(1, n, 3)``."""
    x = (u - W / 2) / 30.0 * z
    y = (v - H / 2) / 30.0 * z
    return torch.stack([x, y, torch.full_like(u, z)], dim=-1)[None]


@settings(max_examples=40, deadline=None)
@given(ramp=st.floats(1e-6, 0.5), z=st.floats(1e-3, 1e4), seed=st.integers(0, 2**16))
def test_ramp_is_the_hard_mask_times_the_distance_to_the_border(ramp, z, seed):
    """valid = clamp(edge / (ramp·min(H, W)), 0, 1) inside, 0 outside; colour and occlusion scale with it."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(200, generator=g) * (W + 20) - 10  # some outside the image
    v = torch.rand(200, generator=g) * (H + 20) - 10
    x = _points_at(u, v, z)
    images = torch.rand(1, 1, 3, H, W, generator=g)
    log_depths = torch.randn(1, 1, 1, H, W, generator=g)
    cams = _camera_batch()
    hard = retrieve_context(x, images, cams, log_depths, [0])
    soft = retrieve_context(x, images, cams, log_depths, [0], ramp=ramp)
    assert torch.isfinite(soft).all()
    valid = soft[0, :, 3]
    inside = hard[0, :, 3] > 0
    assert valid[~inside].eq(0).all() and valid.ge(0).all() and valid.le(1).all()
    edge = torch.minimum(torch.minimum(u, W - u), torch.minimum(v, H - v))
    expected = (edge / (ramp * min(H, W))).clamp(0, 1) * inside
    # float32 projection moves a pixel by ~1e-5 px; a narrow ramp turns that into 1/(ramp·min(H, W)) times more
    slope = 1.0 / (ramp * min(H, W))
    assert torch.allclose(valid, expected, atol=2e-5 * (1.0 + slope))
    for ch in (0, 1, 2, 4):
        assert torch.allclose(soft[0, :, ch], hard[0, :, ch] * valid, atol=1e-5)


def test_zero_ramp_is_exactly_the_hard_mask_and_deep_inside_is_untouched():
    u = torch.tensor([0.5, 5.0, 20.0, 39.5])
    v = torch.tensor([12.0, 12.0, 12.0, 12.0])
    x = _points_at(u, v, 2.0)
    images = torch.rand(1, 1, 3, H, W)
    log_depths = torch.zeros(1, 1, 1, H, W)
    hard = retrieve_context(x, images, _camera_batch(), log_depths, [0])
    assert torch.equal(retrieve_context(x, images, _camera_batch(), log_depths, [0], ramp=0.0), hard)
    soft = retrieve_context(x, images, _camera_batch(), log_depths, [0], ramp=0.1)  # 2.4 px ramp
    assert torch.equal(soft[0, 2], hard[0, 2])  # 20 px from every border
    assert 0 < soft[0, 0, 3] < soft[0, 1, 3] == 1.0


def test_a_ramp_model_renders_the_same_through_the_fused_kernel_and_the_reference(monkeypatch):
    if not fused.available():
        pytest.skip("no C compiler: only the reference path exists")
    cfg = get_preset("cpu")
    cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, validity_ramp=0.1))
    torch.manual_seed(0)
    model = PointWeave(cfg).eval()
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=0)
    with torch.no_grad():
        pts = model.encode(ctx)
        fast = model.render(pts, tgt[:, 0]).image
        monkeypatch.setattr(fused, "_lib", lambda: None)
        ref = model.render(pts, tgt[:, 0]).image
        hard = PointWeave(get_preset("cpu")).eval()
        hard.load_state_dict(model.state_dict())
        plain = hard.render(hard.encode(ctx), tgt[:, 0]).image
    assert torch.allclose(fast, ref, atol=1e-4)
    assert not torch.allclose(ref, plain, atol=1e-4)  # the ramp does change the render


def test_old_configs_without_the_field_load_with_the_hard_mask():
    data = ModelConfig().to_dict()
    del data["decoder"]["validity_ramp"]
    assert ModelConfig.from_dict(data).decoder.validity_ramp == 0.0
    cfg = dataclasses.replace(ModelConfig(), decoder=dataclasses.replace(ModelConfig().decoder, validity_ramp=0.04))
    assert ModelConfig.from_dict(cfg.to_dict()).decoder.validity_ramp == 0.04


def test_gradient_loss_ignores_a_brightness_offset_and_punishes_blur():
    torch.manual_seed(0)
    photo = torch.rand(2, 3, 32, 32)
    blurred = kornia.filters.gaussian_blur2d(photo, (7, 7), (2.0, 2.0))
    assert gradient_l1(photo, photo) == 0
    assert gradient_l1(photo + 0.1, photo) < 1e-6  # a constant shift has no gradient
    assert gradient_l1(blurred, photo) > 0.05


def test_the_gradient_term_enters_the_loss_only_when_weighted():
    from types import SimpleNamespace

    torch.manual_seed(0)
    gt = torch.rand(1, 1, 3, 16, 16)
    pred = kornia.filters.box_blur(gt.flatten(0, 1), (5, 5)).reshape(gt.shape)
    out, batch = SimpleNamespace(image=pred, depth=None), SimpleNamespace(target_images=gt)
    base, parts = NVSLoss(LossConfig(perceptual_weight=0.0))(out, batch)
    with_grad, parts_grad = NVSLoss(LossConfig(perceptual_weight=0.0, gradient_weight=2.0))(out, batch)
    assert "gradient_l1" not in parts and parts_grad["gradient_l1"] > 0
    assert torch.isclose(with_grad, base + 2.0 * parts_grad["gradient_l1"], rtol=1e-5)


def _ramp_checkpoint(path, ramp: float):
    from pointweave.checkpoint import save_checkpoint

    cfg = get_preset("cpu")
    cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, validity_ramp=ramp))
    save_checkpoint(path, PointWeave(cfg).state_dict(), "cpu", cfg.to_dict())
    return path


def test_train_takes_the_ramp_from_the_flag_else_from_the_checkpoint_it_starts_from(tmp_path):
    from types import SimpleNamespace

    from pipelines.cli.train import _with_validity_ramp
    from pointweave.errors import PointWeaveError

    preset = get_preset("cpu")
    init = _ramp_checkpoint(tmp_path / "init.pt", 0.04)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _ramp_checkpoint(run_dir / "last.pt", 0.02)

    def ramp(flag, resume=False, init_checkpoint=None):
        args = SimpleNamespace(validity_ramp=flag, resume=resume)
        cfg = SimpleNamespace(out_dir=str(run_dir), init_checkpoint=init_checkpoint, preset="cpu")
        return _with_validity_ramp(preset, args, cfg).decoder.validity_ramp

    assert ramp(None) == 0.0 and ramp(0.03) == 0.03  # from scratch: the preset's, or the flag
    assert ramp(None, init_checkpoint=str(init)) == 0.04  # fine-tuning a ramp model keeps its ramp
    assert ramp(0.0, init_checkpoint=str(init)) == 0.0  # unless told otherwise
    assert ramp(None, resume=True) == 0.02 and ramp(0.02, resume=True) == 0.02
    with pytest.raises(PointWeaveError, match="resume it with that value"):
        ramp(0.05, resume=True)
