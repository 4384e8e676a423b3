"""Per-scene depth refinement at encode time: each context view's depth checked against the scene's other photos.

The backbone predicts each context view's depth from the context set alone; where the views are far
apart the two depths disagree and every later stage blends two copies of a surface (doubles). A
fly-through (and an evaluation's Scene) has more photos than the context set, so each context view's
depth is refined by a bounded plane sweep round the predicted depth, on the stride-``s`` point grid:

1. hypotheses: ``D`` log-depth offsets δ in ``[−range, range]`` round the predicted depth z₀ of every
   grid cell (``z = z₀·e^δ``);
2. photo-consistency: the reference patch (``patch × patch`` pixels round the cell centre, on a
   fronto-parallel plane at z) is warped into each of the view's ``supports`` nearest photos (the other
   context views and the scene's support photos) and compared by normalized cross-correlation; the
   cost per hypothesis is the mean ``1 − NCC`` over the ``best_of`` best supports (a support that does
   not see the surface, or sees an occluder there, is left out);
3. anchors and priors: a quadratic prior keeps δ near 0 (the backbone's depth) and a capped quadratic
   pulls it to the SfM point in the cell where the view observes one;
4. edge-aware aggregation: the cost volume is averaged over 3 × 3 cells ``smooth_passes`` times with
   weights that fall with the cells' colour difference, so a surface takes one depth and an edge keeps two;
5. winner: argmin with a parabolic sub-step, kept only where it beats δ = 0 by ``margin`` (a cell whose
   patch is flat, or that no support sees, keeps its predicted depth);
6. ``rounds`` > 1 repeats 1–5 round the result with a range shrunk to two hypothesis steps.

The result is a per-cell correction ``e^δ``; points move along their source rays (their pixel in the
source view, and hence every feature they carry, is unchanged) and the full-resolution context depths
(retrieval's occlusion cue) are scaled by the bilinearly upsampled correction. ``level="off"`` returns
the point set unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from ..cameras import Cameras, c2w_from_w2c, camera_centres
from ..errors import PointWeaveError
from ..options import REFINE_LEVELS, RefineConfig, RefineLevel
from .points import PointSet

__all__ = ["RefineConfig", "REFINE_LEVELS", "RefineLevel", "refine_config", "refine_depths", "RefineResult",
           "apply_correction", "nearest_supports", "refine_point_set", "support_count", "DepthMemo"]

def support_count(options) -> int:
    """How many support photos per context view a render with ``options`` (a RenderOptions or None) reads."""
    cfg = refine_config(getattr(options, "refine", None))
    return 0 if cfg is None else cfg.supports


def refine_config(level: str | RefineConfig | None) -> RefineConfig | None:
    """A level name, a config or None (off) -> the config to run, or None."""
    if level is None or isinstance(level, RefineConfig):
        return level
    if level not in REFINE_LEVELS:
        raise PointWeaveError(f"unknown refine level {level!r}; valid: {', '.join(REFINE_LEVELS)}")
    return REFINE_LEVELS[level]


@dataclass
class RefineResult:
    """``correction``: ``(B, V, h, w)`` e^δ per grid cell; ``changed``: the share of cells moved."""

    correction: Tensor
    changed: float


def nearest_supports(ref_center: Tensor, ref_axis: Tensor, centers: Tensor, axes: Tensor, count: int) -> Tensor:
    """Indices (≤ ``count``) of the photos nearest the reference camera that look the same way.

    ``ref_center``/``ref_axis`` ``(3,)``, ``centers``/``axes`` ``(S, 3)`` (optical axes, unit). A photo at the
    reference's own centre (the same photo) or facing away (axis angle over 90°) is never chosen.
    """
    dist = (centers - ref_center).norm(dim=-1)
    scale = dist.max().clamp_min(1e-12)
    usable = (dist > 1e-6 * scale) & ((axes * ref_axis).sum(-1) > 0)
    order = torch.argsort(torch.where(usable, dist, torch.full_like(dist, float("inf"))))
    return order[: int(min(count, int(usable.sum())))]


def _gray(images: Tensor) -> Tensor:
    """``(..., 3, H, W)`` -> ``(..., 1, H, W)`` luminance."""
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device).view(3, 1, 1)
    return (images * weights).sum(-3, keepdim=True)


def _patch_cost(ref_gray: Tensor, depth_cell: Tensor, K_ref: Tensor, c2w_ref: Tensor, sup_gray: Tensor,
                K_sup: Tensor, w2c_sup: Tensor, cfg: RefineConfig, stride: int) -> Tensor:
    """``1 − NCC`` per grid cell and hypothesis of a fronto-parallel patch at the cell centre (the point itself).

    ``depth_cell`` ``(D, h, w)`` hypotheses at the cell centres; the ``patch × patch`` pixels round each centre
    (``cfg.patch_step`` apart) are put at the centre's depth and warped into each support.
    Returns ``cost`` ``(S, D, h, w)`` (NaN where the support does not see the centre).
    """
    D, h, w = depth_cell.shape
    device = depth_cell.device
    r = cfg.patch // 2
    steps = torch.arange(-r, r + 1, device=device, dtype=torch.float32) * cfg.patch_step
    dv, du = torch.meshgrid(steps, steps, indexing="ij")
    offsets = torch.stack([du, dv], dim=-1).reshape(-1, 2)  # (P, 2)
    ys, xs = torch.meshgrid((torch.arange(h, device=device) + 0.5) * stride,
                            (torch.arange(w, device=device) + 0.5) * stride, indexing="ij")
    centres = torch.stack([xs, ys], -1).reshape(-1, 2).float()  # (N, 2)
    pix = centres[:, None] + offsets[None]  # (N, P, 2)
    H, W = ref_gray.shape[-2:]
    grid = torch.stack([2 * pix[..., 0] / W - 1, 2 * pix[..., 1] / H - 1], -1)[None]
    ref = F.grid_sample(ref_gray[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0, 0]
    ref_c = ref - ref.mean(-1, keepdim=True)  # (N, P)
    ref_std = ref_c.pow(2).mean(-1).sqrt()
    rays_cam = torch.cat([pix, torch.ones_like(pix[..., :1])], -1) @ torch.linalg.inv(K_ref).T  # (N, P, 3)
    depth = depth_cell.reshape(D, -1).T  # (N, D)
    centre = (cfg.patch * cfg.patch) // 2
    costs = []
    for s in range(sup_gray.shape[0]):
        rel = w2c_sup[s] @ c2w_ref
        rot = rays_cam @ rel[:3, :3].T  # (N, P, 3)
        cam = depth[:, :, None, None] * rot[:, None] + rel[:3, 3]  # (N, D, P, 3)
        z = cam[..., 2]
        zs = torch.where(z > 1e-6, z, torch.ones_like(z))
        uvh = cam @ K_sup[s].T
        u, v = uvh[..., 0] / zs, uvh[..., 1] / zs
        g = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1)
        g = torch.nan_to_num(g, nan=-2.0, posinf=-2.0, neginf=-2.0).clamp(-2, 2)
        warped = F.grid_sample(sup_gray[s][None], g.reshape(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                               align_corners=False).view(*z.shape)  # (N, D, P)
        w_mean = warped.mean(-1, keepdim=True)
        w_c = warped - w_mean
        ncc = (w_c * ref_c[:, None]).mean(-1) / (w_c.pow(2).mean(-1).sqrt() * ref_std[:, None] + 1e-4)
        uc, vc, zc = u[..., centre], v[..., centre], z[..., centre]
        seen = (zc > 1e-6) & (uc >= 0) & (uc <= W) & (vc >= 0) & (vc <= H)
        # NCC is blind on a flat patch; there the patch's mean grey (e.g. a dark backdrop seen in front of a
        # bright object) is the only evidence
        textured = (ref_std >= cfg.min_texture)[:, None]
        cost = torch.where(textured, (1 - ncc).clamp(0, 2), torch.ones_like(ncc))  # 1: uncorrelated, no evidence
        if cfg.color_weight > 0:
            shift = (w_mean[..., 0] - ref.mean(-1)[:, None]).abs()
            cost = cost + cfg.color_weight * (shift / cfg.color_scale).clamp(max=1.0)
        cost = torch.where(seen, cost, torch.full_like(ncc, float("nan")))
        costs.append(cost.T.reshape(D, h, w))
    return torch.stack(costs)


def _best_of(costs: Tensor, k: int) -> Tensor:
    """``(S, ...)`` with NaNs -> ``(...)``: the mean of the ``k`` smallest finite costs (1 where none)."""
    filled = torch.nan_to_num(costs, nan=float("inf"))
    k = min(k, costs.shape[0])
    best = torch.topk(filled, k, dim=0, largest=False).values
    finite = torch.isfinite(best)
    total = torch.where(finite, best, torch.zeros_like(best)).sum(0)
    count = finite.sum(0)
    return torch.where(count > 0, total / count.clamp_min(1), torch.ones_like(total))


def _edge_aware_smooth(cost: Tensor, colors: Tensor, passes: int, sigma: float) -> Tensor:
    """``cost`` ``(D, h, w)`` averaged over 3 × 3 cells, weighted by ``exp(−|Δcolour|₁ / sigma)``;
    ``colors`` ``(3, h, w)``."""
    if passes == 0:
        return cost
    D, h, w = cost.shape
    col = F.pad(colors[None], (1, 1, 1, 1), mode="replicate")
    neigh = F.unfold(col, 3).view(3, 9, h, w)
    weight = torch.exp(-(neigh - colors[:, None]).abs().sum(0) / max(sigma, 1e-6))  # (9, h, w)
    weight = weight / weight.sum(0, keepdim=True)
    for _ in range(passes):
        padded = F.pad(cost[None], (1, 1, 1, 1), mode="replicate")
        cost = (F.unfold(padded, 3).view(D, 9, h, w) * weight[None]).sum(1)
    return cost


def _sweep_view(ref_img: Tensor, ref_cam: Cameras, z0: Tensor, delta0: Tensor, sfm_delta: Tensor,
                sup_img: Tensor, sup_cam: Cameras, stride: int, cfg: RefineConfig,
                span: float, count: int) -> tuple[Tensor, Tensor]:
    """One round of ``count`` hypotheses for one context view: ``z0`` ``(h, w)`` the predicted depth at the cell
    centres, ``delta0`` ``(h, w)`` the round's centre, ``sfm_delta`` ``(h, w)`` (NaN where no SfM point).
    Returns δ ``(h, w)`` and moved ``(h, w)``."""
    D = count  # odd: the middle one is the round's centre
    steps = torch.linspace(-span, span, D, device=delta0.device)
    delta = delta0[None] + steps[:, None, None]  # (D, h, w)
    c2w = c2w_from_w2c(ref_cam.w2c.float())
    costs = _patch_cost(_gray(ref_img.float()), z0[None] * torch.exp(delta), ref_cam.K.float(), c2w,
                        _gray(sup_img.float()), sup_cam.K.float(), sup_cam.w2c.float(), cfg, stride)
    photo = _best_of(costs, cfg.best_of)  # (D, h, w)
    total = photo + cfg.prior_weight * (delta / cfg.log_range) ** 2
    has_sfm = torch.isfinite(sfm_delta)[None]
    anchor = torch.clamp(((delta - torch.nan_to_num(sfm_delta)[None]) / max(cfg.sfm_sigma, 1e-6)) ** 2, max=4.0)
    total = total + torch.where(has_sfm, cfg.sfm_weight * anchor, torch.zeros_like(anchor))
    colors = F.avg_pool2d(ref_img.float()[None], stride)[0]  # (3, h, w)
    total = _edge_aware_smooth(total, colors, cfg.smooth_passes, cfg.color_sigma)
    best = total.argmin(0, keepdim=True)  # (1, h, w)
    # parabolic sub-step between the winner's neighbours
    lo, hi = (best - 1).clamp(0, D - 1), (best + 1).clamp(0, D - 1)
    c0, cm, cp = (total.gather(0, i)[0] for i in (best, lo, hi))
    denom = cm - 2 * c0 + cp
    interior = (best[0] > 0) & (best[0] < D - 1) & (denom > 1e-9)
    frac = torch.where(interior, 0.5 * (cm - cp) / denom.clamp_min(1e-9), torch.zeros_like(denom)).clamp(-0.5, 0.5)
    new = delta.gather(0, best)[0] + frac * (steps[1] - steps[0])
    keep = total[D // 2]  # the round's centre (δ = delta0)
    moved = (keep - c0) > cfg.margin
    return torch.where(moved, new, delta0), moved


class DepthMemo(Protocol):
    """Refined cell depths kept across encodes (a fly-through refines each photo once): ``get(v)`` is context
    view ``v``'s refined z-depth at the cell centres ``(h, w)`` in this encode's frame, or None; ``put`` keeps one."""

    def get(self, view: int) -> Tensor | None: ...

    def put(self, view: int, depth: Tensor) -> None: ...


def refine_depths(points: PointSet, support: tuple[Tensor, Cameras] | None, cfg: RefineConfig | str | None,
                  stride: int = 4, sparse_depth: Tensor | None = None,
                  memo: DepthMemo | None = None) -> RefineResult | None:
    """The per-cell depth correction of every context view of ``points`` (see the module docstring).

    Args:
        points: an encoded point set (B scenes, V context views of H × W; ``depths`` ``(B, V, H, W)``).
        support: more photos of the scene in the same normalized frame, ``images`` ``(B, S, 3, H, W)`` and
            their cameras, batch ``(B, S)`` (any size: cameras are rescaled to the context's), or None: the
            context views only.
        cfg: a :class:`RefineConfig`, a level name, or None / ``"off"`` (returns None).
        stride: the point grid's stride.
        sparse_depth: ``(B, V, H, W)`` the SfM points' depth per context view (0 where none), or None.
        memo: refined depths of photos met before (batch size 1 only): a view it holds is not swept again but
            set to the depth it holds; a view swept now is put into it.
    Returns:
        :class:`RefineResult` with ``correction`` ``(B, V, H/stride, W/stride)``, or None when off.
    """
    cfg = refine_config(cfg)
    if cfg is None:
        return None
    B, V, H, W = points.depths.shape
    if H % stride or W % stride:
        raise PointWeaveError(f"refine: depth size {H}x{W} is not a multiple of the stride {stride}")
    if memo is not None and B != 1:
        raise PointWeaveError(f"refine: a depth memo serves one scene at a time, got a batch of {B}")
    h, w = H // stride, W // stride
    images, cams = points.images, points.cameras
    if support is not None:
        sup_images, sup_cams = support
        if sup_images.shape[-2:] != (H, W):
            sup_cams = sup_cams.resized(H, W)
            sup_images = F.interpolate(sup_images.flatten(0, 1).float(), size=(H, W), mode="area").view(
                B, -1, 3, H, W)
        pool_images = torch.cat([images.float(), sup_images.to(images.device).float()], dim=1)
        pool_K = torch.cat([cams.K.float(), sup_cams.K.to(images.device).float()], dim=1)
        pool_w2c = torch.cat([cams.w2c.float(), sup_cams.w2c.to(images.device).float()], dim=1)
    else:
        pool_images, pool_K, pool_w2c = images.float(), cams.K.float(), cams.w2c.float()
    centers = camera_centres(pool_w2c)  # (B, S', 3)
    axes = c2w_from_w2c(pool_w2c)[..., :3, 2]
    # the depth each point was lifted with: the full-resolution depth at the cell centres
    z0_all = F.avg_pool2d(points.depths.float().flatten(0, 1)[:, None].clamp_min(1e-12).log(), stride)
    z0_all = z0_all.exp().view(B, V, h, w)
    correction = torch.ones(B, V, h, w, device=points.device)
    moved_cells, total_cells = 0, 0
    for b in range(B):
        for v in range(V):
            z0 = z0_all[b, v]
            known = memo.get(v) if memo is not None else None
            if known is not None:
                correction[b, v] = (known.to(z0) / z0).clamp(math.exp(-4), math.exp(4))
                continue
            sel = nearest_supports(centers[b, v], axes[b, v], centers[b], axes[b], cfg.supports)
            if sel.numel() == 0:
                continue
            sfm_delta = torch.full_like(z0, float("nan"))
            if sparse_depth is not None:
                sp = sparse_depth[b, v].float().to(points.device)
                # the cell's SfM depth: the nearest point in the cell (max-pool of the inverse depth)
                inv = F.max_pool2d(torch.where(sp > 0, 1.0 / sp.clamp_min(1e-12), torch.zeros_like(sp))[None, None],
                                   stride)[0, 0]
                sfm_delta = torch.where(inv > 0, torch.log(1.0 / inv.clamp_min(1e-12) / z0), sfm_delta)
            ref_cam = Cameras(cams.K[b, v].float(), cams.w2c[b, v].float(), H, W)
            sup_cam = Cameras(pool_K[b, sel], pool_w2c[b, sel], H, W)
            delta = torch.zeros_like(z0)
            span = cfg.log_range
            moved = torch.zeros_like(z0, dtype=torch.bool)
            count = cfg.hypotheses
            for _ in range(cfg.rounds):
                delta, moved_round = _sweep_view(images[b, v], ref_cam, z0, delta, sfm_delta,
                                                 pool_images[b, sel], sup_cam, stride, cfg, span, count)
                moved |= moved_round
                span = 2 * span / (count - 1)
                # a later round only splits the winner's two neighbouring steps: half the hypotheses do
                count = max(5, (count + 1) // 2 | 1)
            correction[b, v] = torch.exp(delta)
            if memo is not None:
                memo.put(v, z0 * correction[b, v])
            moved_cells += int(moved.sum())
            total_cells += moved.numel()
    return RefineResult(correction=correction, changed=moved_cells / max(1, total_cells))


def apply_correction(points: PointSet, correction: Tensor, stride: int = 4) -> PointSet:
    """``points`` with each point moved along its source ray by its cell's ``correction`` ``(B, V, h, w)``, and the
    full-resolution (and coarse) context depths scaled by it (bilinear up to full resolution)."""
    B, V, H, W = points.depths.shape
    h, w = H // stride, W // stride
    if tuple(correction.shape) != (B, V, h, w):
        raise PointWeaveError(f"refine: correction of shape {tuple(correction.shape)}, expected {(B, V, h, w)}")
    cams = points.cameras
    centers = camera_centres(cams.w2c.float())  # (B, V, 3)
    view = points.source_view
    origin = torch.gather(centers, 1, view[..., None].expand(-1, -1, 3))  # (B, M, 3)
    K = torch.gather(cams.K.float(), 1, view[..., None, None].expand(-1, -1, 3, 3))
    w2c = torch.gather(cams.w2c.float(), 1, view[..., None, None].expand(-1, -1, 4, 4))
    pos = points.positions.float()
    cam = (w2c[..., :3, :3] @ pos[..., None])[..., 0] + w2c[..., :3, 3]
    uv = (K @ cam[..., None])[..., 0]
    u = uv[..., 0] / uv[..., 2].clamp_min(1e-12)
    v = uv[..., 1] / uv[..., 2].clamp_min(1e-12)
    col = (u / stride).floor().long().clamp(0, w - 1)
    row = (v / stride).floor().long().clamp(0, h - 1)
    flat = correction.reshape(B, V * h * w)
    factor = torch.gather(flat, 1, view * h * w + row * w + col)  # (B, M)
    positions = origin + (pos - origin) * factor[..., None]
    log_corr = torch.log(correction.float()).flatten(0, 1)[:, None]
    full = F.interpolate(log_corr, size=(H, W), mode="bilinear", align_corners=False).view(B, V, H, W).exp()
    depths = points.depths * full.to(points.depths.dtype)
    coarse = points.coarse_depths
    if coarse is not None and tuple(coarse.shape[-2:]) == (h, w):
        coarse = coarse * correction.to(coarse.dtype)
    return dataclasses.replace(points, positions=positions.to(points.positions.dtype), depths=depths,
                               coarse_depths=coarse)



def refine_point_set(points: PointSet, support: tuple[Tensor, Cameras] | None, cfg: RefineConfig | str | None,
                     stride: int = 4, sparse_depth: Tensor | None = None,
                     memo: DepthMemo | None = None) -> tuple[PointSet, RefineResult | None]:
    """:func:`refine_depths` then :func:`apply_correction`; off: ``(points, None)``, the same object."""
    with torch.no_grad():  # the correction is a constant of the render; gradients still reach the features
        result = refine_depths(points, support, cfg, stride=stride, sparse_depth=sparse_depth, memo=memo)
    if result is None:
        return points, None
    return apply_correction(points, result.correction, stride), result
