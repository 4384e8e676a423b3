"""Pick V context views (2-8) that cover a Scene, and normalize them for the model.

Farthest-point sampling on the cameras, weighted by view overlap: spread out views see more
of the scene, but a view that shares nothing with the others gives the model nothing to
match, so each candidate's distance to the chosen set is multiplied by its best overlap with
it. Overlap is geometric (pixels of one view, lifted to depths between its near and far,
that land inside the other view), so it needs no images and no sparse points.
"""

from __future__ import annotations

import numpy as np
import torch

from pointweave import poses
from pointweave.scene import Scene
from pointweave.views import prepare_views

from .errors import IngestError

__all__ = ["overlap_matrix", "select_context", "context_views", "MIN_VIEWS", "MAX_VIEWS"]

MIN_VIEWS, MAX_VIEWS = 2, 8
_OVERLAP_FLOOR = 0.05  # keeps views with no measured overlap selectable as a last resort
_DIRECTION_WEIGHT = 0.5  # how far (in scene extents) a 90° turn counts, for rotation-only captures


def _centres_axes(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres ``(N, 3)`` and optical axes ``(N, 3)`` (the w2c rotation's third row)."""
    return poses.centres(w2c), w2c[:, 2, :3]


def _fallback_depth(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Per-view depth of the point nearest to all optical axes (object captures), else the
    cameras' median spacing times 2 (forward-facing captures, where the axes barely meet)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, axes, strict=True):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    eig = np.linalg.eigvalsh(A)
    spacing = np.median(np.linalg.norm(centres[:, None] - centres[None], axis=-1)) if len(centres) > 1 else 1.0
    fallback = np.full(len(centres), 2.0 * max(spacing, 1e-6))
    if eig[0] > 0.05 * len(centres):
        focus = np.linalg.solve(A, b)
        depth = np.einsum("ni,ni->n", focus - centres, axes)
        return np.where(depth > 0, depth, fallback)
    return fallback


def overlap_matrix(scene: Scene, grid: int = 12) -> np.ndarray:
    """``(N, N)`` symmetric overlap in [0, 1]: the mean over both directions of the fraction of a
    ``grid x grid`` pixel sample of view i (at 3 depths between its near and far) seen by view j,
    times the cosine between the viewing directions (0 beyond 90°)."""
    w2c = scene.w2c_array()
    K = scene.K_array()
    centres, axes = _centres_axes(w2c)
    fallback = _fallback_depth(centres, axes)
    n = len(scene)
    frac = np.eye(n)
    for i, view in enumerate(scene.views):
        if view.near is not None and view.far is not None:
            depths = np.geomspace(view.near * 1.5, max(view.far / 1.5, view.near * 1.6), 3)
        else:
            depths = fallback[i] * np.array([0.7, 1.0, 1.4])
        u = (np.arange(grid) + 0.5) / grid * view.width
        v = (np.arange(grid) + 0.5) / grid * view.height
        uu, vv = np.meshgrid(u, v)
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=-1)
        rays = pix @ np.linalg.inv(K[i]).T  # z = 1
        cam = np.concatenate([rays * d for d in depths])
        R, t = w2c[i, :3, :3], w2c[i, :3, 3]
        world = (cam - t) @ R  # R^T (x - t)
        for j, other in enumerate(scene.views):
            if j == i:
                continue
            xj = world @ w2c[j, :3, :3].T + w2c[j, :3, 3]
            z = xj[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uvw = xj @ K[j].T
                uj, vj = uvw[:, 0] / z, uvw[:, 1] / z
            inside = (z > 1e-9) & (uj >= 0) & (uj <= other.width) & (vj >= 0) & (vj <= other.height)
            frac[i, j] = float(inside.mean())
    # The same 3D region seen from opposite sides is different surface (the frustum test has no
    # occlusion), so overlap fades with the angle between the viewing directions.
    facing = np.clip(axes @ axes.T, 0.0, 1.0)
    return 0.5 * (frac + frac.T) * facing


def select_context(scene: Scene, num_views: int, overlap: np.ndarray | None = None) -> list[int]:
    """``num_views`` (2-8) view indices that cover ``scene``.

    The first is the most central view (largest total overlap; it becomes the normalization's
    identity camera), then each next view maximizes ``distance to the chosen set x best overlap
    with it`` (distance mixes camera centres, relative to the scene extent, and viewing direction).
    Deterministic; ties go to the lower index.
    """
    n = len(scene)
    if not MIN_VIEWS <= num_views <= MAX_VIEWS:
        raise IngestError(f"number of context views must be {MIN_VIEWS}-{MAX_VIEWS}, got {num_views}")
    if n < num_views:
        raise IngestError(f"{scene.path}: has {n} views, fewer than the {num_views} context views asked for")
    if n == num_views:
        return list(range(n))
    overlap = overlap_matrix(scene) if overlap is None else overlap
    centres, axes = _centres_axes(scene.w2c_array())
    extent = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1))) or 1.0
    dist = (np.linalg.norm(centres[:, None] - centres[None], axis=-1) / extent
            + _DIRECTION_WEIGHT * (1.0 - np.clip(axes @ axes.T, -1.0, 1.0)))
    off_diag = overlap - np.eye(n)
    chosen = [int(np.argmax(off_diag.sum(axis=1)))]
    while len(chosen) < num_views:
        rest = [c for c in range(n) if c not in chosen]
        d = dist[np.ix_(rest, chosen)].min(axis=1)
        o = off_diag[np.ix_(rest, chosen)].max(axis=1)
        score = d * (_OVERLAP_FLOOR + o)
        chosen.append(rest[int(np.argmax(score))])
    return chosen


def context_views(scene: Scene, num_views: int, targets: list[int] | None = None,
                  size: tuple[int, int] | None = None, context: list[int] | None = None):
    """Select (unless ``context`` is given) and normalize context views.

    Returns ``(context Views, target Views or None, Similarity, context indices)``; the
    Similarity maps the Scene's world to the normalized frame (``sim.points_to_world`` and
    ``sim.w2c_to_world`` map results back).
    """
    indices = list(context) if context is not None else select_context(scene, num_views)
    with torch.no_grad():
        ctx, tgt, sim = prepare_views(scene, indices, targets, size)
    return ctx, tgt, sim, indices
