"""PointSet -> 3D Gaussians -> an INRIA 3D Gaussian Splatting ``.ply`` or an antimatter15 ``.splat``.

Each featured point p_j becomes one Gaussian, in the Scene's input world (the
:class:`~pointweave.normalize.Similarity` maps it back from the normalized frame):

* centre: p_j in the world;
* colour: the point's colour (its source image averaged over its cell), degree-0 SH only;
* shape: a disc facing its source camera. Its two in-plane axes are the point's pixel footprint
  at its source depth, ``footprint · stride · spacing · depth / focal`` (``spacing``: the grid
  distance, in cells, to the nearest kept point of the same view, 1 unless the point budget thinned
  the region), its axis along the source ray ``n_j`` is ``thickness`` times that; scales multiply
  by the similarity's scale;
* opacity: the match confidence mapped linearly onto ``opacity_range``,
  ``lo + (hi − lo) · min(1, confidence / confidence_full)``; the range starts above zero so that a
  point whose match was unsure still shows.

Gaussians with a non-finite value or an opacity below 1/255 are dropped (as the nerfstudio and
gsplat exporters do).

``.ply``: one binary little-endian ``vertex`` element of float32 properties, in the order of
:data:`PLY_PROPERTIES`: zero normals, ``f_dc = (rgb − 0.5) / C0``, logit opacity, log scales and
a unit quaternion, scalar first. ``.splat``: 32 bytes a Gaussian, position f32×3, linear scale
f32×3, RGBA u8×4, quaternion u8×4 (``q·128 + 128``, w first), sorted by descending
``scale_0·scale_1·scale_2 · opacity`` like antimatter15's converter.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from .atomic import atomic_file, check_output
from .errors import PointWeaveError
from .model.points import PointSet
from .normalize import Similarity

__all__ = ["PLY_PROPERTIES", "SH_C0", "SPLAT_DTYPE", "SplatExportError", "SplatFormat", "SplatOptions", "Splats",
           "save_splats", "splat_format", "splats_from_points", "ply_header", "splat_records"]

SH_C0 = 0.28209479177387814
PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
SPLAT_DTYPE = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)),
                        ("rot", "u1", (4,))])
SplatFormat = Literal["ply", "splat"]
_SUFFIXES: dict[str, SplatFormat] = {".ply": "ply", ".splat": "splat"}
_MIN_OPACITY = 1.0 / 255.0


class SplatExportError(PointWeaveError):
    """A splat export that cannot be written: a bad suffix, an empty or unusable point set."""


@dataclass
class SplatOptions:
    """How points become Gaussians (see the module docstring).

    Attributes:
        footprint: in-plane scale, as a multiple of the point's cell size at its depth.
        thickness: scale along the source ray, as a multiple of the in-plane scale.
        opacity_range: ``(lo, hi)``: the opacity of confidence 0 and of confidence ``confidence_full``.
        confidence_full: the confidence from which a point is as opaque as ``hi`` (the largest match
            probability over the depth candidates rarely nears 1 even where the match is right).
        stride: the pixel grid the points were lifted on (the model's ``cfg.stride``).
    """

    footprint: float = 0.6
    thickness: float = 0.1
    opacity_range: tuple[float, float] = (0.05, 0.99)
    confidence_full: float = 1.0
    stride: int = 4

    def __post_init__(self) -> None:
        lo, hi = self.opacity_range
        if not (0.0 < lo <= hi < 1.0):
            raise ValueError(f"opacity_range must satisfy 0 < lo <= hi < 1, got {self.opacity_range}")
        if not (self.footprint > 0 and self.thickness > 0 and self.stride > 0):
            raise ValueError("footprint, thickness and stride must be positive")
        if not 0.0 < self.confidence_full <= 1.0:
            raise ValueError(f"confidence_full must be in (0, 1], got {self.confidence_full}")


@dataclass
class Splats:
    """N Gaussians in linear form, float32 numpy arrays.

    Attributes:
        positions: ``(N, 3)`` centres.
        scales: ``(N, 3)`` standard deviations along the rotation's axes (linear, not logs).
        rotations: ``(N, 4)`` unit quaternions ``(w, x, y, z)``.
        colors: ``(N, 3)`` RGB in [0, 1].
        opacities: ``(N,)`` in (0, 1).
        dropped: how many points were left out (non-finite, or opacity below 1/255).
    """

    positions: np.ndarray
    scales: np.ndarray
    rotations: np.ndarray
    colors: np.ndarray
    opacities: np.ndarray
    dropped: int = 0

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def covariances(self) -> np.ndarray:
        """``(N, 3, 3)`` ``R · diag(s)² · Rᵀ``."""
        R = quaternion_to_matrix(self.rotations.astype(np.float64))
        return (R * (self.scales.astype(np.float64) ** 2)[:, None, :]) @ np.swapaxes(R, 1, 2)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(N, 4)`` quaternions ``(w, x, y, z)`` (normalised here) -> ``(N, 3, 3)`` rotations."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _z_to(n: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit vectors -> ``(N, 4)`` unit quaternions rotating +z onto ``±n``.

    A Gaussian is symmetric under flipping an axis, so ``n`` is flipped into the z ≥ 0 half first:
    the half-way formula ``(1 + z·n, z × n)`` is then well conditioned everywhere.
    """
    n = np.where(n[:, 2:3] < 0, -n, n)
    q = np.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _grid_spacing(cell: torch.Tensor, view: torch.Tensor, h: int, w: int, max_step: int = 4) -> torch.Tensor:
    """Each point's distance, in cells, to the nearest other point of its view along the grid axes.

    ``cell`` ``(N, 2)`` (column, row) on the ``h × w`` lifting grid, ``view`` ``(N,)`` -> ``(N,)`` float in
    ``1 .. max_step``. The point budget thins flat regions to every second cell, so a point's disc must
    cover its actual neighbourhood, not one cell; an isolated point (its neighbours merged into another
    view's points, or dropped) keeps one cell.
    """
    N = cell.shape[0]
    V = int(view.max()) + 1 if N else 0
    j, i = cell[:, 0].clamp(0, w - 1), cell[:, 1].clamp(0, h - 1)
    occupied = torch.zeros(V, h + 2 * max_step, w + 2 * max_step, dtype=torch.bool)
    occupied[view, i + max_step, j + max_step] = True
    spacing = torch.ones(N, dtype=torch.float64)
    found = torch.zeros(N, dtype=torch.bool)
    for k in range(1, max_step + 1):
        near = torch.zeros(N, dtype=torch.bool)
        for di, dj in ((k, 0), (-k, 0), (0, k), (0, -k)):
            near |= occupied[view, i + max_step + di, j + max_step + dj]
        spacing[near & ~found] = float(k)
        found |= near
    return spacing


def splats_from_points(points: PointSet, similarity: Similarity | None = None,
                       options: SplatOptions | None = None) -> Splats:
    """One scene's points (batch 1) -> :class:`Splats` in the world of ``similarity`` (None: identity)."""
    options = options or SplatOptions()
    if points.batch_size != 1:
        raise SplatExportError(f"a splat file holds one scene, the point set has batch {points.batch_size}; "
                               "export points.select(b) per scene")
    similarity = similarity or Similarity.identity()
    pos_n = points.positions[0].detach().cpu().double()  # (N, 3) normalized frame
    dirs_n = points.dirs[0].detach().cpu().double()
    view = points.source_view[0].detach().cpu().long()
    cams = points.cameras
    w2c = cams.w2c[0].detach().cpu().double()[view]  # (N, 4, 4) each point's source camera
    K = cams.K[0].detach().cpu().double()[view]
    depth = (w2c[:, :3, :3] @ pos_n[:, :, None]).squeeze(-1)[:, 2] + w2c[:, 2, 3]  # source z-depth
    focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1])
    uv = (K @ (w2c[:, :3, :3] @ pos_n[:, :, None] + w2c[:, :3, 3:4])).squeeze(-1)
    cell = torch.floor(uv[:, :2] / uv[:, 2:3].clamp_min(1e-12) / options.stride).long()  # (N, 2) (j, i)
    spacing = _grid_spacing(cell, view, cams.height // options.stride, cams.width // options.stride)
    side = options.footprint * options.stride * spacing * depth.abs() / focal * similarity.scale  # world units

    positions = similarity.points_to_world(pos_n).numpy()
    side = side.numpy()
    scales = np.stack([side, side, side * options.thickness], -1)
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero or NaN direction is dropped below
        dirs = similarity.directions_to_world(dirs_n).numpy()
        rotations = _z_to(dirs / np.linalg.norm(dirs, axis=-1, keepdims=True))
    colors = points.colors[0].detach().cpu().double().clamp(0, 1).numpy()
    conf = points.confidence[0].detach().cpu().double().numpy()
    lo, hi = options.opacity_range
    opacities = lo + (hi - lo) * np.clip(conf / options.confidence_full, 0.0, 1.0)

    keep = (np.isfinite(positions).all(-1) & np.isfinite(scales).all(-1) & (scales > 0).all(-1)
            & np.isfinite(rotations).all(-1) & np.isfinite(colors).all(-1) & np.isfinite(conf)
            & (opacities >= _MIN_OPACITY))
    f32 = np.float32
    return Splats(positions[keep].astype(f32), scales[keep].astype(f32), rotations[keep].astype(f32),
                  colors[keep].astype(f32), opacities[keep].astype(f32), dropped=int((~keep).sum()))


def splat_format(path: str | os.PathLike) -> SplatFormat:
    """``.ply`` or ``.splat`` from the path's suffix; anything else is a :class:`SplatExportError`."""
    path = Path(path)
    fmt = _SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise SplatExportError(f"{path}: the splat file must end in .ply (3D Gaussian Splatting) or .splat "
                               f"(antimatter15), not {path.suffix or 'no suffix'!r}")
    return fmt


def ply_header(count: int) -> str:
    """The PLY header text for ``count`` Gaussians (ends with ``end_header\\n``)."""
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {count}"]
    lines += [f"property float {name}" for name in PLY_PROPERTIES]
    return "\n".join(lines + ["end_header"]) + "\n"


def _logit(p: np.ndarray) -> np.ndarray:
    p = p.astype(np.float64)
    return np.log(p) - np.log1p(-p)


def ply_body(splats: Splats) -> np.ndarray:
    """``(N, 17)`` float32 rows in :data:`PLY_PROPERTIES` order."""
    N = len(splats)
    rot = splats.rotations.astype(np.float64)
    rot = rot / np.linalg.norm(rot, axis=-1, keepdims=True)
    columns = [splats.positions.astype(np.float64), np.zeros((N, 3)),
               (splats.colors.astype(np.float64) - 0.5) / SH_C0, _logit(splats.opacities)[:, None],
               np.log(splats.scales.astype(np.float64)), rot]
    return np.concatenate(columns, -1).astype("<f4")


def splat_records(splats: Splats) -> np.ndarray:
    """``(N,)`` :data:`SPLAT_DTYPE` records, sorted by descending volume · opacity."""
    order = np.argsort(-(np.prod(splats.scales.astype(np.float64), -1) * splats.opacities), kind="stable")
    rec = np.zeros(len(splats), SPLAT_DTYPE)
    rec["position"] = splats.positions[order]
    rec["scale"] = splats.scales[order]
    rgba = np.concatenate([splats.colors[order], splats.opacities[order, None]], -1)
    rec["rgba"] = np.clip(np.round(rgba * 255.0), 0, 255).astype(np.uint8)
    rot = splats.rotations[order].astype(np.float64)
    rot = rot / np.linalg.norm(rot, axis=-1, keepdims=True)
    rec["rot"] = np.clip(np.round(rot * 128.0 + 128.0), 0, 255).astype(np.uint8)
    return rec


def save_splats(splats: Splats, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``splats`` as ``.ply`` or ``.splat`` (by suffix), atomically; returns the path."""
    path = Path(path)
    fmt = splat_format(path)
    if len(splats) == 0:
        raise SplatExportError(f"{path}: no Gaussians to write ({splats.dropped} dropped as non-finite or "
                               "transparent); check the input photos")
    check_output(path, overwrite)
    with atomic_file(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            if fmt == "ply":
                fh.write(ply_header(len(splats)).encode("ascii"))
                fh.write(np.ascontiguousarray(ply_body(splats)).tobytes())
            else:
                fh.write(splat_records(splats).tobytes())
    return path
