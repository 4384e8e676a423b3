"""How far apart a capture's photos are, seen from what they photograph, and how many more would close the gaps.

The angle between two photos ``a`` and ``b`` is the angle their camera centres subtend at the scene
content: each view looks at the point on its optical axis at its median depth (``C + d z``), the two
look-at points are averaged into ``m``, and the angle is the one between ``C_a - m`` and ``C_b - m``
(for cameras on a ring looking at its centre, the angle between them round the ring). A view whose
depth is unknown falls back to the angle between the two optical axes. Depth, per view, in this order:
the median z-depth of the SfM points it observes (:mod:`pointweave.scene_points`), the geometric mean
of its ``near`` and ``far``, else unknown.

Per photo the result holds the angle to its nearest neighbour; the summary is the median, 90th
percentile and maximum of those. The *gaps* are the edges of the minimum spanning tree of the photos
under this angle: every photo's nearest-neighbour pair is an edge of it, and it also bridges the gaps
between groups of photos that nearest neighbours alone never connect (an orbit with a missing
stretch, two clusters). A gap of angle ``g`` wider than the threshold ``t`` needs ``ceil(g / t) - 1``
more photos between its two ends to split it into steps no wider than ``t``; the sum over the gaps is
:attr:`CaptureGaps.extra_photos`. A rotation-only capture (every centre in one place) has 0° gaps:
no parallax, nothing to triangulate, and nothing more photos from the same spot would add.

OpenCV camera axes, world-to-camera ``w2c`` ``(V, 4, 4)``; geometry only, no images are read.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

__all__ = ["WELL_RENDERED_GAP_DEG", "CaptureGaps", "angle_matrix", "capture_gaps", "gaps_from_poses",
           "pair_angle", "photos_to_split", "scene_depths", "spanning_gaps"]

# The widest angle between two context views at which the shipped model still renders the view between
# them well; measured with benchmarks/angle_curve.py (the curve and the choice: docs/capture_gaps.md).
WELL_RENDERED_GAP_DEG = 15.0

# Relative slack on "wider than the threshold", so a gap split into exact threshold-wide steps does not
# count as wide again through the last bit of its recomputed angle.
_REL_TOL = 1e-6
# Rows of the angle matrix computed at once: (chunk, V, 3) float64 stays a few tens of MB at V = 5000.
_CHUNK = 256


def _unit(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` vectors scaled to unit length; zero vectors stay zero (no NaN)."""
    # divide by the largest component first so tiny and huge world scales neither underflow nor overflow
    big = np.abs(v).max(axis=-1, keepdims=True)
    v = np.divide(v, big, out=np.zeros_like(v), where=big > 0)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Degrees between ``(..., 3)`` vectors; 0 where either is zero."""
    u, v = _unit(u), _unit(v)
    # atan2(|u x v|, u . v): accurate near 0° and 180°, where arccos of the dot product is not
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), (u * v).sum(-1)))


def _centres_axes(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres ``(V, 3)`` and optical axes ``(V, 3)`` (world +z of each camera) of ``w2c`` ``(V, 4, 4)``."""
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t), R[:, 2, :]


def _pair_angles(c_a, z_a, d_a, c_b, z_b, d_b) -> np.ndarray:
    """Angles (degrees) between views a and b, broadcast over leading shapes: centres and axes ``(..., 3)``,
    look-at depths ``(...)`` (NaN: unknown, then the angle between the axes)."""
    known = np.isfinite(d_a) & np.isfinite(d_b)
    da, db = np.where(known, d_a, 0.0), np.where(known, d_b, 0.0)
    m = 0.5 * ((c_a + da[..., None] * z_a) + (c_b + db[..., None] * z_b))
    return np.where(known, _angle(c_a - m, c_b - m), _angle(z_a, z_b))


def _check(w2c: np.ndarray, depths: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    w2c = np.asarray(w2c, dtype=np.float64)
    if w2c.ndim != 3 or w2c.shape[1:] != (4, 4):
        raise ValueError(f"capture gaps: w2c must be (V, 4, 4), got shape {w2c.shape}")
    V = w2c.shape[0]
    d = np.full(V, np.nan) if depths is None else np.asarray(depths, dtype=np.float64).reshape(-1)
    if d.shape != (V,):
        raise ValueError(f"capture gaps: depths must be (V,) = ({V},), got shape {d.shape}")
    # a non-positive depth looks behind the camera: treat it as unknown
    return w2c, np.where(np.isfinite(d) & (d > 0), d, np.nan)


def angle_matrix(w2c: np.ndarray, depths: np.ndarray | None = None) -> np.ndarray:
    """``(V, V)`` degrees between every two views (module docstring) of ``w2c`` ``(V, 4, 4)``, with look-at
    depths ``(V,)`` (NaN or None: unknown). Symmetric, 0 on the diagonal."""
    w2c, d = _check(w2c, depths)
    c, z = _centres_axes(w2c)
    V = len(c)
    out = np.zeros((V, V))
    for s in range(0, V, _CHUNK):
        e = min(V, s + _CHUNK)
        out[s:e] = _pair_angles(c[s:e, None], z[s:e, None], d[s:e, None], c[None], z[None], d[None])
    out = 0.5 * (out + out.T)  # exact symmetry: the two orders differ in the last bit
    np.fill_diagonal(out, 0.0)
    return out


def pair_angle(w2c: np.ndarray, depths: np.ndarray | None, a: int, b: int) -> float:
    """Degrees between views ``a`` and ``b`` of ``w2c`` ``(V, 4, 4)`` with look-at depths ``(V,)`` (or None)."""
    w2c, d = _check(w2c, depths)
    c, z = _centres_axes(w2c[[a, b]])
    return float(_pair_angles(c[0], z[0], d[a], c[1], z[1], d[b]))


def spanning_gaps(angles: np.ndarray) -> list[tuple[int, int, float]]:
    """The ``V - 1`` edges ``(i, j, degrees)`` of the minimum spanning tree of ``angles`` ``(V, V)`` (Prim's,
    O(V^2)), in the order they join the tree."""
    V = len(angles)
    if V < 2:
        return []
    inside = np.zeros(V, bool)
    inside[0] = True
    best = angles[0].astype(np.float64).copy()
    parent = np.zeros(V, np.int64)
    edges = []
    for _ in range(V - 1):
        j = int(np.argmin(np.where(inside, np.inf, best)))
        edges.append((int(min(parent[j], j)), int(max(parent[j], j)), float(best[j])))
        inside[j] = True
        closer = ~inside & (angles[j] < best)
        best[closer] = angles[j][closer]
        parent[closer] = j
    return edges


def photos_to_split(gap_deg: float, threshold_deg: float) -> int:
    """Photos to add between the two ends of a gap so no step is wider than ``threshold_deg``:
    ``ceil(gap / threshold) - 1``, 0 for a gap within the threshold."""
    limit = threshold_deg * (1 + _REL_TOL)
    return max(0, math.ceil(gap_deg / limit) - 1) if gap_deg > limit else 0


@dataclass(frozen=True)
class CaptureGaps:
    """Nearest-neighbour angles of a capture and the gaps a model would not render well across.

    ``nearest_deg`` ``(V,)`` and ``nearest_index`` ``(V,)``: per photo, the angle to its nearest neighbour
    and which photo that is (empty for one photo). ``median_deg`` / ``p90_deg`` / ``max_deg`` summarize
    ``nearest_deg`` (None for one photo). ``widest_deg`` is the widest spanning-tree gap (None for one
    photo); ``gaps`` are the spanning-tree edges ``(i, j, degrees)`` wider than ``threshold_deg`` and
    ``extra_photos`` the photos that would split them into steps within it. ``depth_sources`` counts the
    views whose look-at depth came from ``"points"``, ``"near/far"`` or neither (``"axes"``); from
    :func:`gaps_from_poses`, ``"depth"`` (given) or ``"axes"``.
    """

    nearest_deg: tuple[float, ...]
    nearest_index: tuple[int, ...]
    median_deg: float | None
    p90_deg: float | None
    max_deg: float | None
    widest_deg: float | None
    threshold_deg: float
    gaps: tuple[tuple[int, int, float], ...]
    extra_photos: int
    depth_sources: tuple[tuple[str, int], ...] = ()

    @property
    def exceeds(self) -> bool:
        """True when some gap is wider than the threshold."""
        return bool(self.gaps)

    def describe(self) -> str:
        """One line for a person: how far apart the photos are and how many more would close the gaps."""
        if self.median_deg is None or self.widest_deg is None:
            return "fewer than 2 photos: no neighbour to measure a gap to"
        apart = (f"photos are {self.median_deg:.0f}° apart at the median, {self.widest_deg:.0f}° at the widest gap "
                 f"(model renders well below {self.threshold_deg:.0f}°)")
        if not self.exceeds:
            return f"{apart}: no gap is wider than that"
        more = f"about {self.extra_photos} more photo{'s' if self.extra_photos != 1 else ''}"
        return f"{apart}: {more} would close the gaps"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the summary, the gaps and :meth:`describe` (``"line"``); per-photo angles included."""
        out = asdict(self)
        out["gaps"] = [list(g) for g in self.gaps]
        out["depth_sources"] = dict(self.depth_sources)
        out["line"] = self.describe()
        return out


def gaps_from_poses(w2c: np.ndarray, depths: np.ndarray | None = None,
                    threshold_deg: float = WELL_RENDERED_GAP_DEG) -> CaptureGaps:
    """:class:`CaptureGaps` of views ``w2c`` ``(V, 4, 4)`` with look-at depths ``(V,)`` (NaN or None: unknown)."""
    if not threshold_deg > 0:
        raise ValueError(f"capture gaps: threshold_deg must be > 0, got {threshold_deg!r}")
    w2c, d = _check(w2c, depths)
    V = len(w2c)
    sources = tuple((k, n) for k, n in (("depth", int(np.isfinite(d).sum())), ("axes", int((~np.isfinite(d)).sum())))
                    if n)
    if V < 2:
        return CaptureGaps((), (), None, None, None, None, float(threshold_deg), (), 0, sources)
    angles = angle_matrix(w2c, d)
    masked = angles + np.diag(np.full(V, np.inf))
    nearest_index = masked.argmin(axis=1)
    nearest = masked[np.arange(V), nearest_index]
    tree = spanning_gaps(angles)
    wide = tuple(e for e in tree if photos_to_split(e[2], threshold_deg) > 0)
    return CaptureGaps(
        nearest_deg=tuple(float(a) for a in nearest), nearest_index=tuple(int(i) for i in nearest_index),
        median_deg=float(np.median(nearest)), p90_deg=float(np.percentile(nearest, 90)),
        max_deg=float(nearest.max()), widest_deg=float(max(e[2] for e in tree)), threshold_deg=float(threshold_deg),
        gaps=wide, extra_photos=int(sum(photos_to_split(e[2], threshold_deg) for e in wide)),
        depth_sources=sources)


def scene_depths(scene, points: bool = True) -> tuple[np.ndarray, list[str]]:
    """Look-at depth ``(V,)`` of each view of ``scene`` (NaN: unknown) and where each came from
    (``"points"``, ``"near/far"``, ``"axes"``). ``points=False`` skips the SfM points.

    Raises :class:`pointweave.errors.SceneError` when the Scene's sparse points are unreadable.
    """
    from .scene_points import scene_view_points  # lazily: pycolmap is loaded only for Scenes with a model

    V = len(scene.views)
    observed = scene_view_points(scene, list(range(V))) if points else None
    depths, sources = np.full(V, np.nan), ["axes"] * V
    for i, view in enumerate(scene.views):
        if observed is not None and len(observed[i]):
            z = np.asarray(observed[i], np.float64) @ view.w2c[2, :3] + view.w2c[2, 3]
            z = z[z > 0]
            if len(z):
                depths[i], sources[i] = float(np.median(z)), "points"
                continue
        if view.near is not None and view.far is not None and view.near > 0 and view.far > 0:
            depths[i], sources[i] = math.sqrt(view.near * view.far), "near/far"
    return depths, sources


def capture_gaps(scene, threshold_deg: float = WELL_RENDERED_GAP_DEG, points: bool = True) -> CaptureGaps:
    """:class:`CaptureGaps` of a :class:`pointweave.scene.Scene`'s cameras, look-at depths from
    :func:`scene_depths`. Raises :class:`pointweave.errors.SceneError` on unreadable sparse points."""
    depths, sources = scene_depths(scene, points=points)
    gaps = gaps_from_poses(scene.w2c_array(), depths, threshold_deg)
    counts = Counter(sources)
    return replace(gaps, depth_sources=tuple((k, counts[k]) for k in ("points", "near/far", "axes") if counts[k]))
