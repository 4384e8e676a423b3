"""Points that agree across views: drop a point another context view's depth contradicts (MVS fusion's test).

A point lifted from view i is *contradicted* by view j when j sees its pixel (in front of j, inside j's image)
and the point lies in front of the surface j sees there by more than ``tolerance`` in log depth:
``log z_j(p) < log D̃_j(π_j(p)) − tolerance``. j looks through that spot to something farther, so the point is
free space in j. A point behind j's surface is occluded in j, which proves nothing, and is kept. ``D̃_j`` is
j's depth map eroded (a minimum over ``window × window`` pixels), so a foreground point at a silhouette,
whose pixel in j may land a pixel or two off the object, is not dropped for seeing the background.

Where two views put one surface at two depths, the nearer copy is free space in the other view and goes;
the render then draws the surface once (the other view's points and the background slot fill in). A
point set with one view, a point whose every other view is out of sight, or a batch element whose every
point would go, is left as it is.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..options import AgreementConfig
from .budget import take_mask
from .points import PointSet

__all__ = ["AgreementConfig", "contradicted", "drop_contradicted"]


def contradicted(points: PointSet, cfg: AgreementConfig | None = None) -> Tensor:
    """``(B, M)`` long: how many other context views contradict each point (see the module docstring);
    ``cfg`` None: the defaults."""
    cfg = cfg or AgreementConfig()
    B, V, H, W = points.depths.shape
    counts = torch.zeros(points.positions.shape[:2], dtype=torch.long, device=points.device)
    if V < 2:
        return counts
    r = cfg.window // 2
    log_depth = points.depths.float().clamp_min(1e-12).log().flatten(0, 1)[:, None]  # (B·V, 1, H, W)
    eroded = -F.max_pool2d(-log_depth, cfg.window, stride=1, padding=r).view(B, V, 1, H, W)
    pos = points.positions.float()
    for j in range(V):
        K = points.cameras.K[:, j].float()
        w2c = points.cameras.w2c[:, j].float()
        cam = (pos.unsqueeze(-2) * w2c[:, None, :3, :3]).sum(-1) + w2c[:, None, :3, 3]  # (B, M, 3)
        z = cam[..., 2]
        front = z > 1e-9
        zs = torch.where(front, z, torch.ones_like(z))
        u = (K[:, 0, 0, None] * cam[..., 0] + K[:, 0, 1, None] * cam[..., 1]) / zs + K[:, 0, 2, None]
        v = K[:, 1, 1, None] * cam[..., 1] / zs + K[:, 1, 2, None]
        inside = front & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
        grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], dim=-1).nan_to_num(0.0).clamp(-1, 1).unsqueeze(1)
        surface = F.grid_sample(eroded[:, j], grid, mode="nearest", padding_mode="border",
                                align_corners=False)[:, 0, 0]  # (B, M)
        free = inside & (torch.log(zs) < surface - cfg.tolerance) & (points.source_view != j)
        counts += free.long()
    return counts


def drop_contradicted(points: PointSet, cfg: AgreementConfig | None = None) -> tuple[PointSet, float]:
    """``points`` without those contradicted by at least ``cfg.min_views`` other views, and the share dropped.

    A batch element whose every point is contradicted keeps them all; batch elements keep equal counts
    (:func:`~pointweave.model.budget.take_mask` tops the others up)."""
    cfg = cfg or AgreementConfig()
    keep = contradicted(points, cfg) < cfg.min_views
    none_left = ~keep.any(1, keepdim=True)
    keep = keep | none_left
    dropped = 1.0 - float(keep.float().mean())
    return take_mask(points, keep), dropped
