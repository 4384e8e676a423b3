"""§3.3 context retrieval: colours looked up in the context images at the estimated surface point.

For each ray, x_i = o_i + d̂_i d_i is projected into context view c (the first and the last,
V_c = 2), giving per view

* the colour bilinearly sampled at π_c(x_i) (3 channels),
* a validity mask: in front of the camera and inside the image (1 channel); with ``ramp`` > 0 it
  rises linearly from 0 at the image border to 1 at ``ramp`` × the shorter side inside, and the
  colour and occlusion are scaled by it, so W has no step where a view's footprint ends,
* an occlusion signal: log z_c(x_i) − log D_c(π_c(x_i)), the point's log z-depth in view c
  minus the predicted log depth there (bilinear in log depth), clamped to ±``clip``;
  positive means x_i lies behind the visible surface (1 channel),

stacked into W with 5·V_c = 10 channels. Invalid samples give zero colour and occlusion.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..cameras import Cameras

__all__ = ["retrieve_context", "retrieval_views"]


def retrieval_views(num_views: int, count: int = 2) -> list[int]:
    """The context views used for retrieval: the first and the last (V_c = 2)."""
    if count == 1 or num_views == 1:
        return [0]
    if count != 2:
        raise ValueError("the paper retrieves from V_c = 2 views (first and last)")
    return [0, num_views - 1]


def retrieve_context(
    x: Tensor,
    images: Tensor,
    cameras: Cameras,
    log_depths: Tensor,
    views: list[int],
    clip: float = 5.0,
    eps: float = 1e-6,
    ramp: float = 0.0,
) -> Tensor:
    """Context colours and visibility at world points.

    Args:
        x: ``(B, n, 3)`` world points x_i.
        images: ``(B, V, 3, H, W)`` context images.
        cameras: context cameras, batch ``(B, V)``.
        log_depths: ``(B, V, 1, H, W)`` log of the predicted full-resolution context depths.
        views: context view indices to sample (V_c of them).
        ramp: validity ramp width as a fraction of ``min(H, W)`` (0: the hard 0/1 mask).
    Returns:
        ``(B, n, 5·V_c)``: per view [r, g, b, valid, occlusion].
    """
    B, n, _ = x.shape
    H, W = images.shape[-2:]
    out = []
    with torch.autocast(device_type=x.device.type, enabled=False):
        x = x.float()
        for c in views:
            K = cameras.K[:, c].float()
            w2c = cameras.w2c[:, c].float()
            R, t = w2c[:, :3, :3], w2c[:, :3, 3]
            # x_cam = R x + t and π_c, written elementwise (a K = 3 matmul rounds differently with the
            # number of rows, and the result must not depend on the chunking)
            cam = (x.unsqueeze(-2) * R.unsqueeze(1)).sum(-1) + t.unsqueeze(1)  # (B, n, 3)
            z = cam[..., 2]
            front = z > eps
            zs = torch.where(front, z, torch.ones_like(z))
            fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
            sk, cx, cy = K[:, 0, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
            u = (fx * cam[..., 0] + sk * cam[..., 1]) / zs + cx
            v = fy * cam[..., 1] / zs + cy
            inside = front & (u >= 0) & (u <= W) & (v >= 0) & (v <= H) & torch.isfinite(u) & torch.isfinite(v)
            gx = torch.where(inside, 2 * u / W - 1, torch.zeros_like(u))
            gy = torch.where(inside, 2 * v / H - 1, torch.zeros_like(v))
            grid = torch.stack([gx, gy], dim=-1).unsqueeze(1)  # (B, 1, n, 2)
            rgb = F.grid_sample(images[:, c].float(), grid, mode="bilinear", padding_mode="border",
                                align_corners=False)[:, :, 0].transpose(1, 2)  # (B, n, 3)
            logd = F.grid_sample(log_depths[:, c].float(), grid, mode="bilinear", padding_mode="border",
                                 align_corners=False)[:, 0, 0]  # (B, n)
            occ = (torch.log(zs.clamp_min(eps)) - logd).clamp(-clip, clip)
            m = inside.float()
            if ramp > 0:
                edge = torch.minimum(torch.minimum(u, W - u), torch.minimum(v, H - v))
                m = m * torch.where(inside, edge / (ramp * min(H, W)), torch.zeros_like(edge)).clamp(0.0, 1.0)
            out += [rgb * m.unsqueeze(-1), m.unsqueeze(-1), (occ * m).unsqueeze(-1)]
    return torch.cat(out, dim=-1)
