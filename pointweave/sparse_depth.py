"""Sparse SfM points as a depth reference: per-view robust scale/shift alignment.

The backbone's depth is right up to the scale the normalization and the cost volume's range
allow; where a Scene carries SfM points (with the views that observe them), each context view's
predicted depth can be pulled onto them by one scale ``s`` and shift ``t`` per view,
``z' = s·z + t``, fitted robustly (a point seen by the view but mis-triangulated, or an occluder
the sparse track passes behind, must not drag the fit). The points of that view then move along
their own rays, so their pixel in the source view, and hence everything the view retrieves, is
unchanged.

The fit minimises relative residuals ``(s·z + t − z_sfm) / z_sfm`` (depth error matters
relative to distance) by iteratively reweighted least squares with Tukey's biweight on a
MAD-scaled residual, from the median-ratio scale as the start. With fewer than
``min_points_shift`` points only the scale is fitted; with fewer than ``min_points`` the view is
left alone. A shift that would make any predicted depth non-positive falls back to scale only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["DepthFit", "fit_scale_shift", "sample_depth", "align_point_set", "rasterize_sparse_depth"]


@dataclass(frozen=True)
class DepthFit:
    """One view's fit ``z' = scale·z + shift``; ``inliers`` is the share of points the fit kept."""

    scale: float = 1.0
    shift: float = 0.0
    inliers: float = 0.0
    num_points: int = 0

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and self.shift == 0.0


def _tukey(residual: Tensor, c: float) -> Tensor:
    u = (residual / c).clamp(-1.0, 1.0)
    return (1.0 - u * u) ** 2


def fit_scale_shift(pred: Tensor, target: Tensor, min_points: int = 3, min_points_shift: int = 8,
                    iterations: int = 20, tukey_c: float = 4.685) -> DepthFit:
    """Robust ``target ≈ scale·pred + shift`` for positive depths ``pred``, ``target`` ``(N,)``.

    Non-finite or non-positive pairs are ignored. Exact (to float64 rounding) on noiseless data;
    a share of gross outliers well below one half does not move it.
    """
    pred = pred.detach().double().flatten()
    target = target.detach().double().flatten()
    ok = torch.isfinite(pred) & torch.isfinite(target) & (pred > 0) & (target > 0)
    pred, target = pred[ok], target[ok]
    n = int(pred.numel())
    if n < min_points:
        return DepthFit(num_points=n)
    scale = float(torch.median(target / pred))
    if n < min_points_shift:
        return DepthFit(scale=scale, shift=0.0, inliers=1.0, num_points=n)
    inv = 1.0 / target  # relative residuals: divide each equation by the reference depth
    a = torch.stack([pred * inv, inv], dim=1)  # (N, 2) @ [s, t] ≈ 1
    b = torch.ones_like(pred)
    params = torch.tensor([scale, 0.0], dtype=torch.float64)
    weights = torch.ones_like(pred)
    for _ in range(iterations):
        residual = a @ params - b
        mad = torch.median(residual.abs()) / 0.6745
        sigma = max(float(mad), 1e-9)
        weights = _tukey(residual, tukey_c * sigma)
        if float(weights.sum()) < 2:
            break
        sw = weights.sqrt().unsqueeze(1)
        solution = torch.linalg.lstsq(a * sw, (b * sw.squeeze(1)).unsqueeze(1)).solution.squeeze(1)
        if not bool(torch.isfinite(solution).all()):
            break
        converged = bool(torch.allclose(solution, params, rtol=1e-12, atol=1e-14))
        params = solution
        if converged:
            break
    scale, shift = float(params[0]), float(params[1])
    inliers = float((weights > 0).double().mean())
    if scale <= 0 or scale * float(pred.min()) + shift <= 0:
        # a shift that flips the nearest depth is extrapolation, not alignment: scale only
        scale = float(torch.median(target / pred))
        shift = 0.0
    return DepthFit(scale=scale, shift=shift, inliers=inliers, num_points=n)


def sample_depth(depth: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of a depth map ``(H, W)`` at pixels ``uv`` ``(N, 2)`` (pixel centres at +0.5)."""
    H, W = depth.shape
    grid = torch.stack([2 * uv[:, 0] / W - 1, 2 * uv[:, 1] / H - 1], dim=-1).view(1, 1, -1, 2)
    return F.grid_sample(depth.view(1, 1, H, W).float(), grid.float(), mode="bilinear",
                         align_corners=False).view(-1)


def rasterize_sparse_depth(points: Tensor, K: Tensor, w2c: Tensor, height: int, width: int) -> Tensor:
    """The z-depth of ``points`` ``(P, 3)`` in the camera ``K`` ``(3, 3)``, ``w2c`` ``(4, 4)`` as a
    ``(height, width)`` map, 0 where no point falls (the backbone's sparse-depth input).

    Each point lands in the pixel holding its projection; where several do, the nearest is kept
    (the one the view sees). Points behind the camera, outside the image or non-finite are dropped.
    """
    out = torch.zeros(height * width, dtype=torch.float32)
    if points.numel() == 0:
        return out.view(height, width)
    pts = points.double()
    cam = pts @ w2c[:3, :3].double().T + w2c[:3, 3].double()
    z = cam[:, 2]
    uvw = cam @ K.double().T
    with torch.no_grad():
        u = torch.floor(uvw[:, 0] / z)
        v = torch.floor(uvw[:, 1] / z)
    ok = torch.isfinite(u) & torch.isfinite(v) & (z > 1e-9) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    if not bool(ok.any()):
        return out.view(height, width)
    idx = (v[ok] * width + u[ok]).long()
    nearest = torch.full((height * width,), float("inf"), dtype=torch.float64)
    nearest.scatter_reduce_(0, idx, z[ok], reduce="amin")
    hit = torch.isfinite(nearest)
    out[hit] = nearest[hit].float()
    return out.view(height, width)


def _view_fit(points, b: int, v: int, sparse: Tensor, **fit_kwargs) -> DepthFit:
    cams = points.cameras
    K, w2c = cams.K[b, v].float(), cams.w2c[b, v].float()
    R, t = w2c[:3, :3], w2c[:3, 3]
    cam = sparse.float() @ R.T + t
    z = cam[:, 2]
    H, W = points.depths.shape[-2:]
    front = z > 1e-6
    uvw = cam[front] @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    if int(inside.sum()) == 0:
        return DepthFit()
    pred = sample_depth(points.depths[b, v], uv[inside])
    return fit_scale_shift(pred, z[front][inside], **fit_kwargs)


def align_point_set(points, sparse_points: Sequence[Sequence[Tensor | None]], **fit_kwargs):
    """A copy of ``points`` (a :class:`~pointweave.model.points.PointSet`) with each context view's
    depth pulled onto the SfM points it observes.

    Args:
        points: from ``PointWeave.encode``; its cameras batch ``(B, V)``.
        sparse_points: ``[b][v]`` the ``(P, 3)`` SfM points (in the point set's normalized frame)
            observed by context view ``v`` of batch item ``b``, or None / empty for none.
    Returns:
        ``(aligned PointSet, fits)`` with ``fits[b][v]`` the :class:`DepthFit` applied.
    """
    B, V = points.depths.shape[:2]
    positions = points.positions.clone()
    depths = points.depths.clone()
    coarse = points.coarse_depths.clone() if points.coarse_depths is not None else None
    centers = points.cameras.centres.float()  # (B, V, 3)
    fits: list[list[DepthFit]] = []
    for b in range(B):
        row = []
        for v in range(V):
            sparse = sparse_points[b][v] if b < len(sparse_points) and v < len(sparse_points[b]) else None
            fit = DepthFit() if sparse is None or len(sparse) == 0 else _view_fit(points, b, v, sparse, **fit_kwargs)
            row.append(fit)
            if fit.is_identity:
                continue
            mine = points.source_view[b] == v
            w2c = points.cameras.w2c[b, v].float()
            rel = positions[b, mine] - centers[b, v]
            z = rel @ w2c[2, :3]  # z-depth of each point in its source view
            factor = (fit.scale * z + fit.shift) / z.clamp_min(1e-12)
            positions[b, mine] = centers[b, v] + rel * factor.unsqueeze(-1)
            depths[b, v] = fit.scale * depths[b, v] + fit.shift
            if coarse is not None:
                coarse[b, v] = fit.scale * coarse[b, v] + fit.shift
        fits.append(row)
    aligned = replace(points, positions=positions, depths=depths, coarse_depths=coarse)
    return aligned, fits
