"""Refined depths kept per photo over a fly-through, so each photo is refined once (``--refine``).

Every context set is normalized on its own, so a photo's refined z-depth is kept in input-world units
(z-depth is invariant to the normalization's rotation and shift and divides by its scale) and handed to
the next set that holds the photo in that set's units. The same photo then has the same geometry in
every set it serves, which also keeps set switches from popping.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["PhotoDepthMemo", "SetDepthMemo"]


class PhotoDepthMemo:
    """Refined cell depths ``(h, w)`` per Scene view index, in world units, at one encode size."""

    def __init__(self) -> None:
        self.depths: dict[int, Tensor] = {}

    def for_set(self, order: list[int], scale: float) -> SetDepthMemo:
        """The memo as one encode of the views ``order`` (normalized by ``scale``) reads and writes it."""
        return SetDepthMemo(self, list(order), float(scale))


class SetDepthMemo:
    """:class:`~pointweave.model.refine.DepthMemo` for one context set: view ``v`` is Scene view ``order[v]``."""

    def __init__(self, memo: PhotoDepthMemo, order: list[int], scale: float) -> None:
        self.memo, self.order, self.scale = memo, order, scale

    def get(self, view: int) -> Tensor | None:
        depth = self.memo.depths.get(self.order[view])
        return None if depth is None else depth / self.scale

    def put(self, view: int, depth: Tensor) -> None:
        self.memo.depths[self.order[view]] = depth.detach().cpu() * self.scale
