"""Mixed training data: real posed Scenes plus the procedural generator.

:class:`MixedDataset` serves item ``i`` from the real Scenes with probability ``real_fraction``
(a coin seeded by ``(seed, i)``, so the choice, like everything else, is a pure function of the
id) and from the procedural dataset otherwise. Real items get

- views in a spatial order (:func:`spatial_order`): photo folders need not be in capture order
  (hash-named phone photos, ``1.jpg, 10.jpg, 2.jpg``), and ``SceneDataset`` draws context views
  a capture-order gap apart with the targets between them. Once per scene the views are reordered
  by a nearest-neighbour chain over the camera centres when that chain is clearly shorter than the
  stored order (ordered captures, rings included, keep their order);
- photometric augmentation (:class:`PhotometricJitter`): one brightness gain, contrast and colour
  balance per item, applied identically to context and target views so the target stays
  predictable from the context;
- a horizontal flip (``SceneDataset``'s ``flip_probability``; geometry flipped exactly).

:func:`find_scenes` expands ``--real-scenes`` arguments (Scene folders, or folders of Scene folders).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from pipelines.training.data import Example, SceneDataset
from pointweave.errors import SceneError
from pointweave.scene import SCENE_FILE, Scene

__all__ = ["PhotometricJitter", "MixedDataset", "spatial_order", "order_scene", "find_scenes", "real_scene_dataset"]


# ------------------------------------------------------------------------------------ view order
def _path_length(centers: np.ndarray, order: Sequence[int]) -> float:
    c = centers[list(order)]
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if len(c) > 1 else 0.0


def _nn_chain(D: np.ndarray, start: int) -> list[int]:
    n = len(D)
    seen = np.zeros(n, dtype=bool)
    order = [start]
    seen[start] = True
    for _ in range(n - 1):
        d = np.where(seen, np.inf, D[order[-1]])
        nxt = int(np.argmin(d))
        order.append(nxt)
        seen[nxt] = True
    return order


def spatial_order(centers: np.ndarray, keep_ratio: float = 0.8) -> list[int]:
    """A view order whose neighbours are close in space.

    The shortest of the nearest-neighbour chains over the camera ``centers`` ``(N, 3)`` (one from
    every start view) is returned when it is shorter than ``keep_ratio`` times the path of the
    stored order; otherwise the stored order ``[0, N)`` is kept.
    """
    centers = np.asarray(centers, dtype=np.float64)
    n = len(centers)
    identity = list(range(n))
    if n < 3:
        return identity
    D = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    starts = range(n) if n <= 200 else np.linspace(0, n - 1, 200).astype(int)
    best = min((_nn_chain(D, int(s)) for s in starts), key=lambda o: _path_length(centers, o))
    if _path_length(centers, best) < keep_ratio * _path_length(centers, identity):
        return best
    return identity


def order_scene(scene: Scene, keep_ratio: float = 0.8) -> Scene:
    """``scene`` with its views in :func:`spatial_order` (the same Scene when the order is kept)."""
    order = spatial_order(scene.centers(), keep_ratio)
    return scene if order == list(range(len(scene))) else scene.select(order)


def find_scenes(paths: Sequence[str | os.PathLike], min_views: int = 4) -> list[Path]:
    """Scene folders named by ``paths``: a Scene folder itself, or every Scene folder directly
    inside a folder (hidden ones and those with fewer than ``min_views`` views skipped)."""
    found: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if (path / SCENE_FILE).exists():
            found.append(path)
            continue
        if not path.is_dir():
            raise SceneError(f"{path}: not a Scene folder nor a folder of Scene folders")
        children = [c for c in sorted(path.iterdir())
                    if c.is_dir() and not c.name.startswith(".") and (c / SCENE_FILE).exists()]
        for child in children:
            if len(Scene.load(child, check_images=False)) >= min_views:
                found.append(child)
        if not children:
            raise SceneError(f"{path}: no Scene folders (with {SCENE_FILE}) inside")
    if not found:
        raise SceneError(f"no Scene with >= {min_views} views in {[str(p) for p in paths]}")
    return found


# ------------------------------------------------------------------------------------ augmentation
@dataclass
class PhotometricJitter:
    """One small photometric change per item, the same for every view of it.

    ``image -> clip((gain * colour * image - m) * contrast + m)`` with ``m`` the mean of the
    item's context images after gain and colour (one scalar per item), ``log gain ~ N(0,
    brightness)``, ``log contrast ~ N(0, contrast)``, per-channel ``log colour ~ N(0, colour)``
    (normalized to a geometric mean of 1), each clipped at 2 sigma.
    """

    brightness: float = 0.10
    contrast: float = 0.08
    colour: float = 0.03

    def draw(self, rng: np.random.Generator) -> tuple[float, float, np.ndarray]:
        clip = lambda x, s: float(np.clip(x, -2 * s, 2 * s))
        gain = float(np.exp(clip(rng.normal(0, self.brightness), self.brightness))) if self.brightness else 1.0
        contrast = float(np.exp(clip(rng.normal(0, self.contrast), self.contrast))) if self.contrast else 1.0
        if self.colour:
            log_c = np.clip(rng.normal(0, self.colour, 3), -2 * self.colour, 2 * self.colour)
            colour = np.exp(log_c - log_c.mean())
        else:
            colour = np.ones(3)
        return gain, contrast, colour

    def apply(self, e: Example, rng: np.random.Generator) -> Example:
        gain, contrast, colour = self.draw(rng)
        scale = torch.tensor(gain * colour, dtype=e.context_images.dtype).view(3, 1, 1)
        pivot = float((e.context_images * scale).mean())

        def f(images: torch.Tensor) -> torch.Tensor:
            return ((images * scale - pivot) * contrast + pivot).clamp(0, 1)

        return dataclasses.replace(e, context_images=f(e.context_images), target_images=f(e.target_images))


# ------------------------------------------------------------------------------------ datasets
def real_scene_dataset(scene_dirs: Sequence[str | os.PathLike | Scene], size: tuple[int, int], num_context: int = 2,
                       num_target: int = 1, gap: tuple[int, int] = (2, 5), seed: int = 0,
                       flip_probability: float = 0.5, reorder: bool = True) -> SceneDataset:
    """A :class:`SceneDataset` over ``scene_dirs`` with each scene's views in :func:`spatial_order`."""
    scenes = [d if isinstance(d, Scene) else Scene.load(d) for d in scene_dirs]
    if reorder:
        scenes = [order_scene(s) for s in scenes]
    return SceneDataset(scenes, size=size, num_context=num_context, num_target=num_target, gap=gap, seed=seed,
                        flip_probability=flip_probability)


DEFAULT_JITTER = PhotometricJitter()  # None: no jitter


class MixedDataset(Dataset):
    """Item ``i``: real (``real[i]`` + :class:`PhotometricJitter`) with probability ``real_fraction``,
    procedural (``procedural[i]``) otherwise; deterministic per id. Real items have ``regime``
    ``"real"`` and no depth (0 = unknown once batched with procedural items)."""

    def __init__(self, procedural: Dataset, real: Dataset | None, real_fraction: float = 0.5, seed: int = 0,
                 jitter: PhotometricJitter | None = DEFAULT_JITTER) -> None:
        if not 0.0 <= real_fraction <= 1.0:
            raise ValueError(f"real_fraction must lie in [0, 1], got {real_fraction}")
        if real is None and real_fraction > 0:
            raise ValueError("real_fraction > 0 needs a real dataset")
        self.procedural, self.real = procedural, real
        self.real_fraction, self.seed, self.jitter = real_fraction, seed, jitter

    def __len__(self) -> int:
        return 2 ** 31 - 1

    def _rng(self, item_id: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 0x6D6978, int(item_id)])

    def is_real(self, item_id: int) -> bool:
        if self.real is None or self.real_fraction <= 0:
            return False
        return bool(self._rng(item_id).random() < self.real_fraction)

    def __getitem__(self, item_id: int) -> Example:
        item_id = int(item_id)
        if not self.is_real(item_id):
            return self.procedural[item_id]
        rng = self._rng(item_id)
        rng.random()  # the coin
        example = self.real[item_id]
        if self.jitter is not None:
            example = self.jitter.apply(example, rng)
        return dataclasses.replace(example, regime="real")
