"""SfM points as a training input: simulated for procedural items, thinned and dropped for all.

A backbone with ``sparse_depth_input`` must work with the points a real capture has, with fewer,
and with none (a Scene without points, a user who turns them off). :class:`SparseDepthDataset`
wraps any training dataset and gives every item's context views an ``Example.context_sparse``:

- real Scenes bring the points their views observe (``prepare_views`` rasterizes them);
- procedural items have no SfM, so points are simulated from the ground-truth depth: a few
  hundred pixels a view (the density real captures give at 128²: 0.2–3 % of the pixels), a small
  relative depth noise, and a share of gross outliers (mis-triangulated tracks), spread in log
  depth over the view's near–far range;
- then, for every item, all points are dropped with probability ``drop_all`` and otherwise each
  is kept with a probability drawn from ``[keep_min, 1]``, so density varies across items.

Every draw is seeded by the item id, so a batch stays a pure function of its ids (resume, DDP).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from pipelines.training.data import Example

__all__ = ["SparseAugment", "SparseDepthDataset", "simulate_sparse_depth", "thin_sparse_depth"]


@dataclass(frozen=True)
class SparseAugment:
    drop_all: float = 0.3  # share of items shown no points at all
    keep_min: float = 0.2  # otherwise each point is kept with a probability drawn from [keep_min, 1]
    density: tuple[float, float] = (0.002, 0.03)  # simulated points a view, as a share of its pixels
    noise: float = 0.01  # relative depth noise of a simulated point (1 σ)
    outliers: float = 0.05  # share of simulated points at a random depth in [near, far]
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_all", "keep_min", "outliers"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"SparseAugment.{name} must lie in [0, 1], got {value}")
        lo, hi = self.density
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"SparseAugment.density must be 0 <= low <= high <= 1, got {self.density}")


def simulate_sparse_depth(depth: Tensor, near: Tensor, far: Tensor, aug: SparseAugment,
                          rng: np.random.Generator) -> Tensor:
    """``(V, H, W)`` sparse depth drawn from GT ``depth`` ``(V, H, W)`` (0 = unknown), near/far ``(V,)``."""
    V, H, W = depth.shape
    out = torch.zeros_like(depth, dtype=torch.float32)
    for v in range(V):
        valid = np.flatnonzero((depth[v] > 0).numpy().reshape(-1))
        if valid.size == 0:
            continue
        n = min(valid.size, max(1, int(round(rng.uniform(*aug.density) * H * W))))
        idx = rng.choice(valid, n, replace=False)
        z = depth[v].reshape(-1)[idx].double().numpy() * np.exp(rng.normal(0.0, aug.noise, n))
        wild = rng.random(n) < aug.outliers
        lo, hi = np.log(float(near[v])), np.log(float(far[v]))
        z[wild] = np.exp(rng.uniform(lo, hi, int(wild.sum())))
        out[v].view(-1)[torch.from_numpy(idx)] = torch.from_numpy(z).float()
    return out


def thin_sparse_depth(sparse: Tensor, aug: SparseAugment, rng: np.random.Generator) -> Tensor | None:
    """``sparse`` ``(V, H, W)`` with every point dropped (probability ``drop_all``: None) or each kept with one
    probability drawn from ``[keep_min, 1]``."""
    if rng.random() < aug.drop_all:
        return None
    keep = rng.uniform(aug.keep_min, 1.0)
    mask = torch.from_numpy(rng.random(tuple(sparse.shape)) < keep)
    return torch.where(mask, sparse, torch.zeros_like(sparse))


class SparseDepthDataset(Dataset):
    """``dataset[i]`` with ``context_sparse`` set as the module docstring says."""

    def __init__(self, dataset: Dataset, aug: SparseAugment | None = None) -> None:
        self.dataset, self.aug = dataset, aug or SparseAugment()

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item_id: int) -> Example:
        example = self.dataset[item_id]
        rng = np.random.default_rng([self.aug.seed, 0x737061, int(item_id)])
        sparse = example.context_sparse
        if sparse is None and example.context_depth is not None:
            sparse = simulate_sparse_depth(example.context_depth, example.context_near, example.context_far,
                                           self.aug, rng)
        if sparse is not None:
            sparse = thin_sparse_depth(sparse, self.aug, rng)
        return dataclasses.replace(example, context_sparse=sparse)
