"""§3.1 cost volume: depth candidates in τ, the views each view matches, plane-sweep correlation.

Depths are handled through τ ∈ [0, 1], the candidate coordinate: τ = 0 at ``near`` and 1 at
``far``, affine in log depth (or inverse depth). Soft-argmax in τ equals soft-argmax in that
domain, and every network input/output in τ is independent of the scene's scale.

Shapes: B batch, V views, N neighbour views, F feature channels, D candidates, (h, w) feature size.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ..cameras import Cameras, camera_centres, pixel_grid

__all__ = ["depth_from_tau", "tau_from_depth", "neighbor_views", "plane_sweep_correlation"]


def depth_from_tau(tau: Tensor, near: Tensor, far: Tensor, mode: str) -> Tensor:
    """Candidate coordinate τ ∈ [0, 1] -> z-depth; ``near``/``far`` broadcast against ``tau``."""
    tau = tau.float()
    near = near.float()
    far = far.float()
    if mode == "log":
        # log z = log near + τ (log far − log near)   (ReSplat's log-depth sampling)
        ln, lf = torch.log(near), torch.log(far)
        return torch.exp(ln + tau * (lf - ln))
    if mode == "inverse":
        # 1/z = 1/near + τ (1/far − 1/near)           (DepthSplat's inverse-depth sampling)
        inv = 1.0 / near + tau * (1.0 / far - 1.0 / near)
        return 1.0 / inv
    raise ValueError(f"unknown depth sampling {mode!r}")


def tau_from_depth(depth: Tensor, near: Tensor, far: Tensor, mode: str) -> Tensor:
    """Inverse of :func:`depth_from_tau` (not clamped)."""
    depth = depth.float().clamp_min(1e-30)
    if mode == "log":
        ln, lf = torch.log(near.float()), torch.log(far.float())
        return (torch.log(depth) - ln) / (lf - ln)
    if mode == "inverse":
        inv_n, inv_f = 1.0 / near.float(), 1.0 / far.float()
        return (1.0 / depth - inv_n) / (inv_f - inv_n)
    raise ValueError(f"unknown depth sampling {mode!r}")


def neighbor_views(cameras: Cameras, local_mv_match: int) -> Tensor:
    """For each view, the other views it matches against: ``(B, V, N)`` long.

    All the others when V ≤ local_mv_match + 1; otherwise the ``local_mv_match`` nearest
    camera centres (DepthSplat ``nn_matrix``), ties broken by view index.
    """
    centers = camera_centres(cameras.w2c.double())  # (B, V, 3)
    B, V = centers.shape[:2]
    n = min(V - 1, max(1, local_mv_match))
    dist = torch.cdist(centers, centers)  # (B, V, V)
    eye = torch.eye(V, dtype=torch.bool, device=dist.device)
    dist = dist.masked_fill(eye, float("inf"))
    order = torch.sort(dist, dim=-1, stable=True).indices
    return order[..., :n]


def plane_sweep_correlation(
    feats: Tensor,
    cams: Cameras,
    neighbors: Tensor,
    depths: Tensor,
) -> Tensor:
    """Plane-sweep correlation averaged over the neighbour views (DepthSplat's cost volume).

    Args:
        feats: ``(B, V, F, h, w)`` features at the resolution of ``cams``.
        cams: cameras at feature resolution, batch ``(B, V)`` (pixel intrinsics).
        neighbors: ``(B, V, N)`` views to match against.
        depths: ``(B, V, D)`` candidate z-depths per view.
    Returns:
        ``(B, V, D, h, w)``: ``mean_n <f_i, warp_n(f_n, z_k)> / sqrt(F)``.
    """
    B, V, C, h, w = feats.shape
    N = neighbors.shape[-1]
    D = depths.shape[-1]
    dev = feats.device
    feats32 = feats.float()
    bidx = torch.arange(B, device=dev)[:, None, None]
    with torch.no_grad():
        K = cams.K.double()
        w2c = cams.w2c.double()
        grid = pixel_grid(h, w, device=dev, dtype=torch.float64).reshape(-1, 2)  # (hw, 2)
        homog = torch.cat([grid, torch.ones_like(grid[:, :1])], dim=-1)  # (hw, 3)
        rays_cam = homog @ torch.linalg.inv(K).transpose(-1, -2)  # (B, V, hw, 3), z = 1
        # relative pose ref -> neighbour: w2c_n @ c2w_i
        c2w = torch.linalg.inv(w2c)
        rel = w2c[bidx, neighbors] @ c2w[:, :, None]  # (B, V, N, 4, 4)
        Rr, tr = rel[..., :3, :3], rel[..., :3, 3]
        Kn = K[bidx, neighbors]  # (B, V, N, 3, 3)
        # X_n = R (ray · z) + t  for every candidate z
        rot = rays_cam[:, :, None] @ Rr.transpose(-1, -2)  # (B, V, N, hw, 3)
        pts = rot[:, :, :, None] * depths.double()[:, :, None, :, None, None] + tr[:, :, :, None, None, :]
        uvw = pts @ Kn[:, :, :, None].transpose(-1, -2)  # (B, V, N, D, hw, 3)
        z = uvw[..., 2]
        ok = z > 1e-6
        uv = uvw[..., :2] / torch.where(ok, z, torch.ones_like(z)).unsqueeze(-1)
        gx = 2 * uv[..., 0] / w - 1
        gy = 2 * uv[..., 1] / h - 1
        norm_grid = torch.stack([gx, gy], dim=-1)
        norm_grid = torch.where(ok.unsqueeze(-1) & norm_grid.isfinite(), norm_grid,
                                torch.full_like(norm_grid, -2.0)).clamp(-2.0, 2.0)
        norm_grid = norm_grid.float().reshape(B * V * N, D * h, w, 2)
    src = feats32[bidx, neighbors].reshape(B * V * N, C, h, w)
    warped = F.grid_sample(src, norm_grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.reshape(B, V, N, C, D, h, w)
    corr = (feats32[:, :, None, :, None] * warped).sum(3) / math.sqrt(C)  # (B, V, N, D, h, w)
    return corr.mean(2)

