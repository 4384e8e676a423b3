"""PSNR/SSIM against their definitions and skimage; LPIPS only as far as no real weights are needed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.metrics import structural_similarity

from pipelines.evaluation.metrics import LPIPSVGG, find_lpips_heads, image_metrics, load_lpips_vgg, psnr, ssim


def skimage_ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(structural_similarity(gt, pred, win_size=11, gaussian_weights=True, channel_axis=0,
                                       data_range=1.0))


def _structured(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([
        (xx // 4 + yy // 4) % 2,                      # checkerboard: hard edges
        np.clip(xx / (w - 1), 0, 1),                  # ramp
        (np.sin(xx / 2.0) * np.cos(yy / 3.0) + 1) / 2,  # smooth texture
    ]).astype(np.float64)
    return np.clip(img + 0.02 * rng.standard_normal(img.shape), 0, 1)


@pytest.mark.parametrize("case", ["random", "structured", "constant_vs_random", "black_vs_white", "identical",
                                  "min_size", "non_square"])
def test_ssim_matches_skimage(case):
    rng = np.random.default_rng(7)
    h, w = (11, 11) if case == "min_size" else (23, 57) if case == "non_square" else (40, 48)
    if case in ("random", "min_size", "non_square"):
        gt = rng.random((3, h, w))
        pred = np.clip(gt + 0.2 * rng.standard_normal(gt.shape), 0, 1)
    elif case == "structured":
        gt = _structured(h, w, rng)
        pred = np.clip(np.roll(gt, 1, axis=-1) * 0.9 + 0.05, 0, 1)
    elif case == "constant_vs_random":
        gt = np.full((3, h, w), 0.5)
        pred = rng.random((3, h, w))
    elif case == "black_vs_white":
        gt, pred = np.zeros((3, h, w)), np.ones((3, h, w))
    else:
        gt = rng.random((3, h, w))
        pred = gt.copy()
    ours = ssim(torch.from_numpy(pred), torch.from_numpy(gt)).item()
    assert ours == pytest.approx(skimage_ssim(pred, gt), abs=1e-4)
    if case == "identical":
        assert ours == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(11, 30), w=st.integers(11, 30),
       noise=st.sampled_from([0.0, 1e-3, 0.1, 1.0]), saturate=st.booleans())
def test_ssim_property_matches_skimage(seed, h, w, noise, saturate):
    rng = np.random.default_rng(seed)
    gt = rng.random((3, h, w)).astype(np.float32)
    if saturate:  # extremes: images made of 0s and 1s only
        gt = (gt > 0.5).astype(np.float32)
    pred = np.clip(gt + noise * rng.standard_normal(gt.shape), 0, 1).astype(np.float32)
    ours = ssim(torch.from_numpy(pred), torch.from_numpy(gt)).item()
    assert ours == pytest.approx(skimage_ssim(pred, gt), abs=1e-4)
    assert -1.0 - 1e-9 <= ours <= 1.0 + 1e-9


def test_ssim_is_batched_and_matches_per_image():
    rng = np.random.default_rng(1)
    gt = rng.random((2, 3, 3, 20, 24))
    pred = np.clip(gt + 0.1 * rng.standard_normal(gt.shape), 0, 1)
    batched = ssim(torch.from_numpy(pred), torch.from_numpy(gt))
    assert batched.shape == (2, 3)
    for b in range(2):
        for v in range(3):
            assert batched[b, v].item() == pytest.approx(skimage_ssim(pred[b, v], gt[b, v]), abs=1e-4)


def test_ssim_rejects_too_small_images():
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(torch.zeros(3, 10, 20), torch.zeros(3, 10, 20))


def test_psnr_definition_and_clipping():
    gt = torch.zeros(2, 3, 8, 8)
    pred = torch.full((2, 3, 8, 8), 0.1)
    pred[1] = 2.0  # clipped to 1 -> mse 1 -> 0 dB
    out = psnr(pred, gt)
    assert out[0].item() == pytest.approx(20.0, abs=1e-6)
    assert out[1].item() == pytest.approx(0.0, abs=1e-9)


def test_psnr_identical_is_inf_not_error():
    img = torch.rand(2, 3, 5, 5)
    out = psnr(img, img.clone())
    assert torch.isinf(out).all() and (out > 0).all()
    assert not torch.isnan(out).any()


def test_masked_psnr_ignores_invalid_pixels():
    gt = torch.zeros(1, 3, 8, 8)
    pred = torch.zeros(1, 3, 8, 8)
    pred[..., :, 4:] = 1.0  # right half totally wrong
    pred[..., :, :4] = 0.1
    mask = torch.zeros(1, 8, 8, dtype=torch.bool)
    mask[:, :, :4] = True
    assert psnr(pred, gt, mask).item() == pytest.approx(20.0, abs=1e-6)
    # all-valid mask equals the unmasked metric; an empty mask gives NaN, not a number
    full = torch.ones(1, 8, 8, dtype=torch.bool)
    assert psnr(pred, gt, full).item() == pytest.approx(psnr(pred, gt).item())
    assert torch.isnan(psnr(pred, gt, torch.zeros_like(full)))


def test_masked_ssim():
    rng = np.random.default_rng(3)
    gt = torch.from_numpy(rng.random((3, 32, 32)))
    pred = gt.clone()
    pred[:, :, 16:] = torch.from_numpy(rng.random((3, 32, 16)))
    mask = torch.zeros(32, 32, dtype=torch.bool)
    mask[:, :6] = True  # windows centred here never reach column 16
    assert ssim(pred, gt, mask).item() == pytest.approx(1.0, abs=1e-12)
    assert ssim(pred, gt).item() < 0.9
    assert ssim(pred, gt, torch.ones(32, 32, dtype=torch.bool)).item() == pytest.approx(ssim(pred, gt).item())
    # mask broadcasting: (1, H, W) behaves like (H, W)
    assert ssim(pred, gt, mask[None]).item() == pytest.approx(1.0, abs=1e-12)


def test_lpips_unavailable_without_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    assert load_lpips_vgg() is None
    assert load_lpips_vgg(vgg16_weights=tmp_path / "missing.pth") is None


def test_lpips_loads_torchvision_layout_and_behaves(tmp_path):
    """Random weights saved under torchvision's and lpips' key names load strictly.

    This checks the plumbing only (layer indices, key names, zero for identical images);
    the real number needs the ImageNet weights, which tests never have.
    """
    torch.manual_seed(0)
    ref = LPIPSVGG()
    tv_state = {f"features.{k}": torch.randn_like(v) * 0.05 for k, v in ref.features.state_dict().items()}
    tv_state["classifier.0.weight"] = torch.zeros(4, 4)  # torchvision files carry the classifier too
    expected_keys = {f"features.{i}.{p}" for i in (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
                     for p in ("weight", "bias")}
    assert set(k for k in tv_state if k.startswith("features.")) == expected_keys
    heads = {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1) for k, c in enumerate([64, 128, 256, 512, 512])}
    torch.save(tv_state, tmp_path / "vgg16.pth")
    torch.save(heads, tmp_path / "vgg.pth")
    model = load_lpips_vgg(tmp_path / "vgg16.pth", tmp_path / "vgg.pth")
    assert model is not None
    img = torch.rand(2, 3, 32, 32)
    same = model(img, img)
    other = model(img, torch.rand(2, 3, 32, 32))
    assert same.shape == (2,) and torch.allclose(same, torch.zeros(2), atol=1e-6)
    assert (other > 0).all() and all(math.isfinite(x) for x in other.tolist())


def test_lpips_real_heads_fit_the_model_when_installed():
    """lpips' own ``vgg.pth`` (if the package is installed, --no-deps) loads into our heads."""
    heads_path = find_lpips_heads()
    if heads_path is None:
        pytest.skip("lpips package not installed; its linear heads are not on disk")
    heads = torch.load(heads_path, map_location="cpu", weights_only=True)
    model = LPIPSVGG()
    trunk = {f"features.{k}": v for k, v in model.features.state_dict().items()}
    model.load_weights(trunk, heads)
    assert [tuple(h.shape) for h in model.heads] == [(1, c, 1, 1) for c in (64, 128, 256, 512, 512)]
    assert all((h >= 0).all() for h in model.heads)  # lpips clamps its linear weights non-negative


def test_image_metrics_reports_lpips_unavailable_without_model():
    gt = torch.rand(2, 3, 16, 16)
    pred = (gt + 0.05).clamp(0, 1)
    out = image_metrics(pred, gt)
    assert out["lpips"] is None
    assert torch.equal(out["psnr"], psnr(pred, gt)) and torch.equal(out["ssim"], ssim(pred, gt))
    model = LPIPSVGG()  # zero heads: a model that loads nothing scores 0, used here only for plumbing
    assert torch.equal(image_metrics(pred, gt, lpips_model=model)["lpips"], torch.zeros(2))
    assert image_metrics(pred, gt, mask=torch.ones(2, 16, 16, dtype=torch.bool), lpips_model=model)["lpips"] is None


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.0, 1e-6, 1e-2, 1.0, 10.0]))
def test_psnr_properties(seed, scale):
    gen = torch.Generator().manual_seed(seed)
    gt = torch.rand(2, 3, 6, 7, generator=gen)
    pred = gt + scale * torch.randn(2, 3, 6, 7, generator=gen)
    out = psnr(pred, gt)
    assert out.shape == (2,) and not torch.isnan(out).any()
    assert (out >= 0).all()  # clipped to [0, 1], the MSE is at most 1
    assert torch.equal(out, psnr(gt, pred))  # symmetric
    mse = ((pred.clamp(0, 1).double() - gt.double()) ** 2).mean((1, 2, 3))
    finite = mse > 0
    assert torch.allclose(out[finite], -10 * torch.log10(mse[finite]))
    assert torch.isinf(out[~finite]).all()


def test_sharpness_ratio_is_one_for_the_photo_and_falls_with_blur():
    from kornia.filters import gaussian_blur2d

    from pipelines.evaluation.metrics import sharpness_ratio

    g = torch.Generator().manual_seed(0)
    photo = torch.rand(2, 3, 48, 64, generator=g)
    assert torch.allclose(sharpness_ratio(photo, photo), torch.ones(2, dtype=torch.float64))
    ratios = [float(sharpness_ratio(gaussian_blur2d(photo, (9, 9), (s, s)), photo)[0]) for s in (0.5, 1.0, 2.0)]
    assert 1.0 > ratios[0] > ratios[1] > ratios[2] > 0
    noisy = (photo + 0.2 * torch.randn(photo.shape, generator=g)).clamp(0, 1)
    assert float(sharpness_ratio(noisy, photo)[0]) > 1.0
    flat = torch.full_like(photo, 0.5)
    assert float(sharpness_ratio(photo, flat)[0]) > 1e6  # a flat photo: guarded, finite
    assert torch.isfinite(sharpness_ratio(photo, flat)).all()
