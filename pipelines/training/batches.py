"""Training items and batches: :class:`Example` (one item in its normalized frame), :class:`Batch` (the
model's format), the procedural-sample conversion, the left-right flip and :func:`collate`.

Data-loader workers run single-threaded (:func:`worker_init`): two OpenMP threads per worker slow down
when another process competes for the cores.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import torch
from torch import Tensor

from pointweave.cameras import Cameras
from pointweave.normalize import normalize_poses
from pointweave.views import Views
from synth.scenes import Sample

__all__ = ["Example", "Batch", "example_from_sample", "flip_example", "collate", "worker_init"]


@dataclass
class Example:
    """One training item in its normalized frame (``V`` context, ``T`` target views).

    ``context_images`` ``(V, 3, H, W)``, ``context_K`` ``(V, 3, 3)``, ``context_w2c`` ``(V, 4, 4)``,
    ``context_near`` / ``context_far`` ``(V,)``, ``context_depth`` ``(V, H, W)`` or None (0 = unknown);
    the same for targets with ``T``. ``scale``: world units per normalized unit.
    """

    context_images: Tensor
    context_K: Tensor
    context_w2c: Tensor
    context_near: Tensor
    context_far: Tensor
    context_depth: Tensor | None
    target_images: Tensor
    target_K: Tensor
    target_w2c: Tensor
    target_near: Tensor
    target_far: Tensor
    target_depth: Tensor | None
    scale: float
    regime: str
    item_id: int
    context_sparse: Tensor | None = None  # (V, H, W) SfM-point z-depth, 0 = none (pipelines.training.sparse_aug)
    # (V, H, W) every SfM point a real item's context views observe, 0 = none: the depth supervision a real
    # capture has (context_sparse may be thinned or dropped; this never is)
    context_points: Tensor | None = None


@dataclass
class Batch:
    """A training batch in the model's format (satisfies ``pipelines.training.train.TrainBatch``).

    ``context``: :class:`Views` with images ``(B, V, 3, H, W)``, cameras ``(B, V)``, near/far
    ``(B, V)``; ``target_cameras`` ``(B, T)``; ``target_images`` ``(B, T, 3, H, W)``;
    ``target_near`` / ``target_far`` ``(B, T)``; ``target_depth`` ``(B, T, H, W)`` and
    ``context_depth`` ``(B, V, H, W)`` GT z-depth (0 = unknown) or None; ``context_points`` ``(B, V, H, W)``
    the SfM-point z-depths of real items (0 = none) or None; ``scale`` ``(B,)``.
    """

    context: Views
    target_cameras: Cameras
    target_images: Tensor
    target_near: Tensor
    target_far: Tensor
    target_depth: Tensor | None
    context_depth: Tensor | None
    scale: Tensor
    regimes: list[str]
    item_ids: list[int]
    context_points: Tensor | None = None

    def to(self, *args, **kwargs) -> Batch:
        move = lambda t: None if t is None else t.to(*args, **kwargs)
        return dataclasses.replace(
            self, context=self.context.to(*args, **kwargs), target_cameras=self.target_cameras.to(*args, **kwargs),
            target_images=move(self.target_images), target_near=move(self.target_near),
            target_far=move(self.target_far), target_depth=move(self.target_depth),
            context_depth=move(self.context_depth), scale=move(self.scale),
            context_points=move(self.context_points))


def example_from_sample(sample: Sample, item_id: int | None = None) -> Example:
    """Normalize a procedural :class:`Sample` (LagerNVS) into an :class:`Example`."""
    ctx, tgt = list(sample.context_idx), list(sample.target_idx)
    w2c = sample.w2c.to(torch.float64)
    w2c_ctx, w2c_tgt, sim = normalize_poses(w2c[ctx], w2c[tgt] if tgt else None)
    s = float(sim.scale)
    H, W = sample.images.shape[-2:]
    empty_w2c = torch.zeros(0, 4, 4)
    return Example(
        context_images=sample.images[ctx].float(), context_K=sample.K[ctx].float(),
        context_w2c=w2c_ctx.float(), context_near=sample.near[ctx] / s, context_far=sample.far[ctx] / s,
        context_depth=sample.depth[ctx] / s,
        target_images=sample.images[tgt].float() if tgt else torch.zeros(0, 3, H, W),
        target_K=sample.K[tgt].float() if tgt else torch.zeros(0, 3, 3),
        target_w2c=w2c_tgt.float() if tgt else empty_w2c,
        target_near=sample.near[tgt] / s, target_far=sample.far[tgt] / s,
        target_depth=sample.depth[tgt] / s if tgt else torch.zeros(0, H, W),
        scale=s, regime=sample.regime, item_id=int(sample.seed if item_id is None else item_id))


def flip_example(e: Example) -> Example:
    """Mirror an example left-right, keeping its geometry exact (the flip augmentation of DepthSplat-style training).

    Image columns reverse, ``cx -> W - cx``, and the world is mirrored with the cameras:
    ``w2c -> F w2c F`` with ``F = diag(-1, 1, 1, 1)``, which stays rigid and keeps context view 0
    the identity; depth, near and far are unchanged.
    """
    W = e.context_images.shape[-1]
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    Fk = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))

    def K_(K: Tensor) -> Tensor:
        out = Fk @ K @ Fk  # negates the skew, keeps fx and fy positive
        out[..., 0, 2] = W - K[..., 0, 2]
        return out

    flip = lambda t: None if t is None else t.flip(-1)
    return dataclasses.replace(
        e, context_images=flip(e.context_images), context_K=K_(e.context_K), context_w2c=F @ e.context_w2c @ F,
        context_depth=flip(e.context_depth), context_sparse=flip(e.context_sparse),
        context_points=flip(e.context_points),
        target_images=flip(e.target_images), target_K=K_(e.target_K),
        target_w2c=F @ e.target_w2c @ F, target_depth=flip(e.target_depth))


def _stack_depth(examples: Sequence[Example], attr: str) -> Tensor | None:
    depths = [getattr(e, attr) for e in examples]
    if all(d is None for d in depths):
        return None
    like = next(d for d in depths if d is not None)
    return torch.stack([torch.zeros_like(like) if d is None else d for d in depths])


def collate(examples: Sequence[Example]) -> Batch:
    """Stack examples (same V, T and image size) into a :class:`Batch`."""
    first = examples[0]
    shapes = {(e.context_images.shape, e.target_images.shape) for e in examples}
    if len(shapes) != 1:
        raise ValueError(f"cannot batch examples of different view counts or sizes: {sorted(map(str, shapes))}")
    H, W = first.context_images.shape[-2:]
    stack = lambda attr: torch.stack([getattr(e, attr) for e in examples])
    context = Views(stack("context_images"), Cameras(stack("context_K"), stack("context_w2c"), H, W),
                    stack("context_near"), stack("context_far"), _stack_depth(examples, "context_sparse"))
    return Batch(context=context, target_cameras=Cameras(stack("target_K"), stack("target_w2c"), H, W),
                 target_images=stack("target_images"), target_near=stack("target_near"),
                 target_far=stack("target_far"), target_depth=_stack_depth(examples, "target_depth"),
                 context_depth=_stack_depth(examples, "context_depth"),
                 scale=torch.tensor([e.scale for e in examples], dtype=torch.float32),
                 regimes=[e.regime for e in examples], item_ids=[e.item_id for e in examples],
                 context_points=_stack_depth(examples, "context_points"))


def worker_init(_worker_id: int = 0) -> None:
    """Data-loader worker set-up: one thread (see the module docstring). Workers ignore SIGINT and
    SIGTERM so a Ctrl-C or a `kill` of the whole process group reaches only the trainer, which
    checkpoints and shuts its workers down (a worker dying first would abort it unsaved)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
