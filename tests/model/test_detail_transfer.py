"""Detail transfer (:mod:`pointweave.model.detail`): a working-resolution render lifted to the output size
with the photos' detail, where the photos see the point, agree on it and the depth is smooth."""

from __future__ import annotations

import dataclasses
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
    _, gate = transfer_detail(image_lo, stepped, target, photos, photo_cams, ctx_depths, ctx_cams,
                              DetailConfig(edges="off"))
    edge_columns = gate[0, 0, 20:-20, 60:68]  # output columns 60-67 straddle working columns 15-16
    assert float(edge_columns.max()) < 0.5


def _two_planes(cam: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """``cam`` (no batch) looking at a half plane z = 2 (x < 0) before a plane z = 4: ``(3, H, W)`` colour
    and ``(H, W)`` depth (z)."""
    origins, dirs = cam.rays()
    t_near = (PLANE_Z - origins[..., 2]) / dirs[..., 2]
    hit_near = (origins[..., 0] + t_near * dirs[..., 0]) < 0
    t = torch.where(hit_near, t_near, (2 * PLANE_Z - origins[..., 2]) / dirs[..., 2])
    x = origins + t.unsqueeze(-1) * dirs
    colour = torch.where(hit_near, _texture(x[..., 0], x[..., 1]), 1.0 - _texture(1.7 * x[..., 1], x[..., 0]))
    return colour, x[..., 2]


def test_at_a_depth_edge_the_surface_the_photos_agree_on_is_drawn():
    H, W = 96, 128
    target = Cameras(_K(H, W)[None], _w2c(0.0)[None], H, W)
    truth = _two_planes(target[0])[0][None]
    work = target.resized(24, 32)
    image_lo = F.interpolate(truth, size=(24, 32), mode="bilinear", antialias=True, align_corners=False)
    _, dirs = work.rays()
    depth_lo = _two_planes(work[0])[1][None] / dirs[..., 2]  # distance along the unit ray
    offsets = (-0.2, -0.1, 0.1, 0.2)
    photo_cams = Cameras(torch.stack([_K(H, W)] * 4)[None], torch.stack([_w2c(x) for x in offsets])[None], H, W)
    photos = torch.stack([_two_planes(photo_cams[0, v])[0] for v in range(4)])[None]
    ctx_cams = photo_cams.resized(48, 64)
    ctx_depths = torch.stack([_two_planes(ctx_cams[0, v])[1] for v in range(4)])[None]
    runs = {edges: transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                                   DetailConfig(edges=edges, decoder_agreement_scale=0.0))
            for edges in ("off", "surfaces")}
    band = (..., slice(8, -8), slice(52, 76))  # the columns around the edge (output column 64)
    assert float(runs["surfaces"][1][band].mean()) > float(runs["off"][1][band].mean()) + 0.2
    assert _psnr(runs["surfaces"][0][band], truth[band]) > _psnr(runs["off"][0][band], truth[band]) + 1.0
    smooth = (..., slice(8, -8), slice(8, 40))  # away from the edge both are the same
    assert torch.allclose(runs["surfaces"][0][smooth], runs["off"][0][smooth], atol=1e-5)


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


@pytest.mark.parametrize("shift", [1, 2, 3])
def test_a_lanczos_enlarged_copy_of_a_photo_keeps_more_detail_than_sampling_it_at_its_size(shift):
    import cv2
    import numpy as np

    from pointweave.model.detail import _sample
    from pointweave.views import fit_image

    # a camera-like photo: detail at every scale, box-filtered by its pixels (4x4 of a finer image); the
    # truth a quarter, half or three quarters of a pixel over is the finer image moved by whole pixels
    rng = np.random.default_rng(shift)
    fine = cv2.GaussianBlur(rng.random((256, 320, 3)).astype(np.float32), (0, 0), 3.0)
    fine = (fine - fine.min()) / (fine.max() - fine.min())
    photo = cv2.resize(fine, (80, 64), interpolation=cv2.INTER_AREA)
    truth = cv2.resize(np.roll(fine, (-shift, -shift), axis=(0, 1)), (80, 64), interpolation=cv2.INTER_AREA)
    K = np.array([[80.0, 0, 40], [0, 80, 32], [0, 0, 1]])
    copy, K_copy = fit_image(photo, K, 96, 120, enlarge="lanczos")
    assert np.allclose(K_copy[:2], K[:2] * 1.5)
    u = torch.arange(80, dtype=torch.float32).view(1, 1, 80).expand(1, 64, 80) + 0.5 + shift / 4
    v = torch.arange(64, dtype=torch.float32).view(1, 64, 1).expand(1, 64, 80) + 0.5 + shift / 4

    def sampled(image: np.ndarray, scale: float) -> np.ndarray:
        maps = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
        return _sample(maps, u * scale, v * scale, *image.shape[:2], "bicubic")[0].permute(1, 2, 0).numpy()

    def detail(image: np.ndarray) -> float:  # the energy of the finest detail (Laplacian)
        return float(cv2.Laplacian(image, cv2.CV_32F)[8:-8, 8:-8].var())

    from_copy, from_photo = sampled(copy, 1.5), sampled(photo, 1.0)
    assert abs(detail(from_copy) / detail(truth) - 1) < 0.5 * abs(detail(from_photo) / detail(truth) - 1)
    assert np.mean((from_copy - truth) ** 2) < np.mean((from_photo - truth) ** 2)
    # bilinear enlargement (the network's inputs) keeps less of it than Lanczos
    blurred = fit_image(photo, K, 96, 120)[0]
    assert np.abs(np.diff(copy, axis=1)).mean() > np.abs(np.diff(blurred, axis=1)).mean()
    with pytest.raises(ValueError, match="photo_scale"):
        DetailConfig(photo_scale=0.5)


def test_a_slightly_wrong_depth_is_searched_back_to_where_the_photos_agree():
    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, truth = _setup(offsets=(-0.3, 0.3))
    wrong = depth_lo * math.exp(0.06)  # 6 % too far: the two photos' detail lands pixels apart
    runs = {search: transfer_detail(image_lo, wrong, target, photos, photo_cams, ctx_depths * math.exp(0.06),
                                    ctx_cams, DetailConfig(depth_search=search, decoder_agreement_scale=0.0))
            for search in (0, 6)}
    exact, _ = transfer_detail(image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams,
                               DetailConfig(decoder_agreement_scale=0.0))
    middle = (..., slice(16, -16), slice(32, -32))
    assert float(runs[6][1][middle].mean()) > float(runs[0][1][middle].mean()) + 0.2
    assert _psnr(runs[6][0][middle], truth[middle]) > _psnr(runs[0][0][middle], truth[middle]) + 3.0
    assert _psnr(runs[6][0][middle], truth[middle]) > _psnr(exact[middle], truth[middle]) - 1.0


def test_the_search_leaves_a_right_depth_where_it_is():
    from pointweave.model.detail import _fetch, _search_depth, _view_gate

    image_lo, depth_lo, target, photos, photo_cams, ctx_depths, ctx_cams, _ = _setup(offsets=(-0.3, 0.3))
    config = DetailConfig()
    ctx_log = torch.log(ctx_depths)

    def gate_at(x, dirs):
        return _view_gate(*_fetch(x, dirs, photos, photo_cams, ctx_log, ctx_cams, config)[1:], config)

    offset = _search_depth(torch.log(depth_lo).unsqueeze(1), target, gate_at, config)
    assert offset.shape == (1, 1, 24, 32)  # the working resolution
    assert float(offset[..., 4:-4, 8:-8].abs().max()) < 0.3 * config.search_step
    wrong = _search_depth(torch.log(depth_lo).unsqueeze(1) + 0.05, target, gate_at, config)
    assert float((wrong[..., 4:-4, 8:-8] + 0.05).abs().median()) < 0.3 * config.search_step
    coarse = _search_depth(torch.log(depth_lo).unsqueeze(1) + 0.05, target, gate_at,
                           dataclasses.replace(config, search_refine=False, search_scale=2.0))
    assert coarse.shape == (1, 1, 48, 64)  # twice the working resolution
    assert float((coarse[..., 8:-8, 16:-16] + 0.05).abs().median()) <= 0.5 * config.search_step + 1e-6
    with pytest.raises(ValueError, match="depth_search"):
        DetailConfig(depth_search=-1)
