"""Detail transfer (:mod:`pointweave.model.detail`): a working-resolution render lifted to the output size
with the photos' detail, where the photos see the point, agree on it and the depth is smooth."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from pointweave.cameras import Cameras
from pointweave.model.detail import DETAIL_LEVELS, DetailConfig, detail_setting, transfer_detail, upscale

PLANE_Z = 2.0


def _K(height: int, width: int, fov_deg: float = 50.0) -> torch.Tensor:
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _w2c(x: float) -> torch.Tensor:
    w2c = torch.eye(4)
    w2c[0, 3] = -x  # a camera at (x, 0, 0) looking down +z
    return w2c


def _texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A detailed colour pattern on the plane, ``(3, ...)`` in [0, 1]."""
    return torch.stack([0.5 + 0.4 * torch.sin(40 * x) * torch.cos(31 * y),
                        0.5 + 0.4 * torch.cos(27 * x + 11 * y),
                        0.5 + 0.3 * torch.sin(53 * y)]).clamp(0, 1)


def _photo(cam: Cameras) -> torch.Tensor:
    """``cam`` (no batch) looking at the plane z = PLANE_Z: ``(3, H, W)``."""
    origins, dirs = cam.rays()
    t = (PLANE_Z - origins[..., 2]) / dirs[..., 2]
    x = origins + t.unsqueeze(-1) * dirs
    return _texture(x[..., 0], x[..., 1])


def _setup(out_hw=(96, 128), work_hw=(24, 32), photo_hw=(96, 128), offsets=(-0.15, 0.15)):
    H, W = out_hw
    target = Cameras(_K(H, W)[None], _w2c(0.0)[None], H, W)
    truth = _photo(target[0])[None]
    work = target.resized(*work_hw)
    image_lo = F.interpolate(truth, size=work_hw, mode="bilinear", antialias=True, align_corners=False)
    _, dirs = work.rays()
    depth_lo = PLANE_Z / dirs[..., 2]  # distance along the unit ray
    hp, wp = photo_hw
    photo_cams = Cameras(torch.stack([_K(hp, wp)] * len(offsets))[None],
                         torch.stack([_w2c(x) for x in offsets])[None], hp, wp)
    photos = torch.stack([_photo(photo_cams[0, v]) for v in range(len(offsets))])[None]
    ctx_cams = photo_cams.resized(24, 32)
    ctx_depths = torch.full((1, len(offsets), 24, 32), PLANE_Z)
    return image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, truth


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10(((a.clamp(0, 1) - b) ** 2).mean()))


def test_off_is_the_bicubic_upscale_and_a_zero_gate():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    out, gate = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                                DetailConfig(mode="off"))
    assert torch.equal(out, upscale(image_lo, 96, 128))
    assert gate.shape == (1, 1, 96, 128) and not gate.any()


@pytest.mark.parametrize("cutoff", [1.0, 0.5, 0.0])
def test_true_geometry_brings_back_the_detail_the_working_size_lost(cutoff):
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, truth = _setup()
    out, gate = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                                DetailConfig(cutoff=cutoff))
    bicubic = upscale(image_lo, 96, 128)
    assert _psnr(out, truth) > _psnr(bicubic, truth) + 3.0
    assert float(gate[..., 8:-8, 24:-24].mean()) > 0.9  # both photos see the middle, and agree
    # sharper: the output's Laplacian energy is close to the truth's, the bicubic one's far below
    lap = torch.tensor([[0, 1, 0], [1, -4, 1], [0, 1, 0]], dtype=torch.float32).view(1, 1, 3, 3).repeat(3, 1, 1, 1)
    energy = lambda img: float(F.conv2d(img, lap, groups=3)[..., 8:-8, 24:-24].var())  # noqa: E731
    assert energy(out) > 0.6 * energy(truth) > energy(bicubic)


def test_points_no_photo_sees_keep_the_decoder_image():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    behind = photo_cams.w2c.clone()
    behind[..., 2, 2] = -1  # the photos now look away from the plane
    behind[..., 0, 0] = -1
    away = Cameras(photo_cams.K, behind, photo_cams.height, photo_cams.width)
    out, gate = transfer_detail(image_lo, depth_lo, target, photos, away, ctx_depths, ctx_cams.resized(24, 32))
    assert not gate.any()
    assert torch.allclose(out, upscale(image_lo, 96, 128))


def test_an_occluder_in_the_context_depth_turns_the_transfer_off_there():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    occluded = ctx_depths.clone()
    occluded[:, :, :, :] = 0.5 * PLANE_Z  # both views saw something in front of the plane everywhere
    out, gate = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, occluded, ctx_cams)
    assert not gate.any()
    assert torch.allclose(out, upscale(image_lo, 96, 128))


def test_photos_that_disagree_lower_the_gate():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    _, agree = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams)
    clash = photos.clone()
    clash[:, 1] = 1.0 - clash[:, 1]  # the second photo's colours inverted
    _, disagree = transfer_detail(image_lo, depth_lo, target, clash, photo_cams, ctx_depths, ctx_cams)
    middle = (..., slice(8, -8), slice(24, -24))
    assert float(disagree[middle].mean()) < 0.5 * float(agree[middle].mean())


def test_one_view_is_gated_by_single_view_gate():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup(offsets=(0.1,))
    _, gate = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                              DetailConfig(single_view_gate=0.3, decoder_agreement_scale=0.0))
    middle = gate[..., 8:-8, 24:-24]
    assert torch.allclose(middle, torch.full_like(middle, 0.3), atol=1e-5)


def test_photos_the_decoder_contradicts_lower_the_gate():
    """A wrong depth fetches colours whose coarse content the decoder's own image does not have."""
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    _, agree = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams)
    grey = torch.full_like(image_lo, 0.5)
    grey[:, 0] = 0.05  # a decoder image far from what the photos hold
    _, contradicted = transfer_detail(grey, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams)
    _, unchecked = transfer_detail(grey, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                                   DetailConfig(decoder_agreement_scale=0.0))
    middle = (..., slice(8, -8), slice(24, -24))
    assert float(contradicted[middle].mean()) < 0.6 * float(agree[middle].mean())
    assert float(unchecked[middle].mean()) > float(contradicted[middle].mean())


def test_a_depth_edge_stops_the_transfer_along_it():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    stepped = depth_lo.clone()
    stepped[..., 16:] *= 3.0  # a jump in depth between working columns 15 and 16
    _, gate = transfer_detail(image_lo, stepped, target, photos, photo_cams, ctx_depths, ctx_cams)
    edge_columns = gate[0, 0, 20:-20, 60:68]  # output columns 60-67 straddle working columns 15-16
    assert float(edge_columns.max()) < 0.5


@settings(max_examples=25, deadline=None)
@given(scale=st.floats(1e-6, 1e6), offset=st.floats(-0.5, 0.5), log_depth_noise=st.floats(0.0, 3.0),
       seed=st.integers(0, 2**16))
def test_any_depth_gives_a_finite_image_and_a_gate_in_0_1(scale, offset, log_depth_noise, seed):
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup(
        out_hw=(48, 64), work_hw=(12, 16), photo_hw=(24, 32), offsets=(offset, -offset))
    gen = torch.Generator().manual_seed(seed)
    depth = depth_lo * scale * torch.exp(log_depth_noise * torch.randn(depth_lo.shape, generator=gen))
    out, gate = transfer_detail(image_lo, depth, target, photos, photo_cams, ctx_depths * scale,
                                ctx_cams.resized(24, 32))
    assert out.shape == (1, 3, 48, 64) and torch.isfinite(out).all()
    assert ((gate >= 0) & (gate <= 1)).all()
    assert float((out - upscale(image_lo, 48, 64)).abs().max()) <= 2.0  # detail is a bounded correction


def test_levels_and_bad_configs():
    assert detail_setting("off").mode == "off" and detail_setting("transfer") == DETAIL_LEVELS["transfer"]
    with pytest.raises(ValueError, match="unknown detail level"):
        detail_setting("sharp")
    for bad in (dict(mode="x"), dict(cutoff=1.5), dict(occlusion_tolerance=0.0), dict(single_view_gate=2.0)):
        with pytest.raises(ValueError):
            DetailConfig(**bad)


def test_the_transfer_builds_no_autograd_graph():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup()
    image_lo = image_lo.clone().requires_grad_(True)
    out, gate = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams)
    assert not out.requires_grad and not gate.requires_grad

def test_bicubic_sampling_keeps_more_of_the_photos_detail_than_bilinear_and_stays_in_range():
    # photos offset by a fraction of a pixel from the output grid: bilinear averages neighbouring texels
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, truth = _setup(offsets=(-0.013, 0.021))
    scores, outs = {}, {}
    for sampling in ("bilinear", "bicubic"):
        out, _ = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                                 DetailConfig(cutoff=0.0, sampling=sampling))
        inner = out[..., 16:-16, 16:-16]
        outs[sampling] = out
        scores[sampling] = _psnr(inner, truth[..., 16:-16, 16:-16])
    assert scores["bicubic"] > scores["bilinear"] + 0.3
    assert float(outs["bicubic"].min()) >= -0.05 and float(outs["bicubic"].max()) <= 1.05
    assert DetailConfig().sampling == "bicubic"
    with pytest.raises(ValueError, match="sampling"):
        DetailConfig(sampling="nearest")
