"""LagerNVS-style pose normalization and the similarity that undoes it.

LagerNVS (``data/normalization.py::normalize_extrinsics``): the first context camera
becomes the identity; the scene scale is 1.35 x the largest distance of any context
camera from camera 0 (targets excluded); every view, targets too, has its
translation divided by that scale. Depths, near and far divide by the same scale.

One guard beyond LagerNVS: when the context cameras barely move against the distance of what they
see (a phone turning on the spot, two near-duplicate video frames), that scale puts every surface
hundreds of units away, far outside the depths the renderer's encodings and cues were trained on
(procedural near 0.3–7). Given the context views' near bounds, the scale then grows until the
nearest context near is :data:`MAX_NORMALIZED_NEAR` (the cameras lie closer together than 1/1.35;
depth from the plane sweep is unchanged, since it scales with the cameras). Measured in the README
("Scale guard").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .cameras import camera_centres
from .errors import DegenerateCamerasError

CAMERA_SCALE_MULTIPLIER = 1.35
MIN_RELATIVE_BASELINE = 1e-3
MAX_NORMALIZED_NEAR = 4.0

__all__ = ["Similarity", "normalize_poses", "CAMERA_SCALE_MULTIPLIER", "MAX_NORMALIZED_NEAR"]


@dataclass
class Similarity:
    """``X_norm = (R @ X_world + t) / scale``: maps the input world to the normalized frame.

    ``R`` ``(3, 3)``, ``t`` ``(3,)``, ``scale`` a positive float (metres per normalized unit).
    """

    R: Tensor
    t: Tensor
    scale: float

    @classmethod
    def identity(cls, dtype=torch.float64) -> Similarity:
        return cls(torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype), 1.0)

    def matrix(self) -> Tensor:
        """``(4, 4)`` homogeneous matrix of world -> normalized."""
        M = torch.eye(4, dtype=self.R.dtype, device=self.R.device)
        M[:3, :3] = self.R / self.scale
        M[:3, 3] = self.t / self.scale
        return M

    def points_to_normalized(self, points: Tensor) -> Tensor:
        """``(..., 3)`` world points -> normalized frame."""
        R, t = self.R.to(points), self.t.to(points)
        return (points @ R.T + t) / self.scale

    def points_to_world(self, points: Tensor) -> Tensor:
        """``(..., 3)`` normalized points -> input world."""
        R, t = self.R.to(points), self.t.to(points)
        return (points * self.scale - t) @ R

    def directions_to_world(self, dirs: Tensor) -> Tensor:
        """Unit directions ``(..., 3)`` in the normalized frame -> input world (rotation only)."""
        return dirs @ self.R.to(dirs)

    def w2c_to_normalized(self, w2c: Tensor) -> Tensor:
        """World-to-camera ``(..., 4, 4)`` of the input world -> of the normalized frame.

        The camera frame is scaled with the world, so the result stays rigid:
        ``R' = R_i R^T``, ``t' = (t_i - R_i R^T t) / scale``.
        """
        R, t = self.R.to(w2c), self.t.to(w2c)
        out = w2c.clone()
        Ri, ti = w2c[..., :3, :3], w2c[..., :3, 3]
        out[..., :3, :3] = Ri @ R.T
        out[..., :3, 3] = (ti - (Ri @ R.T @ t.unsqueeze(-1)).squeeze(-1)) / self.scale
        return out

    def w2c_to_world(self, w2c_norm: Tensor) -> Tensor:
        """Inverse of :meth:`w2c_to_normalized`."""
        R, t = self.R.to(w2c_norm), self.t.to(w2c_norm)
        out = w2c_norm.clone()
        Rn, tn = w2c_norm[..., :3, :3], w2c_norm[..., :3, 3]
        out[..., :3, :3] = Rn @ R
        out[..., :3, 3] = tn * self.scale + (Rn @ t.unsqueeze(-1)).squeeze(-1)
        return out

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist(), "scale": float(self.scale)}

    @classmethod
    def from_dict(cls, data: dict) -> Similarity:
        return cls(torch.tensor(data["R"], dtype=torch.float64), torch.tensor(data["t"], dtype=torch.float64),
                   float(data["scale"]))


def normalize_poses(
    w2c_context: Tensor,
    w2c_targets: Tensor | None = None,
    names: list[str] | None = None,
    context_near: Sequence[float | None] | None = None,
    max_near: float | None = MAX_NORMALIZED_NEAR,
) -> tuple[Tensor, Tensor | None, Similarity]:
    """Normalize context (and target) cameras as LagerNVS does.

    Args:
        w2c_context: ``(V, 4, 4)`` world-to-camera of the context views, view 0 first.
        w2c_targets: optional ``(T, 4, 4)`` target views, transformed alongside.
        names: optional view names, used in error messages (context first, then targets).
        context_near: the context views' near bounds in the input world (None entries: unknown);
            with ``max_near`` they cap the normalized depth (the module docstring's guard).
        max_near: the largest normalized near the guard allows (None: LagerNVS exactly).
    Returns:
        normalized context ``(V, 4, 4)``, normalized targets ``(T, 4, 4)`` or None, and the
        :class:`Similarity` mapping the input world to the normalized frame.
    Raises:
        DegenerateCamerasError: when two context cameras are closer than 1e-3 of the scene
        extent (the scale would divide by ~0).
    """
    if w2c_context.ndim != 3 or w2c_context.shape[0] < 1:
        raise ValueError(f"w2c_context must be (V, 4, 4), got {tuple(w2c_context.shape)}")
    dtype = w2c_context.dtype
    work = w2c_context.to(torch.float64)
    centers = camera_centres(work)
    all_centers = centers if w2c_targets is None else torch.cat(
        [centers, camera_centres(w2c_targets.to(torch.float64))])
    V = work.shape[0]
    names = names or [f"view {i}" for i in range(len(all_centers))]

    R0 = work[0, :3, :3]
    t0 = work[0, :3, 3]
    dist_from_0 = (centers - centers[0]).norm(dim=-1)
    if V == 1:
        scale = 1.0
    else:
        extent = torch.cdist(all_centers, all_centers).max().item()
        pair = torch.cdist(centers, centers).masked_fill(torch.eye(V, dtype=torch.bool), float("inf"))
        closest = pair.min().item()
        if not (extent > 0) or closest <= MIN_RELATIVE_BASELINE * extent:
            i, j = divmod(int(pair.argmin()), V)
            raise DegenerateCamerasError(
                f"context cameras {names[i]!r} and {names[j]!r} are {closest:.3g} apart, less than "
                f"{MIN_RELATIVE_BASELINE:g} of the scene extent ({extent:.3g}); pick context views "
                f"that are farther apart")
        scale = CAMERA_SCALE_MULTIPLIER * dist_from_0.max().item()
    known = [float(n) for n in (context_near or []) if n is not None and math.isfinite(float(n)) and n > 0]
    if max_near is not None and len(known) == V and min(known) / scale > max_near:
        scale = min(known) / max_near
    sim = Similarity(R0.clone(), t0.clone(), scale)
    ctx = sim.w2c_to_normalized(work).to(dtype)
    tgt = None if w2c_targets is None else sim.w2c_to_normalized(w2c_targets.to(torch.float64)).to(
        w2c_targets.dtype)
    return ctx, tgt, sim
