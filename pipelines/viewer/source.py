"""What the viewer shows: a Scene (photos, video, dataset or Scene folder, ingested and encoded as the
fly-through does) or a featured PLY (its one point set), reduced to what the page needs."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from pipelines.render.context_choice import PointSetCache, scene_depth

__all__ = ["ViewerSource", "load_source", "splat_arrays", "thumbnail"]

THUMB_WIDTH = 96


def thumbnail(image: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    """``(H, W, 3)`` float [0, 1] or uint8 → uint8 ``width`` pixels wide (for the frusta)."""
    img = image if image.dtype == np.uint8 else (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w = img.shape[:2]
    height = max(1, int(round(h * width / w)))
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


@dataclass
class ViewerSource:
    """The loaded input, in the viewer's frame (the fly-through's path frame: ``similarity`` of the
    covering context set, or the PLY's normalized frame).

    Attributes:
        kind: ``"scene"`` or ``"ply"``.
        path: the Scene folder or the PLY (what the Render button renders from).
        scene: the Scene (None for a PLY).
        model, info: the model and its :class:`~pointweave.pretrained.ModelInfo`.
        similarity: world → viewer frame.
        encode_size: ``(H, W)`` context views are encoded at.
        capture_w2c: ``(N, 4, 4)`` capture (PLY: context) cameras; ``capture_fov``/``capture_aspect`` theirs.
        names, thumbs: the views' names and thumbnails.
        cloud_xyz, cloud_rgb: the featured points (positions, colours in [0, 1]).
        depth: typical scene depth.
        cache: the encode cache shared by every live render.
        preset_points: the covering set already encoded (put in the cache).
        fixed_points: a PLY's ``(PointSet, Similarity)``.
        cfg: the :class:`~pipelines.render.config.FlythroughConfig` it was loaded with.
    """

    kind: str
    path: Path
    scene: Any
    model: Any
    info: Any
    similarity: Any
    encode_size: tuple[int, int]
    capture_w2c: Tensor
    capture_fov: np.ndarray
    capture_aspect: np.ndarray
    names: list[str]
    thumbs: list[np.ndarray]
    cloud_xyz: np.ndarray
    cloud_rgb: np.ndarray
    depth: float
    cache: PointSetCache
    cfg: Any
    preset_points: dict = field(default_factory=dict)
    fixed_points: tuple | None = None

    def point_set(self):
        """The encoded :class:`~pointweave.model.points.PointSet` the featured points come from (the covering
        set, or the PLY's), in the viewer's frame; None when there is none."""
        if self.fixed_points is not None and self.fixed_points[0] is not None:
            return self.fixed_points[0]
        for points, _ in (self.preset_points or {}).values():
            return points
        return None


def _fov_aspect(K: np.ndarray, H: int, W: int) -> tuple[float, float]:
    return float(2.0 * np.arctan(H / (2.0 * K[1, 1]))), W / H


def load_source(source: str | os.PathLike, cfg, scene_dir: Path) -> ViewerSource:
    """Load ``source`` (photos, a video, a dataset, a Scene folder or a featured ``.ply``) for the viewer.
    Errors are the fly-through's one-line :class:`~pointweave.errors.PointWeaveError` s."""
    path = Path(source)
    if path.suffix.lower() == ".ply":
        return _load_ply(path, cfg)
    return _load_scene(path, cfg, scene_dir)


def _load_scene(path: Path, cfg, scene_dir: Path) -> ViewerSource:
    from pipelines.render.inputs import encode_input, resolve_device
    from pipelines.render.path_cameras import scene_cameras
    from pipelines.render.report import new_stages

    enc = encode_input(path, cfg, scene_dir, new_stages(), encode=True)
    scene = enc.scene
    key_w2c, _ = scene_cameras(scene, enc.similarity, enc.encode_size)
    scale = enc.similarity.scale
    near = np.array([np.nan if v.near is None else v.near / scale for v in scene.views])
    far = np.array([np.nan if v.far is None else v.far / scale for v in scene.views])
    fov, aspect, thumbs = [], [], []
    for i, v in enumerate(scene.views):
        f, a = _fov_aspect(np.asarray(v.K), v.height, v.width)
        fov.append(f)
        aspect.append(a)
        thumbs.append(thumbnail(scene.load_image(i)))
    pts = enc.points
    xyz = pts.positions[0].detach().float().cpu().numpy()
    rgb = pts.colors[0].detach().float().cpu().numpy()
    cache = PointSetCache(cfg.memory_budget_mb * 2**20)
    resolve_device(cfg.device)
    return ViewerSource("scene", Path(scene.root), scene, enc.model, enc.info, enc.similarity, enc.encode_size,
                        key_w2c, np.array(fov), np.array(aspect), [v.name for v in scene.views], thumbs, xyz, rgb,
                        scene_depth(key_w2c, near, far), cache, cfg,
                        preset_points={frozenset(enc.context): (pts, enc.similarity)})


def _load_ply(path: Path, cfg) -> ViewerSource:
    from pipelines.render.inputs import model_for_points, resolve_device
    from pointweave.ply import load_ply

    points, info = load_ply(path, device=resolve_device(cfg.device))
    model, model_info = model_for_points(info, cfg)
    cams = points.cameras
    w2c = cams.w2c[0].detach().double().cpu()
    K = cams.K[0].detach().double().cpu().numpy()
    H, W = cams.height, cams.width
    fov, aspect = zip(*[_fov_aspect(k, H, W) for k in K], strict=True)
    images = points.images[0].detach().float().cpu().permute(0, 2, 3, 1).numpy()
    names = [Path(p).stem for p in info.source_images]
    if len(names) != len(images):
        names = [f"context {i}" for i in range(len(images))]
    near = points.near[0].detach().double().cpu().numpy()
    far = points.far[0].detach().double().cpu().numpy()
    return ViewerSource("ply", path, None, model, model_info, info.similarity, (H, W), w2c, np.array(fov),
                        np.array(aspect), names, [thumbnail(im) for im in images],
                        points.positions[0].detach().float().cpu().numpy(),
                        points.colors[0].detach().float().cpu().numpy(), scene_depth(w2c, near, far),
                        PointSetCache(cfg.memory_budget_mb * 2**20), cfg, fixed_points=(points, info.similarity))


def subsample(xyz: np.ndarray, rgb: np.ndarray, budget: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At most ``budget`` of the points, chosen uniformly at random (seeded: the same ones every time)."""
    n = len(xyz)
    if n <= budget:
        return xyz, rgb
    keep = np.sort(np.random.default_rng(seed).choice(n, size=int(budget), replace=False))
    return xyz[keep], rgb[keep]


def as_tensor(x) -> Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def splat_arrays(points, budget: int | None = None, stride: int | None = None,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The viewer's splat layer of ``points`` (a PointSet, batch 1, in the viewer's frame):
    ``(centers (N, 3), covariances (N, 3, 3), rgbs (N, 3), opacities (N, 1))`` float32, as
    ``server.scene.add_gaussian_splats`` takes them.

    The Gaussians are ``pointweave export-splat``'s (:func:`~pointweave.splat_export.splats_from_points`),
    built with the identity similarity: the viewer shows the scene in its normalized frame (the frame its
    capture cameras and featured points are in), so centres and scales stay in that frame; covariance
    ``R · diag(scale)² · Rᵀ``, symmetrised. At most ``budget`` of them (the same seeded choice as
    :func:`subsample`); ``stride``: the lifting grid (None: the point set's cameras at stride 4, the
    exporter's default)."""
    from pointweave.splat_export import SplatOptions, splats_from_points

    options = SplatOptions() if stride is None else SplatOptions(stride=int(stride))
    splats = splats_from_points(points, None, options)
    n = len(splats)
    keep = np.arange(n)
    if budget is not None and n > budget:
        keep = np.sort(np.random.default_rng(seed).choice(n, size=int(budget), replace=False))
    cov = splats.covariances()[keep]
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    f32 = np.float32
    return (np.ascontiguousarray(splats.positions[keep], f32), np.ascontiguousarray(cov, f32),
            np.ascontiguousarray(np.clip(splats.colors[keep], 0, 1), f32),
            np.ascontiguousarray(splats.opacities[keep, None], f32))
