"""Per-view near/far planes from the z-depths of the sparse points a view sees.

These bounds place the model's depth candidates, so they must hold nearly all of the scene
yet stay tight: robust percentiles (a few stray SfM points must not stretch them) widened
by a multiplicative margin (depth error grows with depth, so margins are relative).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_RATIO = 1.05

__all__ = ["NearFarConfig", "near_far_from_depths", "point_depths", "near_far_for_views"]


@dataclass
class NearFarConfig:
    """``low``/``high`` percentiles of the visible depths, widened by ``margin`` (0.2: near/1.2, far*1.2).

    ``min_points``: a view seeing fewer points takes the scene-wide bounds instead.
    """

    low: float = 1.0
    high: float = 99.0
    margin: float = 0.2
    min_points: int = 8


def near_far_from_depths(depths: np.ndarray, config: NearFarConfig | None = None) -> tuple[float, float] | None:
    """``(N,)`` z-depths -> ``(near, far)`` with ``0 < near < far``, or None with no positive depth.

    Depths ``<= 0`` (behind the camera) or non-finite are ignored. ``near`` is at most the ``low``
    percentile and ``far`` at least the ``high`` one; ``far / near >= MIN_RATIO`` even when all
    points lie at one depth.
    """
    config = config or NearFarConfig()
    depths = np.asarray(depths, dtype=np.float64).reshape(-1)
    depths = depths[np.isfinite(depths) & (depths > 0)]
    if depths.size == 0:
        return None
    lo, hi = np.percentile(depths, [config.low, config.high])
    near = lo / (1.0 + config.margin)
    far = hi * (1.0 + config.margin)
    # Tiny positive depths (points on the lens) would put near ~ 0 and waste the candidates close
    # to the camera; the floor never rises above the robust low percentile itself.
    near = max(near, min(far * 1e-4, lo))
    if far < near * MIN_RATIO:  # every point at one depth: keep a usable slab around it
        centre = np.sqrt(near * far)
        near, far = centre / np.sqrt(MIN_RATIO), centre * np.sqrt(MIN_RATIO)
    return float(near), float(far)


def point_depths(points: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points, ``(4, 4)`` w2c -> ``(N,)`` camera z-depths."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return points @ w2c[2, :3] + w2c[2, 3]


def near_far_for_views(
    w2c: np.ndarray,
    visible_points: list[np.ndarray],
    config: NearFarConfig | None = None,
) -> list[tuple[float, float] | None]:
    """Near/far for each view from the points it observes.

    Args:
        w2c: ``(V, 4, 4)`` world-to-camera.
        visible_points: V arrays ``(N_v, 3)`` of the world points each view observes.
    Returns:
        V ``(near, far)`` tuples; views with fewer than ``min_points`` take the bounds of all
        points seen by any view (in their own depth), None if there are no points at all.
    """
    config = config or NearFarConfig()
    all_points = np.concatenate([p.reshape(-1, 3) for p in visible_points]) if visible_points else np.zeros((0, 3))
    out: list[tuple[float, float] | None] = []
    for v in range(len(w2c)):
        depths = point_depths(visible_points[v], w2c[v])
        depths = depths[depths > 0]
        if depths.size < config.min_points:
            depths = point_depths(all_points, w2c[v])
        out.append(near_far_from_depths(depths, config))
    return out
