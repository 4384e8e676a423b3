"""A fly-through cut into contiguous runs of frames, each rendered on its own exactly as the whole path.

:func:`frame_ranges` splits the path into runs of about equal work (a frame costs one render per set in its
plan), so a worker (:mod:`pipelines.render.ray_render`) keeps the encodes of neighbouring frames in its
own cache. :class:`RangeRenderer` renders any run with the frames the whole-path
:class:`~pipelines.render.context_render.ContextRenderer` gives.

**The depth memo.** With ``--refine`` a photo is refined in the first set that holds it and later sets
take that depth (:mod:`pipelines.render.depth_memo`), so a set's points depend on which sets were encoded
before it. The whole-path render meets the sets in plan order (frame by frame, each frame's parts in order;
sets put into the cache before the loop, such as the fixed set of a PLY export, encode without the memo), so
at a set's first encode the memo holds each of its photos as the first earlier set that refined it gave it.
:class:`RangeRenderer` hands each first encode exactly that, whichever run it renders: an earlier set it has
not met is encoded once on the side for its depths (a set's depth of one photo does not depend on what the
memo holds of the others: each view is refined on its own), and a set never reads back the depths it
refined itself. A set encoded again after the cache evicted it is encoded as the first time (the whole-path
render then reads its own photos back from the memo), so runs match the whole path bit for bit as long as
its cache evicts nothing.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from torch import Tensor

from pipelines.render.context_choice import ContextPlan, PointSetCache
from pipelines.render.context_render import ContextRenderer
from pipelines.render.depth_memo import PhotoDepthMemo
from pipelines.render.video import to_uint8_hwc

__all__ = ["RangeFrame", "RangeRenderer", "frame_ranges", "memo_holders", "plan_order", "range_sets", "render_range"]


def frame_ranges(plan: ContextPlan, parts: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]``: at most ``parts`` contiguous, non-empty runs covering the plan's frames in order,
    each with about the same number of set renders."""
    cost = np.cumsum([len(frame.parts) for frame in plan.frames], dtype=np.float64)
    count = len(cost)
    parts = max(1, min(int(parts), count))
    cuts = [0]
    for k in range(1, parts):
        target = cost[-1] * k / parts
        cut = int(np.searchsorted(cost, target, side="left"))  # frames [0, cut) cost less than the target
        if cut + 1 <= count and abs(cost[cut] - target) < abs((cost[cut - 1] if cut else 0.0) - target):
            cut += 1  # one frame more comes closer
        cuts.append(min(max(cut, cuts[-1] + 1), count - (parts - k)))
    cuts.append(count)
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def memo_holders(plan: ContextPlan, preset: Sequence[frozenset] = ()) -> dict[int, list[frozenset]]:
    """``{Scene view index: the sets of the plan that hold it, in the order the whole path meets them}`` (frame by
    frame, part by part); ``preset`` sets (in the cache before the loop) are left out: their points were encoded
    without the memo."""
    holders: dict[int, list[frozenset]] = {}
    for key in plan_order(plan):
        if key not in preset:
            for view in plan.orders[key]:
                holders.setdefault(view, []).append(key)
    return holders


def plan_order(plan: ContextPlan) -> dict[frozenset, int]:
    """``{set: rank}``: the order the whole-path render first meets the plan's sets in."""
    order: dict[frozenset, int] = {}
    for frame in plan.frames:
        for key, _ in frame.parts:
            order.setdefault(key, len(order))
    return order


def range_sets(plan: ContextPlan, start: int, stop: int) -> int:
    """How many distinct sets frames ``start:stop`` render from."""
    return len({key for frame in plan.frames[start:stop] for key, _ in frame.parts})


class RangeRenderer(ContextRenderer):
    """A :class:`~pipelines.render.context_render.ContextRenderer` whose encodes do not depend on which frames it
    rendered before (module docstring). ``holders`` is :func:`memo_holders` of the whole plan; the other
    arguments are the ContextRenderer's. :attr:`warmups` counts the sets encoded on the side."""

    def __init__(self, *args, holders: dict[int, list[frozenset]], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.holders = holders
        self.rank = plan_order(self.plan)
        # per set met so far: the depths (world units) its encode gives the photos it refines when none is known
        self.refined: dict[frozenset, dict[int, Tensor]] = {}
        self.warmups = 0

    @property
    def refines(self) -> bool:
        """Whether encodes read and write the memo (``PointWeave.encode`` refines only then)."""
        return self.options is not None and self.options.refine != "off"

    def encoded(self, key: frozenset) -> tuple:
        if not self.refines or key in self.cache.items:
            return super().encoded(key)
        known = self.memo_at(key)
        self.depth_memo = PhotoDepthMemo()
        self.depth_memo.depths.update(known)
        value = super().encoded(key)
        self.refined.setdefault(key, {v: d for v, d in self.depth_memo.depths.items() if v not in known})
        return value

    def memo_at(self, key: frozenset) -> dict[int, Tensor]:
        """What the whole-path memo holds for the photos of ``key`` at its first encode: each photo's depth from
        the first earlier set that refined it (encoded on the side when not met yet)."""
        rank = self.rank.get(key, len(self.rank))
        known = {}
        for view in self.plan.orders[key]:
            for earlier in self.holders.get(view, ()):
                if self.rank[earlier] >= rank:
                    break
                if earlier not in self.refined:
                    self._warm(earlier)
                if view in self.refined[earlier]:
                    known[view] = self.refined[earlier][view]
                    break
        return known

    def _warm(self, key: frozenset) -> None:
        """Encode ``key`` on the side with an empty memo (its points are not kept) for the depths it refines."""
        kept_memo, kept_cache = self.depth_memo, self.cache
        self.depth_memo, self.cache = PhotoDepthMemo(), PointSetCache(0)
        try:
            super().encoded(key)
            self.refined[key] = dict(self.depth_memo.depths)
        finally:
            self.depth_memo, self.cache = kept_memo, kept_cache
        self.warmups += 1


@dataclass
class RangeFrame:
    """One frame of a run: ``image`` uint8 ``(H, W, 3)`` as the video gets it; ``step`` the mean absolute change
    from the run's previous frame (None for its first); ``edge`` the float frame ``(3, H, W)`` for the run's
    first and last frames (the step across runs), else None; ``seconds`` since the previous frame (or the run's
    start), ``encode_s`` of them encoding, ``encodes`` the sets encoded so far."""

    index: int
    image: np.ndarray
    step: float | None
    edge: Tensor | None
    seconds: float
    encode_s: float
    encodes: int


def render_range(renderer: ContextRenderer, w2c: Tensor, K: Tensor, size: tuple[int, int], start: int,
                 stop: int) -> Iterator[RangeFrame]:
    """Frames ``start:stop`` of the path ``w2c (F, 4, 4)``, ``K (F, 3, 3)`` (path frame), in order."""
    previous = None
    t0, enc0 = time.perf_counter(), renderer.encode_s
    frames = renderer.frames(w2c[start:stop], K[start:stop], size, plan_frames=renderer.plan.frames[start:stop])
    for index, frame in enumerate(frames, start=start):
        step = None if previous is None else float((frame - previous).abs().mean())
        t1 = time.perf_counter()
        yield RangeFrame(index, to_uint8_hwc(frame), step, frame if index in (start, stop - 1) else None,
                         t1 - t0, renderer.encode_s - enc0, renderer.cache.encoded)
        previous = frame
        t0, enc0 = time.perf_counter(), renderer.encode_s
