"""Per-frame context: which capture views serve a camera, and how consecutive frames blend between sets.

The cost of capture view ``i`` for a camera is

    cost_i = |C_i - c| / depth + angle(f_i, f)          (radians; depth = the scene's typical depth)

so a sideways step of one scene depth costs like a 57° turn: both are the parallax a retrieval
has to bridge. Views looking more than 90° away from the camera get :data:`BEHIND_PENALTY` (they
see the back of what the camera sees). A frame's set is its ``N`` cheapest views (the nearest photo
first: a camera placed exactly at a capture camera always gets it). Views closer than
:data:`DUPLICATE_SPACINGS` capture spacings to a chosen one are skipped: they add no baseline and
would make the set's normalization degenerate.

**No popping, no doubles.** A set changes where the ``N``-th and ``(N+1)``-th cheapest views swap.
With ``w = 0.5 · max(0, 1 - gap / margin)`` (``gap`` their cost difference), the ``"union"``
transition (the default) renders a frame near the swap from its own set A and from the union U of
A and the other set B (``N + 1`` views), U weighing ``2w``: at the swap U alone is rendered on both
sides, away from it A alone. The ``"crossfade"`` transition instead blends the renders of A and B
(B weighing ``w``): where A and B disagree on depth that blend draws the object twice, half
transparent, at every switch, while A ⊂ U, so the blended renders disagree only by one view's
points, and the frame at the swap is one render (measured in ``benchmarks/flythrough_fidelity.py``
``--modes per-frame crossfade``). Either way the weights vary continuously with the camera, so a
smooth path gives a smooth video.

Sets are keyed by their members; a set's view order (``views[0]`` is the normalization identity,
the model retrieves colours from the first and last views) is fixed when it is first met, so the
same set always renders the same way. :class:`PointSetCache` keeps encoded sets in an LRU bounded
in bytes.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from torch import Tensor

from pipelines.render.support import capture_geometry
from pointweave import poses
from pointweave.normalize import MIN_RELATIVE_BASELINE
from pointweave.poses import as_numpy as _np

__all__ = ["BEHIND_PENALTY", "TRANSITIONS", "ContextPlan", "FrameContext", "PointSetCache", "fixed_plan",
           "plan_context", "point_set_bytes", "view_costs", "scene_depth"]

BEHIND_PENALTY = 10.0
DUPLICATE_SPACINGS = 0.05
DEFAULT_MARGIN = 1.0  # in capture spacings: on a ring, the cross-fade spans the whole way between two photos
TRANSITIONS = ("union", "crossfade")  # what plan_context takes; the fly-through also has "auto" (frame_context)


def scene_depth(w2c, near: np.ndarray | None = None, far: np.ndarray | None = None) -> float:
    """Typical depth of the scene from capture cameras ``(N, 4, 4)``: the median of ``sqrt(near·far)``
    when the views carry bounds, else the distance from the cameras to the point nearest all optical
    axes (object captures), else 4 capture spacings (forward captures, whose axes barely meet)."""
    w2c = _np(w2c)
    if near is not None and far is not None:
        near, far = np.asarray(near, np.float64), np.asarray(far, np.float64)
        ok = np.isfinite(near) & np.isfinite(far) & (near > 0) & (far > near)
        if ok.any():
            return float(np.median(np.sqrt(near[ok] * far[ok])))
    C, d = poses.centres(w2c), poses.forwards(w2c)
    spacing = capture_geometry(w2c).spacing
    if len(C) >= 2:
        P = np.eye(3) - d[:, :, None] * d[:, None, :]
        A, b = P.sum(0), np.einsum("nij,nj->i", P, C)
        if np.linalg.eigvalsh(A)[0] > 0.05 * len(C):
            focus = np.linalg.solve(A, b)
            along = np.einsum("ni,ni->n", focus - C, d)
            if np.all(along > 0):
                return float(np.median(along))
    return 4.0 * spacing


def view_costs(camera_w2c, capture_w2c, depth: float) -> np.ndarray:
    """``(F, N)`` cost of every capture view ``(N, 4, 4)`` for every camera ``(F, 4, 4)`` (module docstring)."""
    cam = _np(camera_w2c).reshape(-1, 4, 4)
    cap = _np(capture_w2c)
    dist = np.linalg.norm(poses.centres(cam)[:, None] - poses.centres(cap)[None], axis=-1)
    cos = np.clip(poses.forwards(cam) @ poses.forwards(cap).T, -1.0, 1.0)
    return dist / max(depth, 1e-12) + np.arccos(cos) + np.where(cos < 0.0, BEHIND_PENALTY, 0.0)


@dataclass
class FrameContext:
    """What one frame renders from: ``(set key, weight)`` pairs, weights summing to 1, heaviest first."""

    parts: list[tuple[frozenset, float]]


@dataclass
class ContextPlan:
    """The per-frame context of a whole path.

    Attributes:
        frames: one :class:`FrameContext` per frame.
        orders: for every set key, its views in render order (fixed when the set is first met).
        num_views: views per set (a union transition also renders sets of ``num_views + 1``).
        transition: how frames round a switch are made, ``"union"`` or ``"crossfade"``.
    """

    frames: list[FrameContext]
    orders: dict[frozenset, list[int]] = field(default_factory=dict)
    num_views: int = 2
    transition: str = "crossfade"

    @property
    def distinct_sets(self) -> int:
        return len(self.orders)

    @property
    def blended_frames(self) -> int:
        return sum(len(f.parts) > 1 for f in self.frames)

    def switches(self) -> list[int]:
        """Frames whose heaviest set differs from the previous frame's."""
        return [i for i in range(1, len(self.frames)) if self.frames[i].parts[0][0] != self.frames[i - 1].parts[0][0]]


def _ranked(costs: np.ndarray, centres: np.ndarray, min_gap: float) -> list[int]:
    """Views by cost, skipping near-duplicates of cheaper ones."""
    chosen: list[int] = []
    for i in np.argsort(costs, kind="stable"):
        if all(np.linalg.norm(centres[i] - centres[j]) > min_gap for j in chosen):
            chosen.append(int(i))
    return chosen


def _order_for(members: list[int], costs: np.ndarray) -> list[int]:
    """Render order of a new set: cheapest first (the normalization identity), second cheapest last
    (both ends are the views colours are retrieved from), the others between, by cost."""
    by_cost = sorted(members, key=lambda i: (costs[i], i))
    if len(by_cost) <= 2:
        return by_cost
    return [by_cost[0], *by_cost[2:], by_cost[1]]


def fixed_plan(views: list[int], frames: int) -> ContextPlan:
    """A plan that renders every frame from the one set ``views`` (in that order)."""
    key = frozenset(views)
    return ContextPlan([FrameContext([(key, 1.0)]) for _ in range(frames)], {key: list(views)}, len(views))


def plan_context(path_w2c, capture_w2c, num_views: int, depth: float | None = None,
                 margin_spacings: float = DEFAULT_MARGIN, transition: str = "union") -> ContextPlan:
    """The per-frame context of cameras ``path_w2c (F, 4, 4)`` over capture views ``(N, 4, 4)``
    (same frame). ``margin_spacings`` (> 0) sets how wide the transition round a switch is, in
    capture spacings of camera motion; 0 switches hard. ``transition``: ``"union"`` or ``"crossfade"``
    (module docstring)."""
    if transition not in TRANSITIONS:
        raise ValueError(f"transition must be one of {', '.join(TRANSITIONS)}, got {transition!r}")
    cap = _np(capture_w2c)
    n = len(cap)
    if not 1 <= num_views <= n:
        raise ValueError(f"num_views must be 1-{n}, got {num_views}")
    geom = capture_geometry(cap)
    depth = scene_depth(cap) if depth is None else depth
    costs = view_costs(path_w2c, cap, depth)
    # one capture spacing of motion in cost units: the median cost from a photo to its cheapest neighbour
    between = view_costs(cap, cap, depth) + np.where(np.eye(n, dtype=bool), np.inf, 0.0)
    step = float(np.median(between.min(axis=1))) if n > 1 else geom.spacing / max(depth, 1e-12)
    margin = margin_spacings * step
    plan = ContextPlan([], {}, num_views, transition)
    extent = float(np.ptp(geom.centres, axis=0).max()) if n > 1 else 0.0
    # twice the normalization's own floor, so a chosen set never trips DegenerateCamerasError
    min_gap = max(DUPLICATE_SPACINGS * geom.spacing, 2 * MIN_RELATIVE_BASELINE * extent)
    for row in costs:
        ranked = _ranked(row, geom.centres, min_gap)
        if len(ranked) < num_views:  # duplicates everywhere: fall back to plain cost order
            ranked = [int(i) for i in np.argsort(row, kind="stable")]
        first = frozenset(ranked[:num_views])
        parts = [(first, 1.0)]
        if margin > 0 and len(ranked) > num_views:
            gap = row[ranked[num_views]] - row[ranked[num_views - 1]]
            w = 0.5 * max(0.0, 1.0 - gap / margin)
            if w > 1e-3:
                parts = _transition(first, ranked, num_views, w, transition)
        for key, _ in parts:
            if key not in plan.orders:
                plan.orders[key] = _order_for(sorted(key), row)
        plan.frames.append(FrameContext(parts))
    return plan


def _transition(first: frozenset, ranked: list[int], num_views: int, w: float,
                transition: str) -> list[tuple[frozenset, float]]:
    """The parts of a frame whose ``N``-th and ``(N+1)``-th views are ``w`` (0…0.5) from swapping."""
    if transition == "crossfade":
        return [(first, 1.0 - w), (frozenset(ranked[:num_views - 1] + [ranked[num_views]]), w)]
    union = frozenset(ranked[:num_views + 1])
    t = min(1.0, 2.0 * w)
    if t > 1.0 - 1e-3:
        return [(union, 1.0)]
    return sorted([(first, 1.0 - t), (union, t)], key=lambda part: -part[1])


def point_set_bytes(points) -> int:
    """Bytes held by a PointSet's tensors (what the cache budget counts)."""
    total = 0
    for value in vars(points).values():
        if isinstance(value, Tensor):
            total += value.element_size() * value.numel()
        elif hasattr(value, "K") and hasattr(value, "w2c"):
            total += sum(t.element_size() * t.numel() for t in (value.K, value.w2c))
    return total


class PointSetCache:
    """Encoded context sets, least recently used first out, within ``budget_bytes``.

    ``get(key, encode)`` returns the cached value or calls ``encode()`` and keeps its result (always
    at least the newest one, whatever its size). ``encoded``/``hits``/``evicted`` count what happened.
    Values are ``(PointSet, ...)`` tuples or PointSets; their size is :func:`point_set_bytes` of the first.
    """

    def __init__(self, budget_bytes: float):
        self.budget = float(budget_bytes)
        self.items: OrderedDict = OrderedDict()
        self.sizes: dict = {}
        self.encoded = self.hits = self.evicted = self.peak_items = self.peak_bytes = 0

    def get(self, key, encode: Callable):
        if key in self.items:
            self.items.move_to_end(key)
            self.hits += 1
            return self.items[key]
        value = encode()
        self.encoded += 1
        return self.put(key, value)

    def put(self, key, value):
        """Keep ``value`` (encoded elsewhere, e.g. the set a PLY export needs) under ``key``; returns it."""
        self.items[key] = value
        self.items.move_to_end(key)
        first = value[0] if isinstance(value, tuple) else value
        self.sizes[key] = point_set_bytes(first)
        while len(self.items) > 1 and sum(self.sizes.values()) > self.budget:
            old, _ = self.items.popitem(last=False)
            self.sizes.pop(old)
            self.evicted += 1
        self.peak_items = max(self.peak_items, len(self.items))
        self.peak_bytes = max(self.peak_bytes, self.bytes)
        return value

    @property
    def bytes(self) -> int:
        return int(sum(self.sizes.values()))

    def stats(self) -> dict:
        return {"sets_encoded": self.encoded, "cache_hits": self.hits, "evicted": self.evicted,
                "cache_budget_mb": self.budget / 2**20, "cache_peak_items": self.peak_items,
                "cache_peak_mb": self.peak_bytes / 2**20}
