"""Views: a batch of posed images as the model takes them, and Scene -> normalized Views.

``prepare_views`` is the single place where a Scene's views are cropped/resized to the
model's working size and normalized (LagerNVS); it returns the :class:`Similarity` so
anything produced in the normalized frame can be mapped back to the input world.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
from torch import Tensor

from .cameras import Cameras, crop_intrinsics, resize_intrinsics
from .normalize import MAX_NORMALIZED_NEAR, Similarity, normalize_poses
from .scene import Scene
from .scene_points import scene_view_points
from .sparse_depth import rasterize_sparse_depth

__all__ = ["Views", "prepare_views", "prepare_with_support", "support_indices", "fit_image", "fit_intrinsics",
           "center_crop_box", "DEFAULT_NEAR", "DEFAULT_FAR"]

# Used only when a Scene carries no near/far (ingest always writes them), in the
# normalized frame where the context cameras lie within 1/1.35 of each other.
DEFAULT_NEAR = 0.05
DEFAULT_FAR = 100.0


@dataclass
class Views:
    """Posed images in one frame.

    Attributes:
        images: ``(B, V, 3, H, W)`` float RGB in [0, 1] (may be None for target-only cameras).
        cameras: :class:`Cameras` with batch shape ``(B, V)``.
        near, far: ``(B, V)`` z-depth bounds in the same frame.
        sparse_depth: ``(B, V, H, W)`` z-depth of the SfM points each view observes, 0 where none
            (:func:`~pointweave.sparse_depth.rasterize_sparse_depth`), or None: no points.
    """

    images: Tensor | None
    cameras: Cameras
    near: Tensor
    far: Tensor
    sparse_depth: Tensor | None = None

    def to(self, *args, **kwargs) -> Views:
        move = lambda t: None if t is None else t.to(*args, **kwargs)
        return Views(move(self.images), self.cameras.to(*args, **kwargs), self.near.to(*args, **kwargs),
                     self.far.to(*args, **kwargs), move(self.sparse_depth))

    def __getitem__(self, view_index) -> Views:
        """Select views along dimension V (keeps the batch dimension)."""
        images = None if self.images is None else self.images[:, view_index]
        cams = Cameras(self.cameras.K[:, view_index], self.cameras.w2c[:, view_index],
                       self.cameras.height, self.cameras.width)
        sparse = None if self.sparse_depth is None else self.sparse_depth[:, view_index]
        return Views(images, cams, self.near[:, view_index], self.far[:, view_index], sparse)

    @property
    def num_views(self) -> int:
        return self.cameras.K.shape[1]


def center_crop_box(height0: int, width0: int, height: int, width: int) -> tuple[int, int, int, int]:
    """``(left, top, crop_w, crop_h)`` of the centred crop of a ``height0 x width0`` image to the
    aspect of ``height x width`` (LagerNVS crops first, then resizes)."""
    target_aspect = width / height
    if width0 / height0 > target_aspect:
        cw, ch = round(height0 * target_aspect), height0
    else:
        cw, ch = width0, round(width0 / target_aspect)
    return (width0 - cw) // 2, (height0 - ch) // 2, cw, ch


def fit_intrinsics(K: np.ndarray, height0: int, width0: int, height: int, width: int) -> np.ndarray:
    """``K`` ``(3, 3)`` after :func:`fit_image`'s centre crop and resize to ``height x width``."""
    left, top, cw, ch = center_crop_box(height0, width0, height, width)
    Kt = torch.from_numpy(np.asarray(K, dtype=np.float64))
    return resize_intrinsics(crop_intrinsics(Kt, left, top), width / cw, height / ch).numpy()


def fit_image(image: np.ndarray, K: np.ndarray, height: int, width: int,
              enlarge: Literal["bilinear", "lanczos"] = "bilinear") -> tuple[np.ndarray, np.ndarray]:
    """Centre-crop to the target aspect, then resize (LagerNVS order), updating ``K``.

    ``image`` ``(H0, W0, 3)`` float, ``K`` ``(3, 3)`` pixels -> ``(height, width, 3)`` and new ``K``.
    Downscaling uses area interpolation (anti-aliased), upscaling ``enlarge`` (the network's inputs:
    bilinear, as it was trained; photos sampled for their detail: Lanczos, which keeps their finest
    detail through the enlargement).
    """
    h0, w0 = image.shape[:2]
    left, top, cw, ch = center_crop_box(h0, w0, height, width)
    crop = image[top:top + ch, left:left + cw]
    interp = cv2.INTER_AREA if cw > width else (cv2.INTER_LANCZOS4 if enlarge == "lanczos" else cv2.INTER_LINEAR)
    out = cv2.resize(crop, (width, height), interpolation=interp)
    return np.clip(out, 0.0, 1.0).astype(np.float32), fit_intrinsics(K, h0, w0, height, width)


def prepare_views(
    scene: Scene,
    context: list[int],
    targets: list[int] | None = None,
    size: tuple[int, int] | None = None,
    normalize: bool = True,
    load_target_images: bool = True,
    sparse_points: bool = True,
    max_near: float | None = MAX_NORMALIZED_NEAR,
) -> tuple[Views, Views | None, Similarity]:
    """Scene views -> normalized context (and target) :class:`Views` with batch size 1.

    Args:
        scene: the posed images.
        context: context view indices (view ``context[0]`` becomes the identity).
        targets: optional target view indices.
        size: ``(H, W)`` working size; default: the first context view's size.
        normalize: apply LagerNVS normalization (disable only to study what it buys).
        max_near: the normalization's depth guard (:func:`~pointweave.normalize.normalize_poses`;
            None: LagerNVS exactly).
        sparse_points: give the context Views the depth maps of the SfM points each view observes
            (``sparse_depth``) when the Scene keeps points (:mod:`~pointweave.scene_points`).
    Returns:
        context Views, target Views (or None) and the world -> normalized Similarity.
    """
    targets = targets or []
    if size is None:
        first = scene.views[context[0]]
        size = (first.height, first.width)
    H, W = size
    all_idx = list(context) + list(targets)
    w2c = torch.from_numpy(np.stack([scene.views[i].w2c for i in all_idx]))
    names = [scene.views[i].name for i in all_idx]
    V = len(context)
    if normalize:
        w2c_ctx, w2c_tgt, sim = normalize_poses(w2c[:V], w2c[V:] if targets else None, names,
                                                context_near=[scene.views[i].near for i in context],
                                                max_near=max_near)
        w2c_all = w2c_ctx if w2c_tgt is None else torch.cat([w2c_ctx, w2c_tgt])
    else:
        sim = Similarity.identity()
        w2c_all = w2c

    images, Ks, nears, fars = [], [], [], []
    for n, i in enumerate(all_idx):
        view = scene.views[i]
        load = n < V or load_target_images
        if load:
            img, K = fit_image(scene.load_image(i), view.K, H, W)
            images.append(torch.from_numpy(img).permute(2, 0, 1))
        else:
            K = fit_intrinsics(view.K, view.height, view.width, H, W)
        Ks.append(torch.from_numpy(K))
        near = view.near / sim.scale if view.near is not None else DEFAULT_NEAR
        far = view.far / sim.scale if view.far is not None else DEFAULT_FAR
        nears.append(near)
        fars.append(far)

    K_all = torch.stack(Ks).float()
    w2c_all = w2c_all.float()
    near_all = torch.tensor(nears, dtype=torch.float32)
    far_all = torch.tensor(fars, dtype=torch.float32)

    def pack(sl: slice, imgs: list[Tensor] | None) -> Views:
        stacked = torch.stack(imgs).unsqueeze(0) if imgs else None
        cams = Cameras(K_all[sl].unsqueeze(0), w2c_all[sl].unsqueeze(0), H, W)
        return Views(stacked, cams, near_all[sl].unsqueeze(0), far_all[sl].unsqueeze(0))

    ctx = pack(slice(0, V), images[:V])
    observed = scene_view_points(scene, list(context)) if sparse_points else None
    if observed is not None:
        # z is invariant to the normalization's rotation and shift; it divides by its scale
        maps = [rasterize_sparse_depth(torch.from_numpy(pts), K_all[n], torch.from_numpy(scene.views[i].w2c), H, W)
                for n, (i, pts) in enumerate(zip(context, observed, strict=True))]
        ctx.sparse_depth = (torch.stack(maps) / sim.scale).unsqueeze(0)
    tgt = pack(slice(V, None), images[V:] if load_target_images else None) if targets else None
    return ctx, tgt, sim


def support_indices(scene: Scene, context: list[int], exclude: list[int] | tuple[int, ...] = (),
                    count: int = 4) -> list[int]:
    """Scene views to refine ``context``'s depths against (``pointweave.model.refine``): for each context view its
    ``count`` nearest photos by camera centre that look the same way (within 90°), never a context view or
    one in ``exclude`` (an evaluation's targets), in the order of first use."""
    banned = set(context) | set(exclude)
    w2c = torch.from_numpy(np.stack([view.w2c for view in scene.views])).double()
    c2w = torch.linalg.inv(w2c)
    centers, axes = c2w[:, :3, 3], c2w[:, :3, 2]
    allowed = torch.tensor([i not in banned for i in range(len(scene.views))])
    chosen: list[int] = []
    for c in context:
        ok = allowed & ((axes * axes[c]).sum(-1) > 0)
        dist = torch.where(ok, (centers - centers[c]).norm(dim=-1), torch.full((len(scene.views),), float("inf")))
        nearest = [int(i) for i in torch.argsort(dist, stable=True)[: int(ok.sum())]][:count]
        chosen += [i for i in nearest if i not in chosen]
    return chosen


def prepare_with_support(scene: Scene, context: list[int], targets: list[int] | None = None,
                         support_count: int = 0, size: tuple[int, int] | None = None,
                         exclude: list[int] | tuple[int, ...] = (),
                         **kwargs) -> tuple[Views, Views | None, Views | None, Similarity]:
    """:func:`prepare_views` plus the Scene's support photos for depth refinement (:func:`support_indices`, never
    a target nor a view in ``exclude``), in the context's normalized frame: ``(context, targets or None, support
    or None, similarity)``."""
    targets = list(targets or [])
    if support_count > 0 and not kwargs.get("load_target_images", True):
        raise ValueError("support photos need their images: load_target_images must stay True")
    extra = support_indices(scene, context, [*targets, *exclude], support_count) if support_count > 0 else []
    ctx, tgt, sim = prepare_views(scene, context, targets + extra, size=size, **kwargs)
    if tgt is None:
        return ctx, None, None, sim
    n = len(targets)
    return ctx, (tgt[:n] if n else None), (tgt[n:] if extra else None), sim
