"""Model-free baselines that any learned renderer should beat.

- :func:`nearest_view`: show the context image whose camera is closest to the target's.
- :func:`forward_splat`: lift every context pixel with a depth map, project it into the
  target camera and keep the nearest one per target pixel (a one-pixel-footprint point
  z-buffer); pixels no point reaches are holes (black, or filled on request).

Torch only, batched, on whatever device the inputs are on.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from pointweave.cameras import Cameras, camera_centres

__all__ = ["camera_distance", "nearest_view", "forward_splat", "fill_holes"]


def _resize(images: Tensor, height: int, width: int) -> Tensor:
    """``(..., C, H, W) -> (..., C, height, width)`` bilinear, antialiased when shrinking."""
    if images.shape[-2:] == (height, width):
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = F.interpolate(flat, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
    return out.reshape(*lead, *out.shape[-3:])


def camera_distance(w2c_a: Tensor, w2c_b: Tensor, rotation_weight: float = 1.0,
                    length_scale: Tensor | float = 1.0) -> Tensor:
    """Pose distance ``|C_a - C_b| / length_scale + rotation_weight * angle(R_a, R_b)``.

    Broadcasts ``(..., 4, 4)`` pairs to ``(...)``. The angle is the geodesic one in radians
    (``acos((tr(R_a R_b^T) - 1) / 2)``), so with the default weight a 1-radian turn costs as
    much as moving one ``length_scale``.
    """
    dist = (camera_centres(w2c_a) - camera_centres(w2c_b)).norm(dim=-1)
    rel = w2c_a[..., :3, :3] @ w2c_b[..., :3, :3].transpose(-1, -2)
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return dist / length_scale + rotation_weight * torch.arccos(cos)


def nearest_view(context: Cameras, images: Tensor, target: Cameras,
                 rotation_weight: float = 1.0) -> tuple[Tensor, Tensor]:
    """The context image closest to each target camera.

    Closeness is :func:`camera_distance` with the length unit set to the mean distance
    between context centres (so the rotation term means the same in any scene scale; 1 with
    one context view): one radian of rotation counts as one typical context baseline.

    Args:
        context: cameras with batch shape ``(B, V)``; images ``(B, V, 3, H, W)``.
        target: cameras with batch shape ``(B, T)`` and size ``(H_t, W_t)``.
    Returns:
        images ``(B, T, 3, H_t, W_t)`` (resized when sizes differ) and the chosen view ``(B, T)``.
    """
    B, V = context.batch_shape
    centres = context.centres
    if V > 1:
        pair = torch.cdist(centres, centres)  # (B, V, V)
        scale = pair.sum((-1, -2)) / (V * (V - 1))
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    else:
        scale = torch.ones(B, dtype=centres.dtype, device=centres.device)
    dist = camera_distance(target.w2c.unsqueeze(2), context.w2c.unsqueeze(1), rotation_weight,
                           scale.view(B, 1, 1))  # (B, T, V)
    choice = dist.argmin(-1)
    picked = torch.gather(images, 1, choice.view(*choice.shape, 1, 1, 1).expand(-1, -1, *images.shape[-3:]))
    return _resize(picked, target.height, target.width), choice


def forward_splat(context: Cameras, images: Tensor, depth: Tensor, target: Cameras,
                  fill: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Render targets by forward-splatting every context pixel with its depth.

    Each context pixel centre is lifted with its z-depth, projected into the target and
    dropped into the target pixel that contains it; the nearest point (smallest target
    z-depth) wins. The z-buffer is one ``scatter_reduce("amin")`` over int64 keys
    ``depth_bits << 32 | point_index``: positive float32s order like their bit patterns,
    so the minimum key is the nearest point (ties to the lowest index), and its index
    fetches the colour; no loop over pixels or points.

    Args:
        context: batch shape ``(B, V)``; images ``(B, V, 3, H, W)``; depth ``(B, V, H, W)``
            z-depth (non-positive or non-finite entries are skipped).
        target: batch shape ``(B, T)``, size ``(H_t, W_t)``.
        fill: fill holes from covered neighbours (:func:`fill_holes`) instead of leaving them black.
    Returns:
        image ``(B, T, 3, H_t, W_t)``, coverage ``(B, T, H_t, W_t)`` bool (True where a point
        landed) and z-depth ``(B, T, H_t, W_t)`` of the winning point (0 in holes).
    """
    B, V = context.batch_shape
    T = target.batch_shape[1]
    H, W = depth.shape[-2:]
    Ht, Wt = target.height, target.width
    if images.shape[-2:] != (H, W) or (context.height, context.width) != (H, W):
        raise ValueError(f"images {tuple(images.shape)}, depth {tuple(depth.shape)} and context size "
                         f"{context.height}x{context.width} must agree")
    if V * H * W >= 2**31:
        raise ValueError("forward_splat packs point indices into 32 bits; too many context pixels")
    points = context.unproject(depth).reshape(B, 1, V * H * W, 3)
    colours = images.permute(0, 1, 3, 4, 2).reshape(B, V * H * W, 3)
    src_ok = (depth > 0) & torch.isfinite(depth)
    pix, z = target.project(points.expand(B, T, -1, -1))  # (B, T, N, 2), (B, T, N)
    u = torch.floor(pix[..., 0])
    v = torch.floor(pix[..., 1])
    ok = src_ok.reshape(B, 1, -1) & (z > 0) & torch.isfinite(z) & (u >= 0) & (u < Wt) & (v >= 0) & (v < Ht)
    n_pixels = Ht * Wt
    slot = (v.clamp(0, Ht - 1) * Wt + u.clamp(0, Wt - 1)).long()
    base = torch.arange(B * T, device=depth.device).view(B, T, 1) * n_pixels
    dump = B * T * n_pixels  # one extra slot that collects every rejected point
    slot = torch.where(ok, slot + base, torch.full_like(slot, dump))

    depth_bits = z.to(torch.float32).clamp_min(0).view(torch.int32).to(torch.int64)  # monotone for z >= 0
    point_index = torch.arange(V * H * W, device=depth.device, dtype=torch.int64).view(1, 1, -1)
    key = (depth_bits << 32) | point_index
    empty = torch.iinfo(torch.int64).max
    best = torch.full((dump + 1,), empty, dtype=torch.int64, device=depth.device)
    best.scatter_reduce_(0, slot.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)
    best = best[:dump].view(B, T, n_pixels)

    coverage = best != empty
    winner = torch.where(coverage, best & 0xFFFFFFFF, torch.zeros_like(best))
    colour = torch.gather(colours.unsqueeze(1).expand(B, T, -1, 3), 2, winner.unsqueeze(-1).expand(-1, -1, -1, 3))
    colour = colour * coverage.unsqueeze(-1)
    win_depth = (best >> 32).to(torch.int32).view(torch.float32).to(depth.dtype)
    win_depth = torch.where(coverage, win_depth, torch.zeros_like(win_depth))
    image = colour.view(B, T, Ht, Wt, 3).permute(0, 1, 4, 2, 3).contiguous()
    coverage = coverage.view(B, T, Ht, Wt)
    if fill:
        image = fill_holes(image, coverage)
    return image, coverage, win_depth.view(B, T, Ht, Wt)


def fill_holes(image: Tensor, known: Tensor, max_iterations: int | None = None) -> Tensor:
    """Fill unknown pixels by repeatedly averaging their known 3x3 neighbours.

    ``image`` ``(..., C, H, W)``, ``known`` ``(..., H, W)`` bool. Known pixels are kept; each
    pass grows the known region by one pixel, so ``max(H, W)`` passes (the default) fill
    every hole of an image that has at least one known pixel. Images with none stay as they are.
    """
    *lead, C, H, W = image.shape
    img = image.reshape(-1, C, H, W)
    mask = known.reshape(-1, 1, H, W).to(img.dtype)
    filled = img * mask
    ones = torch.ones(1, 1, 3, 3, dtype=img.dtype, device=img.device)
    for _ in range(max_iterations or max(H, W)):
        if bool(mask.all()):
            break
        total = F.conv2d((filled * mask).reshape(-1, 1, H, W), ones, padding=1).reshape(-1, C, H, W)
        count = F.conv2d(mask, ones, padding=1)
        grow = (mask == 0) & (count > 0)
        filled = torch.where(grow, total / count.clamp_min(1), filled)
        mask = torch.where(grow, torch.ones_like(mask), mask)
    return filled.reshape(*lead, C, H, W)
