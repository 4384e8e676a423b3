"""Sanity check of the cached real training Scenes (``scripts/ingest_train.py``) through ``SceneDataset``.

For every cached Scene (or the named ones, or one split of ``pipelines.training.real_split``): load it, build
``pipelines.training.data.SceneDataset`` at ``--size`` (default 64x64), draw ``--items`` items and check the
shapes, that every tensor is finite, images lie in [0, 1], 0 < near < far, rotations are orthonormal
and the scale is positive; then draw items from one dataset over all usable Scenes and collate a
batch. Scenes with too few registered views for the context/target count are reported and left out.
Not a test (the data lives outside the repository); exits 1 when a check fails.

    OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python scripts/check_train_scenes.py [SCENE ...]
        [--cache /work/cache/train_scenes] [--split validation|training] [--size 64x64] [--items 4]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from pipelines.sizes import size_type
from pipelines.training.data import SceneDataset, collate
from pointweave.errors import PointWeaveError
from pointweave.scene import Scene

DEFAULT_CACHE = Path("/work/cache/train_scenes")


def check_example(e, V: int, T: int, H: int, W: int) -> list[str]:
    """Problems of one Example (empty list: fine)."""
    problems = []
    expect = {"context_images": (V, 3, H, W), "context_K": (V, 3, 3), "context_w2c": (V, 4, 4),
              "context_near": (V,), "context_far": (V,), "target_images": (T, 3, H, W),
              "target_K": (T, 3, 3), "target_w2c": (T, 4, 4), "target_near": (T,), "target_far": (T,)}
    for name, shape in expect.items():
        t = getattr(e, name)
        if tuple(t.shape) != shape:
            problems.append(f"{name} has shape {tuple(t.shape)}, expected {shape}")
        elif not torch.isfinite(t).all():
            problems.append(f"{name} has non-finite values")
    for name in ("context_depth", "target_depth"):
        t = getattr(e, name)
        if t is not None and not torch.isfinite(t).all():
            problems.append(f"{name} has non-finite values")
    for name in ("context_images", "target_images"):
        t = getattr(e, name)
        if t.numel() and (t.min() < 0 or t.max() > 1):
            problems.append(f"{name} outside [0, 1]: {float(t.min()):.3f}..{float(t.max()):.3f}")
        if t.numel() and float(t.std()) < 1e-3:
            problems.append(f"{name} is constant (std {float(t.std()):.2g})")
    for side in ("context", "target"):
        near, far = getattr(e, f"{side}_near"), getattr(e, f"{side}_far")
        if near.numel() and not ((near > 0).all() and (far > near).all()):
            problems.append(f"{side} near/far not 0 < near < far: {near.tolist()} / {far.tolist()}")
        R = getattr(e, f"{side}_w2c")[:, :3, :3].double()
        if R.numel() and not torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand_as(R),
                                            atol=1e-4):
            problems.append(f"{side} rotations not orthonormal")
        K = getattr(e, f"{side}_K")
        if K.numel() and not ((K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()):
            problems.append(f"{side} focal lengths not positive")
    if not (np.isfinite(e.scale) and e.scale > 0):
        problems.append(f"scale {e.scale} not positive and finite")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes", nargs="*", help="capture names (default: every cached Scene)")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--split", choices=("validation", "training"), default=None,
                        help="only the captures of this split of pipelines.training.real_split")
    parser.add_argument("--size", type=size_type(), default=(64, 64), metavar="WxH")
    parser.add_argument("--items", type=int, default=4, help="items drawn per Scene")
    parser.add_argument("--context", type=int, default=2)
    parser.add_argument("--targets", type=int, default=1)
    parser.add_argument("--sheet", type=Path, default=None,
                        help="also save a PNG: one row per Scene, its first item's context then target views")
    args = parser.parse_args(argv)

    cached = sorted(p.name for p in args.cache.glob("*") if (p / "scene.json").is_file())
    names = args.scenes or cached
    if args.split:
        from pipelines.training import real_split

        wanted = real_split.VALIDATION if args.split == "validation" else real_split.TRAINING
        names = [n for n in names if n in wanted]
        missing = [n for n in wanted if n not in cached]
        if missing:
            print(f"not cached yet ({args.split}): {', '.join(missing)}")
    if not names:
        print(f"no cached Scenes to check in {args.cache}")
        return 1
    H, W = args.size
    V, T = args.context, args.targets
    failures, usable, rows = 0, [], []
    print(f"{'scene':<16}{'views':>6}{'near/far':>10}  {'items':>5}  {'s/item':>7}  result")
    for name in names:
        folder = args.cache / name
        try:
            scene = Scene.load(folder)
        except (PointWeaveError, OSError, ValueError) as err:
            print(f"{name:<16}{'—':>6}{'—':>10}  {'—':>5}  {'—':>7}  FAIL: cannot load: {err}")
            failures += 1
            continue
        has_nf = all(v.near is not None and v.far is not None for v in scene.views)
        if len(scene) < V + min(T, 1):
            print(f"{name:<16}{len(scene):>6}{str(has_nf):>10}  {'—':>5}  {'—':>7}  skipped: {len(scene)} views "
                  f"< {V} context + {T} target")
            continue
        try:
            dataset = SceneDataset([scene], (H, W), num_context=V, num_target=T, seed=0)
            t0 = time.perf_counter()
            examples = [dataset[i] for i in range(args.items)]
            per_item = (time.perf_counter() - t0) / max(1, args.items)
        except Exception as err:  # noqa: BLE001 - the point is to see what breaks
            print(f"{name:<16}{len(scene):>6}{str(has_nf):>10}  {'—':>5}  {'—':>7}  FAIL: {type(err).__name__}: {err}")
            failures += 1
            continue
        problems = sorted({p for e in examples for p in check_example(e, V, T, H, W)})
        status = "ok" if not problems else "FAIL: " + "; ".join(problems)
        failures += bool(problems)
        print(f"{name:<16}{len(scene):>6}{str(has_nf):>10}  {len(examples):>5}  {per_item:>7.3f}  {status}")
        if not problems:
            usable.append(scene)
            rows.append(torch.cat([examples[0].context_images, examples[0].target_images]))
    if usable:
        dataset = SceneDataset(usable, (H, W), num_context=V, num_target=T, seed=1)
        examples = [dataset[i] for i in range(max(len(usable), 4))]
        batch = collate(examples)
        shapes = (tuple(batch.context.images.shape), tuple(batch.target_images.shape))
        finite = bool(torch.isfinite(batch.context.images).all() and torch.isfinite(batch.target_images).all())
        print(f"mixed dataset over {len(usable)} Scenes: batch context {shapes[0]}, targets {shapes[1]}, "
              f"finite {finite}")
        failures += not finite
    if args.sheet and rows:
        from PIL import Image

        width = max(r.shape[0] for r in rows)
        grid = torch.ones(len(rows), width, 3, H, W)
        for k, r in enumerate(rows):
            grid[k, :r.shape[0]] = r
        grid = grid.permute(0, 3, 1, 4, 2).reshape(len(rows) * H, width * W, 3)
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((grid.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(args.sheet)
        print(f"contact sheet: {args.sheet}")
    print("OK" if not failures else f"{failures} Scene(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
