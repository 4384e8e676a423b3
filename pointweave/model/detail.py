"""Detail from the photos: a render at the working resolution lifted to the output resolution.

The network's stages run at a working resolution (the one it was trained at); the output size gets
the photos' own pixels. The attention-weighted depth d̂ is upsampled to the output size (bilinearly in
log depth), after a search at the working resolution for the depth near d̂ at which the photos agree
(a slightly wrong depth fetches the views' copies of a detail pixels apart, and they disagree). Where the
2×2 working-resolution neighbourhood spans a depth edge, the nearer and the farther surface are both
fetched and the one the photos agree on is drawn. The world point x = o + d d of every output pixel is
projected into each context photo, and the photos' colours there are fused with the decoder's image:

    out = up(decoder image) + g · (c − up(down(c)))

where c is the colour the photos agree on (a weighted mean over the views that see x: inside the
photo, in front, not occluded by that view's own depth map, weighted toward the views whose ray to
x is closest to the target ray), ``down``/``up`` go to the working resolution and back, so only
the detail the decoder's image cannot hold is taken from the photos, and the gate g is 1 where
the photos see x and agree on its colour, falling to 0 where they do not.
Where retrieval is invalid or the views disagree the decoder's image stands (upsampled bicubically).
No learned parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from ..cameras import Cameras

__all__ = ["DetailConfig", "DETAIL_LEVELS", "detail_setting", "transfer_detail", "upscale"]


@dataclass(frozen=True)
class DetailConfig:
    """How a working-resolution render is lifted to the output size (:func:`transfer_detail`)."""

    mode: Literal["off", "transfer"] = "transfer"
    """``transfer``: the photos' high frequencies where they agree; ``off``: bicubic upsampling only."""
    occlusion_tolerance: float = 0.08
    """A view sees x when |log z − log depth| at x's pixel in that view is below this (log depth)."""
    agreement_scale: float = 0.15
    """Colour spread (RMS over views and channels, in [0, 1] units) at which the gate halves."""
    decoder_agreement_scale: float = 0.2
    """Where the photos' colour, seen at the working resolution, differs from the decoder's image by this much
    (RMS over channels) the gate halves: a wrong depth fetches the wrong colours, whose coarse content the
    decoder contradicts (0: no such test)."""
    depth_search: int = 6
    """Depths tried on each side of d̂ (``search_step`` apart in log depth) for the one the photos agree on
    best around each pixel (0: d̂ as rendered): a slightly wrong depth fetches the views' detail a few
    pixels apart, which they then disagree on."""
    search_step: float = 0.015
    """Log-depth step between the depths tried."""
    search_prior: float = 1.0
    """Penalty on a depth's score (the photos' agreement gate, box-averaged) per unit of log depth from d̂."""
    search_scale: float = 1.0
    """The search runs at this multiple of the working resolution (at most the output's)."""
    search_refine: bool = True
    """Refine the best depth to a fraction of a step (the peak of a parabola through its score and its
    neighbours')."""
    single_view_gate: float = 0.5
    """The gate where only one view sees x (nothing to agree with)."""
    depth_edge: float = 0.04
    """Log-depth range over the 2×2 working-resolution neighbourhood above which the transfer stops."""
    angle_sharpness: float = 40.0
    """View weights exp(−s (1 − cos θ)), θ between the target ray and the view's ray to x."""
    gain: float = 1.0
    """Scale of the transferred detail (1: as the photos hold it)."""
    gate_softness: float = 1.0
    """Radius of the box the gate is averaged over, in working-resolution pixels (at least one output pixel)."""
    blend: Literal["each", "dominant"] = "dominant"
    """A frame blended from two context sets (a fly-through's cross-fade): ``each`` lifts every set's render
    and blends the results; ``dominant`` blends the working-size renders and takes the detail from the
    heavier set only (one transfer a frame)."""
    sampling: Literal["bilinear", "bicubic"] = "bicubic"
    """How the photos are sampled at each output pixel's projection: bicubic keeps more of a photo's finest
    detail through the sub-pixel shift (bilinear halves it at a half-pixel offset)."""
    photo_scale: float = 1.5
    """The photos are sampled from a copy at this multiple of their fetch size (the output's, at most the
    Scene photo's), enlarged with Lanczos where the photo is smaller: a bicubic sample a fraction of a pixel
    off a photo's own grid attenuates its finest detail; from a finer copy it keeps nearly all of it."""
    edges: Literal["off", "surfaces"] = "surfaces"
    """At a depth edge (``depth_edge``): ``surfaces`` fetches the nearer and the farther surface and takes the
    one the photos agree on, so the edge is drawn where the photos put it; ``off``: the decoder's image."""
    cutoff: float = 0.0
    """The band taken from the photos starts at this fraction of the working resolution (1: only what the
    working resolution cannot hold; 0.5: an octave more, replacing the decoder's own softest detail;
    0: the photos' colour wherever they agree)."""

    def __post_init__(self) -> None:
        if self.mode not in ("off", "transfer"):
            raise ValueError(f"DetailConfig.mode must be 'off' or 'transfer', got {self.mode!r}")
        if self.sampling not in ("bilinear", "bicubic"):
            raise ValueError(f"DetailConfig.sampling must be 'bilinear' or 'bicubic', got {self.sampling!r}")
        if self.edges not in ("off", "surfaces"):
            raise ValueError(f"DetailConfig.edges must be 'off' or 'surfaces', got {self.edges!r}")
        if self.blend not in ("each", "dominant"):
            raise ValueError(f"DetailConfig.blend must be 'each' or 'dominant', got {self.blend!r}")
        if self.depth_search < 0 or self.search_step <= 0 or self.search_prior < 0 or self.search_scale < 1:
            raise ValueError("DetailConfig.depth_search, search_prior must be >= 0, search_step > 0, search_scale >= 1")
        for name in ("occlusion_tolerance", "agreement_scale", "depth_edge"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DetailConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not 1.0 <= self.photo_scale <= 3.0:
            raise ValueError(f"DetailConfig.photo_scale must be in [1, 3], got {self.photo_scale!r}")
        if not 0.0 <= self.cutoff <= 1.0:
            raise ValueError(f"DetailConfig.cutoff must be in [0, 1], got {self.cutoff!r}")
        if not 0.0 <= self.single_view_gate <= 1.0 or not 0.0 <= self.gain <= 2.0:
            raise ValueError("DetailConfig.single_view_gate must be in [0, 1] and gain in [0, 2]")


DETAIL_LEVELS: dict[str, DetailConfig] = {
    "off": DetailConfig(mode="off"),
    "transfer": DetailConfig(),
}


def detail_setting(name: str) -> DetailConfig:
    """The named :data:`DETAIL_LEVELS` entry (``off`` or ``transfer``)."""
    if name not in DETAIL_LEVELS:
        raise ValueError(f"unknown detail level {name!r}; choose one of {', '.join(DETAIL_LEVELS)}")
    return DETAIL_LEVELS[name]


def upscale(image: Tensor, height: int, width: int) -> Tensor:
    """``(B, C, h, w)`` -> ``(B, C, height, width)``, bicubic (antialiased when it shrinks)."""
    if image.shape[-2:] == (height, width):
        return image
    shrink = height < image.shape[-2] or width < image.shape[-1]
    return F.interpolate(image, size=(height, width), mode="bicubic", align_corners=False, antialias=shrink)


def _down_up(image: Tensor, low: tuple[int, int]) -> Tensor:
    """What of ``image`` ``(B, C, H, W)`` survives a trip to the working size ``low`` and back."""
    H, W = image.shape[-2:]
    small = F.interpolate(image, size=low, mode="bilinear", align_corners=False, antialias=True)
    return F.interpolate(small, size=(H, W), mode="bicubic", align_corners=False)


def _sample(maps: Tensor, u: Tensor, v: Tensor, height: int, width: int, mode: str = "bilinear") -> Tensor:
    """Samples of ``maps`` ``(B, C, h, w)`` (pixel grid of ``height`` × ``width``) at pixel coordinates ``u``,
    ``v`` ``(B, H, W)``: ``(B, C, H, W)``, ``mode`` ``bilinear`` or ``bicubic``."""
    grid = torch.stack([u * (2.0 / width) - 1.0, v * (2.0 / height) - 1.0], dim=-1)
    return F.grid_sample(maps, grid, mode=mode, padding_mode="border", align_corners=False)


def _ray_planes(cameras: Cameras, height: int, width: int) -> list[Tensor]:
    """Unit ray directions of ``cameras`` (batch ``(B,)``) through pixel centres, as 3 planes ``(B, H, W)``."""
    K, c2w = cameras.K.float(), cameras.c2w.float()
    u = (torch.arange(width, dtype=torch.float32, device=K.device) + 0.5).view(1, 1, width)
    v = (torch.arange(height, dtype=torch.float32, device=K.device) + 0.5).view(1, height, 1)
    fx, fy, cx, cy, skew = (K[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1)))
    y_cam = (v - cy) / fy
    x_cam = (u - cx - skew * y_cam) / fx
    world = [c2w[:, k, 0, None, None] * x_cam + c2w[:, k, 1, None, None] * y_cam + c2w[:, k, 2, None, None]
             for k in range(3)]
    norm = torch.sqrt(world[0] * world[0] + world[1] * world[1] + world[2] * world[2])
    return [w / norm for w in world]


def _pixels(K: Tensor, cam: list[Tensor], inv_z: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``(u, v)`` of camera-frame planes ``cam`` under intrinsics ``K`` ``(B, 3, 3)``."""
    x_n, y_n = cam[0] * inv_z, cam[1] * inv_z
    u = K[:, 0, 0, None, None] * x_n + K[:, 0, 1, None, None] * y_n + K[:, 0, 2, None, None]
    v = K[:, 1, 1, None, None] * y_n + K[:, 1, 2, None, None]
    return u, v


def _smooth_depth(log_depth: Tensor, depth_edge: float, height: int, width: int) -> Tensor:
    """``(B, 1, height, width)`` 1 where the log-depth range over the 2×2 working-resolution neighbourhood of
    ``log_depth`` ``(B, 1, h, w)`` is below ``depth_edge``, else 0 (nearest-upsampled)."""
    pooled_max = F.max_pool2d(F.pad(log_depth, (0, 1, 0, 1), mode="replicate"), 2, stride=1)
    pooled_min = -F.max_pool2d(F.pad(-log_depth, (0, 1, 0, 1), mode="replicate"), 2, stride=1)
    spread = F.max_pool2d(F.pad(pooled_max - pooled_min, (1, 0, 1, 0), mode="replicate"), 2, stride=1)
    return F.interpolate((spread < depth_edge).float(), size=(height, width), mode="nearest")


def _soften(gate: Tensor, radius: int) -> Tensor:
    """``gate`` ``(B, 1, H, W)`` box-averaged over ``2 radius + 1`` pixels (separably, edges replicated)."""
    # a hard 0/1 boundary would itself be drawn as an edge, and a patchy one as blotches
    gate = F.avg_pool2d(F.pad(gate, (radius, radius, 0, 0), mode="replicate"), (1, 2 * radius + 1), stride=1)
    return F.avg_pool2d(F.pad(gate, (0, 0, radius, radius), mode="replicate"), (2 * radius + 1, 1), stride=1)


def _fetch(x: list[Tensor], dirs: list[Tensor], photos: Tensor, photo_cameras: Cameras, ctx_log_depths: Tensor,
           context_cameras: Cameras, config: DetailConfig) -> tuple[Tensor, Tensor, Tensor]:
    """The photos' colour at world points ``x`` (3 planes ``(B, H, W)``) seen along unit rays ``dirs``:
    ``(mean (B, 3, H, W), variance over views (B, 1, H, W), number of views that see x (B, 1, H, W))``."""
    B, H, W = x[0].shape
    colour_sum = x[0].new_zeros(B, 3, H, W)
    square_sum = torch.zeros_like(colour_sum)
    weight_sum = x[0].new_zeros(B, 1, H, W)
    seen = torch.zeros_like(weight_sum)
    for v in range(photos.shape[1]):
        w2c = photo_cameras.w2c[:, v].float()
        cam = [w2c[:, k, 0, None, None] * x[0] + w2c[:, k, 1, None, None] * x[1] + w2c[:, k, 2, None, None] * x[2]
               + w2c[:, k, 3, None, None] for k in range(3)]
        z = cam[2]
        front = z > 1e-6
        inv_z = 1.0 / torch.where(front, z, torch.ones_like(z))
        u_p, v_p = _pixels(photo_cameras.K[:, v].float(), cam, inv_z)
        inside = front & (u_p >= 0) & (u_p <= photo_cameras.width) & (v_p >= 0) & (v_p <= photo_cameras.height)
        u_c, v_c = _pixels(context_cameras.K[:, v].float(), cam, inv_z)
        ld = _sample(ctx_log_depths[:, v:v + 1], u_c, v_c, context_cameras.height, context_cameras.width)[:, 0]
        visible = inside & ((torch.log(z.clamp_min(1e-6)) - ld).abs() < config.occlusion_tolerance)
        colour = _sample(photos[:, v].float(), u_p, v_p, photo_cameras.height, photo_cameras.width,
                         config.sampling).clamp_(0.0, 1.0)  # (B, 3, H, W); bicubic overshoots at edges
        # the angle between the target ray and the photo's ray to x (|photo ray| = |cam|: w2c is rigid)
        view_ray = [x[k] - photo_cameras.centres[:, v, k, None, None].float() for k in range(3)]
        cos = (dirs[0] * view_ray[0] + dirs[1] * view_ray[1] + dirs[2] * view_ray[2]) \
            / torch.sqrt(cam[0] * cam[0] + cam[1] * cam[1] + z * z).clamp_min(1e-9)
        weight = (torch.exp(-config.angle_sharpness * (1.0 - cos.clamp(-1, 1))) * visible).unsqueeze(1)
        colour_sum += weight * colour
        square_sum += weight * colour * colour
        weight_sum += weight
        seen += visible.unsqueeze(1)
    total = weight_sum.clamp_min(1e-12)
    mean = colour_sum / total
    variance = (square_sum / total - mean * mean).clamp_min(0).mean(dim=1, keepdim=True)
    return mean, variance, seen


def _view_gate(variance: Tensor, seen: Tensor, config: DetailConfig) -> Tensor:
    """The photos' own confidence in their colour: agreement over two or more views, ``single_view_gate``
    for one, 0 for none (shapes of ``variance``)."""
    agree = 1.0 / (1.0 + variance / config.agreement_scale ** 2)
    return torch.where(seen >= 2, agree, torch.full_like(agree, config.single_view_gate)) * (seen >= 1)


def _edge_surfaces(log_depth: Tensor, edge: Tensor, centre: Tensor, dirs: list[Tensor], fetch) -> tuple[
        Tensor, Tensor, Tensor]:
    """At the output pixels ``edge`` ``(1, 1, H, W)`` bool of one image, where the working-resolution
    neighbourhood spans a depth edge: the nearer and the farther surface there (min and max of ``log_depth``
    ``(1, 1, h, w)`` over 3×3) each fetched (``fetch(x, dirs)`` -> colour ``(1, 3, 1, N)``, gate
    ``(1, 1, 1, N)``), and the one the photos agree on more taken, so that an edge is drawn where the photos
    put it. Returns the flat index of those pixels in ``H · W``, their colour ``(3, N)`` and gate ``(N,)``."""
    H, W = edge.shape[-2:]
    near = -F.max_pool2d(F.pad(-log_depth, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    far = F.max_pool2d(F.pad(log_depth, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    index = edge.reshape(-1).nonzero()[:, 0]
    rays = [d.reshape(-1)[index].view(1, 1, -1) for d in dirs]
    picks = []
    for surface in (near, far):
        depth = torch.exp(F.interpolate(surface, size=(H, W), mode="nearest")).reshape(-1)[index].view(1, 1, -1)
        picks.append(fetch([centre[0, k] + depth * rays[k] for k in range(3)], rays))
    (c_near, g_near), (c_far, g_far) = picks
    take_far = g_far > g_near
    return index, torch.where(take_far, c_far, c_near)[0, :, 0], torch.maximum(g_near, g_far)[0, 0, 0]


def _search_photos(photos: Tensor, photo_cameras: Cameras, h: int, w: int, config: DetailConfig) -> tuple[
        Tensor, Cameras, DetailConfig]:
    """The photos ``(B, V, 3, Hp, Wp)`` for the depth search: shrunk (antialiased) to twice the search grid
    of working size ``h × w`` and sampled bilinearly, as its agreement test needs no finer detail."""
    B, V, _, Hp, Wp = photos.shape
    scale = min(1.0, 2.0 * config.search_scale * max(h / Hp, w / Wp))
    hs, ws = max(8, round(Hp * scale)), max(8, round(Wp * scale))
    if (hs, ws) != (Hp, Wp):
        photos = F.interpolate(photos.float().flatten(0, 1), size=(hs, ws), mode="bilinear", align_corners=False,
                               antialias=True).view(B, V, 3, hs, ws)
        photo_cameras = photo_cameras.resized(hs, ws)
    return photos, photo_cameras, replace(config, sampling="bilinear")


def _search_depth(log_depth: Tensor, target: Cameras, fetch, config: DetailConfig) -> Tensor:
    """Per pixel of a grid ``search_scale`` times the working resolution of ``log_depth`` ``(B, 1, h, w)`` (at
    most ``target``'s size), the log-depth offset from d̂ among ``depth_search`` steps each side whose fetched
    colours (``fetch(x, dirs)`` -> gate ``(B, 1, Hs, Ws)``) agree best, box-averaged over two working
    pixels, less ``search_prior`` per unit of offset: ``(B, 1, Hs, Ws)``."""
    h, w = log_depth.shape[-2:]
    Hs, Ws = min(target.height, round(h * config.search_scale)), min(target.width, round(w * config.search_scale))
    grid = target.resized(Hs, Ws)
    dirs = _ray_planes(grid, Hs, Ws)
    centre = grid.centres.float()
    depth = torch.exp(F.interpolate(log_depth, size=(Hs, Ws), mode="bilinear", align_corners=False))[:, 0]
    radius = max(1, round(2 * Hs / h))
    scores = []
    for step in range(-config.depth_search, config.depth_search + 1):
        delta = step * config.search_step
        x = [centre[:, k, None, None] + depth * math.exp(delta) * dirs[k] for k in range(3)]
        scores.append(_soften(fetch(x, dirs), radius)[:, 0] - config.search_prior * abs(delta))
    scores = torch.stack(scores, dim=1)  # (B, S, Hs, Ws)
    best = scores.argmax(dim=1, keepdim=True)
    offset = (best - config.depth_search).float()
    if config.search_refine:
        # the peak of the parabola through the best score and its neighbours: a fraction of a step
        inner = best.clamp(1, scores.shape[1] - 2)
        s_lo, s_mid, s_hi = (scores.gather(1, inner + k) for k in (-1, 0, 1))
        curve = s_lo - 2 * s_mid + s_hi
        shift = torch.where(curve < -1e-6, 0.5 * (s_lo - s_hi) / curve.clamp_max(-1e-6), torch.zeros_like(curve))
        offset = offset + torch.where(inner == best, shift.clamp(-0.5, 0.5), torch.zeros_like(shift))
    offset = offset * config.search_step
    return offset


@torch.no_grad()
def transfer_detail(
    image: Tensor,
    depth: Tensor,
    target: Cameras,
    photos: Tensor,
    photo_cameras: Cameras,
    context_depths: Tensor,
    context_cameras: Cameras,
    config: DetailConfig = DetailConfig(),
) -> tuple[Tensor, Tensor]:
    """A working-resolution render lifted to ``target``'s size with the photos' detail.

    Args:
        image: ``(B, 3, h, w)`` the decoder's image at the working resolution.
        depth: ``(B, h, w)`` d̂ there: distance along the unit ray (``RenderOutput.depth``).
        target: cameras, batch ``(B,)``, at the output size ``H × W`` (the working render's camera
            resized: the same pose, intrinsics scaled).
        photos: ``(B, V, 3, Hp, Wp)`` the context photos in [0, 1], at any resolution.
        photo_cameras: their cameras, batch ``(B, V)``, at ``Hp × Wp`` (same world frame as ``target``).
        context_depths: ``(B, V, hc, wc)`` the context views' predicted depths (``PointSet.depths``).
        context_cameras: their cameras, batch ``(B, V)``, at ``hc × wc`` (``PointSet.cameras``).
    Returns:
        ``(B, 3, H, W)`` the image, and ``(B, 1, H, W)`` the gate g in [0, 1] (0: decoder only).
    """
    B, _, h, w = image.shape
    H, W = target.height, target.width
    base = upscale(image.float(), H, W)
    if config.mode == "off":
        return base, torch.zeros(B, 1, H, W, dtype=base.dtype, device=base.device)
    log_depth = torch.log(depth.float().clamp_min(1e-6)).unsqueeze(1)  # (B, 1, h, w)
    smooth = _smooth_depth(log_depth, config.depth_edge, H, W)
    ctx_log_depths = torch.log(context_depths.float().clamp_min(1e-6))
    log_depth_hi = F.interpolate(log_depth, size=(H, W), mode="bilinear", align_corners=False)
    if config.depth_search > 0:
        small, small_cameras, search_config = _search_photos(photos, photo_cameras, h, w, config)

        def gate_at(x_s, dirs_s):
            return _view_gate(*_fetch(x_s, dirs_s, small, small_cameras, ctx_log_depths, context_cameras,
                                      search_config)[1:], search_config)
        offset = _search_depth(log_depth, target, gate_at, config)
        log_depth_hi = log_depth_hi + F.interpolate(offset, size=(H, W), mode="bilinear", align_corners=False)
    depth_hi = torch.exp(log_depth_hi)[:, 0]
    # per coordinate planes (B, H, W) rather than (B, HW, 3) @ (3, 3): a 3x3 matrix product per pixel is
    # memory-bound either way, and the planes skip the batched-matmul and concatenation overheads
    dirs = _ray_planes(target, H, W)
    centre = target.centres.float()
    x = [centre[:, k, None, None] + depth_hi * dirs[k] for k in range(3)]

    mean, variance, seen = _fetch(x, dirs, photos, photo_cameras, ctx_log_depths, context_cameras, config)
    gate = _view_gate(variance, seen, config)
    # where no photo sees x the decoder's image fills in, so the high-pass has no step at the boundary
    colour = torch.where(seen >= 1, mean, base)
    if config.edges == "surfaces" and not bool(smooth.all()):
        for b in range(B):
            def fetch(x_b, dirs_b, b=b):
                m, var, n = _fetch(x_b, dirs_b, photos[b:b + 1], photo_cameras[b:b + 1], ctx_log_depths[b:b + 1],
                                   context_cameras[b:b + 1], config)
                return m, _view_gate(var, n, config)
            index, edge_colour, edge_gate = _edge_surfaces(log_depth[b:b + 1], smooth[b:b + 1] < 0.5,
                                                           centre[b:b + 1], [d[b:b + 1] for d in dirs], fetch)
            colour[b].view(3, -1)[:, index] = torch.where(edge_gate > 0, edge_colour, colour[b].view(3, -1)[:, index])
            gate[b].view(-1)[index] = edge_gate
            smooth[b].view(-1)[index] = 1.0
    gate = _soften(gate * smooth, max(1, round(config.gate_softness * H / h)))
    if config.decoder_agreement_scale > 0:
        coarse = _down_up(colour, (h, w))
        error = ((coarse - base) ** 2).mean(dim=1, keepdim=True)
        error = F.avg_pool2d(F.pad(error, (2, 2, 2, 2), mode="replicate"), 5, stride=1)
        gate = gate / (1.0 + error / config.decoder_agreement_scale ** 2)
    if config.cutoff <= 0:
        detail = colour - base
    else:
        low = (max(1, round(h * config.cutoff)), max(1, round(w * config.cutoff)))
        detail = (colour - _down_up(colour, low)) - (base - _down_up(base, low) if config.cutoff < 1 else 0.0)
    return base + config.gain * gate * detail, gate
