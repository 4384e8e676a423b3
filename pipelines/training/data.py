"""Training data: procedural samples or a user's posed Scenes -> normalized training batches.

Every item is addressed by an integer id and is a pure function of it, so a batch depends
only on its ids (the trainer's resume and multi-process split rely on this).

- :class:`ProceduralDataset` generates samples on the fly (``synth.scenes``);
- :func:`build_pool` / :class:`PoolDataset` pre-generate samples into ``.pt`` files (atomic,
  read back with ``torch.load(weights_only=True)``) and serve them by id modulo the pool size;
- :class:`SceneDataset` draws context/target views from Scene folders (real posed photos).

Each item becomes an :class:`Example` in the LagerNVS-normalized frame of its context views
(context view 0 = identity, translations, depths, near and far divided by the returned
scale); :func:`collate` stacks examples into a :class:`Batch` in the model's format
(:mod:`pipelines.training.batches`, re-exported here). Data-loader workers run single-threaded
(``worker_init``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from pipelines.training.batches import Batch, Example, collate, example_from_sample, flip_example, worker_init
from pointweave.atomic import atomic_file
from pointweave.errors import DegenerateCamerasError, PointWeaveError, SceneError
from pointweave.scene import Scene
from pointweave.views import center_crop_box, prepare_views
from synth.scenes import ProceduralConfig, Sample, generate_sample
from synth.textures import texture_bank

# the item and batch types are re-exported: callers import the whole data pipeline from here
__all__ = ["Example", "Batch", "example_from_sample", "flip_example", "collate", "worker_init", "ProceduralDataset",
           "PoolDataset", "SceneDataset", "build_pool", "StepSampler", "make_loader", "LoaderBatchFn",
           "procedural_batch_fn", "batch_fn_for",
           "POOL_META"]

POOL_META = "pool.json"


# ------------------------------------------------------------------------------------ datasets
class ProceduralDataset(Dataset):
    """Procedural samples generated on the fly: item ``i`` is ``generate_sample(i, cfg)``.

    The texture bank is built here, once, so forked data-loader workers share it instead of each
    spending seconds building their own.
    """

    def __init__(self, cfg: ProceduralConfig, length: int = 2 ** 31 - 1) -> None:
        self.cfg = cfg
        self.length = length
        texture_bank(cfg.texture_seed)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, item_id: int) -> Example:
        return example_from_sample(generate_sample(int(item_id), self.cfg), int(item_id))


def _pool_file(pool_dir: Path, seed: int) -> Path:
    return pool_dir / f"{seed:010d}.pt"


def _write_pool_item(args: tuple[str, int, ProceduralConfig]) -> int:
    pool_dir, seed, cfg = args
    path = _pool_file(Path(pool_dir), seed)
    if not path.exists():
        sample = generate_sample(seed, cfg)
        with atomic_file(path) as tmp:
            torch.save(sample.to_dict(), tmp)
    return seed


def _config_record(cfg: ProceduralConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def build_pool(pool_dir: str | os.PathLike, cfg: ProceduralConfig, seeds: Sequence[int], num_workers: int = 1,
               progress: bool = True) -> Path:
    """Generate the samples ``seeds`` into ``pool_dir`` (one ``.pt`` per seed, written atomically).

    Resumable: existing files are kept. Refuses a folder made with another config, since mixing
    would silently train on the wrong sizes or regimes.
    """
    pool_dir = Path(pool_dir)
    pool_dir.mkdir(parents=True, exist_ok=True)
    meta_path = pool_dir / POOL_META
    record = _config_record(cfg)
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("config") != record:
            raise PointWeaveError(f"{meta_path}: this pool was generated with another ProceduralConfig; "
                                  "use a new folder or delete this one")
    else:
        with atomic_file(meta_path) as tmp:
            tmp.write_text(json.dumps({"config": record}, indent=1))
    todo = [s for s in seeds if not _pool_file(pool_dir, s).exists()]
    if todo:
        texture_bank(cfg.texture_seed)  # built once here and inherited by forked workers
    jobs = [(str(pool_dir), int(s), cfg) for s in todo]
    bar = tqdm(total=len(jobs), desc="procedural pool", unit="sample", disable=not progress)
    if num_workers <= 1:
        worker_init()
        for job in jobs:
            _write_pool_item(job)
            bar.update()
    else:
        with ProcessPoolExecutor(num_workers, initializer=worker_init) as pool:
            for _ in pool.map(_write_pool_item, jobs, chunksize=4):
                bar.update()
    bar.close()
    return pool_dir


class PoolDataset(Dataset):
    """Pre-generated samples in ``pool_dir``; item ``i`` is the pool's ``i % len(pool)``-th file
    (sorted by seed), so any id range cycles through the pool deterministically."""

    def __init__(self, pool_dir: str | os.PathLike) -> None:
        self.pool_dir = Path(pool_dir)
        self.files = sorted(self.pool_dir.glob("*.pt"))
        if not self.files:
            raise PointWeaveError(f"{self.pool_dir}: no pool files (*.pt); build the pool first "
                                  "(pipelines.training.data.build_pool)")

    def __len__(self) -> int:
        return len(self.files)

    def sample(self, item_id: int) -> Sample:
        path = self.files[int(item_id) % len(self.files)]
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # truncated or foreign file
            raise PointWeaveError(f"{path}: unreadable pool file ({err}); delete it and rebuild the pool") from None
        return Sample.from_dict(data)

    def __getitem__(self, item_id: int) -> Example:
        return example_from_sample(self.sample(item_id), int(item_id))


def _fit_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """The crop/resize of :func:`pointweave.views.fit_image` for a depth map ``(H0, W0)``; nearest
    neighbour so no depth is invented across an edge (0 stays 'unknown')."""
    h0, w0 = depth.shape
    left, top, cw, ch = center_crop_box(h0, w0, height, width)
    crop = np.ascontiguousarray(depth[top:top + ch, left:left + cw], dtype=np.float32)
    return cv2.resize(crop, (width, height), interpolation=cv2.INTER_NEAREST)


class SceneDataset(Dataset):
    """Training items from posed Scene folders (a user's real scenes train with the same code).

    Item ``i`` uses scene ``i % len(scenes)`` and a draw seeded by ``(seed, i)``: ``num_context``
    views spanning a capture-order gap in ``gap`` (clipped to the scene), targets between them.
    Images are centre-cropped and resized to ``size`` (``prepare_views``); GT depth is used when
    the Scene has it.
    """

    def __init__(self, scene_dirs: Sequence[str | os.PathLike | Scene], size: tuple[int, int], num_context: int = 2,
                 num_target: int = 1, gap: tuple[int, int] = (2, 8), seed: int = 0,
                 flip_probability: float = 0.0) -> None:
        if not scene_dirs:
            raise SceneError("SceneDataset needs at least one Scene folder")
        self.scenes = [d if isinstance(d, Scene) else Scene.load(d) for d in scene_dirs]
        need = num_context + min(num_target, 1)
        for scene in self.scenes:
            if len(scene) < need:
                raise SceneError(f"{scene.root}: {len(scene)} views, but {num_context} context views and a target "
                                 f"need at least {need}; use fewer context views or ingest more photos of it")
        self.size, self.num_context, self.num_target = size, num_context, num_target
        self.gap, self.seed = gap, seed
        self.flip_probability = flip_probability

    def __len__(self) -> int:
        return 2 ** 31 - 1

    def pick_views(self, scene: Scene, rng: np.random.Generator) -> tuple[list[int], list[int]]:
        n, V, T = len(scene), self.num_context, self.num_target
        lo = max(self.gap[0], V - 1 + (1 if T else 0))
        hi = max(min(self.gap[1], n - 1), lo)
        gap = min(int(rng.integers(lo, hi + 1)), n - 1)
        first = int(rng.integers(0, n - gap))
        context = sorted({int(round(x)) for x in np.linspace(first, first + gap, V)})
        between = [i for i in range(first, first + gap + 1) if i not in context] or context
        targets = [int(x) for x in rng.choice(between, T, replace=len(between) < T)] if T else []
        return context, sorted(targets)

    def __getitem__(self, item_id: int) -> Example:
        scene = self.scenes[int(item_id) % len(self.scenes)]
        rng = np.random.default_rng([self.seed, int(item_id)])
        for attempt in range(8):  # a draw whose context cameras coincide is redrawn, deterministically
            context, targets = self.pick_views(scene, rng)
            try:
                ctx, tgt, sim = prepare_views(scene, context, targets, self.size)
                break
            except DegenerateCamerasError:
                if attempt == 7:
                    raise
        H, W = self.size

        def depths(indices: list[int]) -> Tensor | None:
            if not all(scene.views[i].depth for i in indices):
                return None
            maps = [_fit_depth(np.load(Path(scene.root) / scene.views[i].depth), H, W) for i in indices]
            return torch.from_numpy(np.stack(maps)) / sim.scale

        empty = tgt is None
        example = Example(
            context_images=ctx.images[0], context_K=ctx.cameras.K[0], context_w2c=ctx.cameras.w2c[0],
            context_near=ctx.near[0], context_far=ctx.far[0], context_depth=depths(context),
            target_images=torch.zeros(0, 3, H, W) if empty else tgt.images[0],
            target_K=torch.zeros(0, 3, 3) if empty else tgt.cameras.K[0],
            target_w2c=torch.zeros(0, 4, 4) if empty else tgt.cameras.w2c[0],
            target_near=torch.zeros(0) if empty else tgt.near[0], target_far=torch.zeros(0) if empty else tgt.far[0],
            target_depth=depths(targets) if targets else None, scale=float(sim.scale), regime="scene",
            item_id=int(item_id), context_sparse=None if ctx.sparse_depth is None else ctx.sparse_depth[0],
            context_points=None if ctx.sparse_depth is None else ctx.sparse_depth[0])
        return flip_example(example) if rng.random() < self.flip_probability else example


# ------------------------------------------------------------------------------------ loading
class StepSampler:
    """Yields the id lists a trainer asks for: step ``s`` of rank ``r`` gets
    ``offset + s * global_batch + r * local_batch + [0, local_batch)`` (``pipelines.training.train``'s rule)."""

    def __init__(self, offset: int, global_batch: int, rank: int = 0, world: int = 1, start_step: int = 0,
                 num_steps: int | None = None) -> None:
        if global_batch % world:
            raise ValueError(f"global batch {global_batch} is not divisible by {world} processes")
        self.offset, self.global_batch, self.rank, self.world = offset, global_batch, rank, world
        self.local = global_batch // world
        self.start_step, self.num_steps = start_step, num_steps

    def ids(self, step: int) -> list[int]:
        base = self.offset + step * self.global_batch + self.rank * self.local
        return list(range(base, base + self.local))

    def step_of(self, ids: Sequence[int]) -> int:
        return (ids[0] - self.offset - self.rank * self.local) // self.global_batch

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        while self.num_steps is None or step < self.start_step + self.num_steps:
            yield self.ids(step)
            step += 1

    def __len__(self) -> int:
        return self.num_steps if self.num_steps is not None else 2 ** 31 - 1


def make_loader(dataset: Dataset, batch_sampler, num_workers: int = 2, prefetch_factor: int = 4) -> DataLoader:
    """A DataLoader over id lists with single-threaded workers and :func:`collate`."""
    extra = {"prefetch_factor": prefetch_factor, "persistent_workers": True} if num_workers > 0 else {}
    return DataLoader(dataset, batch_sampler=batch_sampler, num_workers=num_workers, collate_fn=collate,
                      worker_init_fn=worker_init, **extra)


class LoaderBatchFn:
    """``ids -> Batch`` for ``pipelines.training.train.Trainer``, prefetched by DataLoader workers.

    Workers run ahead along the trainer's id sequence (:class:`StepSampler`); a request for ids
    off that sequence (a resume at another step) restarts the workers there, and the result is
    the same either way since every item is a function of its id.
    """

    def __init__(self, dataset: Dataset, sampler: StepSampler, num_workers: int = 2) -> None:
        self.dataset, self.sampler, self.num_workers = dataset, sampler, num_workers
        self._iter: Iterator[Batch] | None = None
        self._next_step: int | None = None

    def _restart(self, step: int) -> None:
        sampler = StepSampler(self.sampler.offset, self.sampler.global_batch, self.sampler.rank,
                              self.sampler.world, start_step=step)
        self._iter = iter(make_loader(self.dataset, sampler, self.num_workers))
        self._next_step = step

    def __call__(self, ids: Sequence[int]) -> Batch:
        ids = list(ids)
        if self.num_workers <= 0:
            return collate([self.dataset[i] for i in ids])
        step = self.sampler.step_of(ids)
        if self.sampler.ids(step) != ids:
            return collate([self.dataset[i] for i in ids])
        if self._iter is None or self._next_step != step:
            self._restart(step)
        batch = next(self._iter)
        self._next_step = step + 1
        return batch


def procedural_batch_fn(cfg: ProceduralConfig, sampler: StepSampler, pool_dir: str | os.PathLike | None = None,
                        pool_size: int = 2000, num_workers: int = 2) -> LoaderBatchFn:
    """The trainer's ``batch_fn`` for procedural data.

    With ``pool_dir`` the samples ``sampler.offset + [0, pool_size)`` are generated there first
    (resumable) and then read back, cycling: reading the pool is much faster than generating, and
    generation would compete with training for the cores. Without it, ``num_workers`` single-threaded
    workers generate on the fly (every step sees a new scene).
    """
    if pool_dir is None:
        return LoaderBatchFn(ProceduralDataset(cfg), sampler, num_workers)
    build_pool(pool_dir, cfg, range(sampler.offset, sampler.offset + pool_size), num_workers=max(num_workers, 1))
    return LoaderBatchFn(PoolDataset(pool_dir), sampler, num_workers)


def batch_fn_for(dataset: Dataset) -> Callable[[Sequence[int]], Batch]:
    """In-process ``ids -> Batch`` (no workers): for tests, evaluation and tiny runs."""
    return lambda ids: collate([dataset[i] for i in ids])
