"""§3.1 the point set P = {(p_j, b_j, A_j, n_j)}: lifting, the b/A heads, and the PointSet container.

Points are lifted from the predicted full-resolution depth sampled at the centres of the
stride-4 cells (pixel (4j + 2, 4i + 2)), giving M = V·(H/4)·(W/4) points ordered by view,
then row, then column. Each point's backbone feature q_j ∈ R^C gives

    b_j = W_b q_j + c_b ∈ R^C,        A_j = reshape(W_A q_j + c_A) ∈ R^{C×R},

and n_j = (p_j − o_src) / ‖p_j − o_src‖ is the unit direction from its source camera.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from ..cameras import Cameras

__all__ = ["PointSet", "PointHeads", "lift_points", "PER_POINT_FIELDS"]

#: The PointSet fields with one row per point, ``(B, M, ...)``; the others are per view or per scene.
PER_POINT_FIELDS = ("positions", "base", "mats", "dirs", "colors", "confidence", "source_view")

_FORMAT = "pointweave.pointset"
_VERSION = 1


class PointHeads(nn.Module):
    """The two linear layers q_j -> b_j (C) and q_j -> A_j (C × R)."""

    def __init__(self, point_dim: int, rank: int):
        super().__init__()
        self.point_dim = point_dim
        self.rank = rank
        self.base = nn.Linear(point_dim, point_dim)  # b_j
        self.mats = nn.Linear(point_dim, point_dim * rank)  # A_j
        with torch.no_grad():  # start with a small view-dependent part
            self.mats.weight.mul_(0.1)
            self.mats.bias.zero_()

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q ``(B, M, C)`` -> b ``(B, M, C)``, A ``(B, M, C, R)``."""
        b = self.base(q)
        A = self.mats(q).reshape(*q.shape[:-1], self.point_dim, self.rank)
        return b, A


def lift_points(depth_points: Tensor, cameras: Cameras, stride: int) -> tuple[Tensor, Tensor, Tensor]:
    """Lift stride-``stride`` depth samples to world points.

    Args:
        depth_points: ``(B, V, h, w)`` z-depth at the cell centres.
        cameras: context cameras, batch ``(B, V)``, at full resolution.
    Returns:
        positions ``(B, M, 3)``, source directions n ``(B, M, 3)``, source view ``(B, M)`` long.
    """
    B, V, h, w = depth_points.shape
    pts = cameras.to(dtype=torch.float32).unproject(depth_points.float(), stride=stride)  # (B, V, h, w, 3)
    centers = cameras.centres.float()  # (B, V, 3)
    rel = pts - centers[:, :, None, None, :]
    n = rel / torch.sqrt((rel * rel).sum(-1, keepdim=True).clamp_min(1e-30))
    view = torch.arange(V, device=depth_points.device).view(1, V, 1, 1).expand(B, V, h, w)
    return pts.reshape(B, V * h * w, 3), n.reshape(B, V * h * w, 3), view.reshape(B, V * h * w)


@dataclass
class PointSet:
    """The scene as PointWeave renders it.

    Produced by ``PointWeave.encode`` (once per scene) and by the PLY loader
    (:func:`pointweave.ply.load_ply`, the same fields read back); everything else derives one from
    another (:meth:`to`, :meth:`detach`, :meth:`select`, :meth:`take`). One name per field: the
    per-view depth maps are ``depths``, everywhere.

    Attributes (B scenes, V context views of H × W; M = V·(H/4)·(W/4) points as lifted, fewer after an
    adaptive point budget, :mod:`pointweave.model.budget`):
        positions: ``(B, M, 3)`` p_j, in the normalized frame of the context cameras.
        base: ``(B, M, C)`` b_j.
        mats: ``(B, M, C, R)`` A_j.
        dirs: ``(B, M, 3)`` n_j, unit directions from the source camera.
        colors: ``(B, M, 3)`` the source image averaged over the point's 4x4 cell, in [0, 1].
        confidence: ``(B, M)`` max over D of the match probability.
        source_view: ``(B, M)`` long, the context view each point was lifted from.
        images: ``(B, V, 3, H, W)`` context images (for retrieval).
        cameras: context :class:`Cameras`, batch ``(B, V)``.
        depths: ``(B, V, H, W)`` predicted full-resolution context depths.
        near, far: ``(B, V)`` the context views' depth bounds.
        coarse_depths: ``(B, V, H/4, W/4)`` the 1/4-resolution soft-argmax depths (for supervision).
    """

    positions: Tensor
    base: Tensor
    mats: Tensor
    dirs: Tensor
    colors: Tensor
    confidence: Tensor
    source_view: Tensor
    images: Tensor
    cameras: Cameras
    depths: Tensor
    near: Tensor
    far: Tensor
    coarse_depths: Tensor | None = None

    # ------------------------------------------------------------------ basics
    @property
    def batch_size(self) -> int:
        return self.positions.shape[0]

    @property
    def num_points(self) -> int:
        return self.positions.shape[1]

    @property
    def num_views(self) -> int:
        return self.images.shape[1]

    @property
    def device(self) -> torch.device:
        return self.positions.device

    def _map(self, fn) -> PointSet:
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                kw[f.name] = fn(v)
            elif isinstance(v, Cameras):
                kw[f.name] = Cameras(fn(v.K), fn(v.w2c), v.height, v.width)
            else:
                kw[f.name] = v
        return PointSet(**kw)

    def to(self, *args, **kwargs) -> PointSet:
        """Move (and cast floating tensors; ``source_view`` stays long) like ``Tensor.to``."""
        def move(t: Tensor) -> Tensor:
            if t.is_floating_point():
                return t.to(*args, **kwargs)
            # keep integer dtype: only forward the device
            dev = kwargs.get("device")
            for a in args:
                if isinstance(a, (torch.device, str)):
                    dev = a
            return t if dev is None else t.to(dev)

        return self._map(move)

    def detach(self) -> PointSet:
        return self._map(lambda t: t.detach())

    def take(self, index: Tensor) -> PointSet:
        """The points at ``index`` ``(B, M')`` long (per batch element); the per-view fields are shared as they are."""
        def gather(t: Tensor) -> Tensor:
            idx = index.view(*index.shape, *([1] * (t.ndim - 2))).expand(*index.shape, *t.shape[2:])
            return torch.gather(t, 1, idx)

        return dataclasses.replace(self, **{name: gather(getattr(self, name)) for name in PER_POINT_FIELDS})

    def select(self, index) -> PointSet:
        """Batch elements ``index`` (a slice or list), keeping the batch dimension."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return self._map(lambda t: t[index])

    # ------------------------------------------------------------------ save / load
    def state_dict(self) -> dict:
        out: dict = {"format": _FORMAT, "version": _VERSION}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Cameras):
                out[f.name] = {"K": v.K.detach().cpu(), "w2c": v.w2c.detach().cpu(), "height": int(v.height),
                               "width": int(v.width)}
            elif isinstance(v, Tensor):
                out[f.name] = v.detach().cpu()
            else:
                out[f.name] = v
        return out

    @classmethod
    def from_state_dict(cls, data: dict) -> PointSet:
        from ..errors import PointWeaveError

        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise PointWeaveError("not a PointWeave point set (missing format tag)")
        if data.get("version") != _VERSION:
            raise PointWeaveError(f"point set version {data.get('version')} is not supported (expected {_VERSION})")
        kw = {}
        for f in fields(cls):
            if f.name not in data:
                if f.name == "coarse_depths":
                    kw[f.name] = None
                    continue
                raise PointWeaveError(f"point set file lacks field {f.name!r}")
            v = data[f.name]
            if f.name == "cameras":
                v = Cameras(v["K"], v["w2c"], int(v["height"]), int(v["width"]))
            kw[f.name] = v
        return cls(**kw)

    def save(self, path: str | os.PathLike) -> None:
        """Write with ``torch.save`` (tensors on CPU), atomically."""
        from ..atomic import atomic_file

        with atomic_file(path) as tmp:
            torch.save(self.state_dict(), tmp)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location="cpu") -> PointSet:
        """Read a file written by :meth:`save` (``weights_only=True``: no code is executed)."""
        from ..errors import PointWeaveError

        try:
            data = torch.load(path, map_location=map_location, weights_only=True)
        except FileNotFoundError:
            raise PointWeaveError(f"{path}: no such point set file") from None
        except Exception as err:
            raise PointWeaveError(f"{path}: cannot read point set ({type(err).__name__}: {err})") from None
        return cls.from_state_dict(data)
