#!/usr/bin/env python3
"""Pack real Scenes for a GPU burst (``scripts/gpu_burst.sh pack``): small copies a device call can carry.

The device machine sees a copy of the git working tree plus a few carried ignored folders (64 MiB in all),
not ``/work/cache`` or ``../shared``. This copies the training captures of
``pipelines.training.real_split.TRAINING`` and the held-out ``VALIDATION`` captures found in ``--scenes``
(``scripts/ingest_train.py``'s cache) into ``--out`` (default ``runs/burst_pack``, ignored by git):

- training Scenes with the short side at ``--train-short-side`` (144: the trainer crops its 128² square from the
  short side, so it downscales a little and never upsamples); held-out Scenes at ``--eval-short-side`` (288, for
  ``pointweave eval`` at 256²); photos already smaller keep their size;
- images as JPEG, intrinsics rescaled, near/far kept, depth maps dropped (real captures have none);
- the SfM points as ``sparse_points.npz`` (a COLMAP ``sparse/`` model needs pycolmap to read, which the device
  machine lacks);
- ``pack.json``: what is in the pack, its size and where it came from.

A held-out capture is never packed for training. The pack is built under a temporary name and renamed into
place only when complete and under ``--cap-mb``. ``--wheels`` adds pip wheels for the packages the device's
python may lack (``gpu_burst.py``'s preflight installs them there only when an import fails).

    .venv/bin/python scripts/burst_pack.py --scenes /work/cache/train_scenes -o runs/burst_pack [--overwrite]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from gpu_burst import DEFAULT_PACK, FORMAT, MANIFEST, WHEELS, OneLineParser  # the run phase's, beside this

from pipelines.training.real_split import TRAINING, VALIDATION
from pointweave.atomic import atomic_dir, check_output
from pointweave.cameras import resize_intrinsics
from pointweave.errors import PointWeaveError
from pointweave.images import save_image
from pointweave.scene import SCENE_FILE, Scene, View
from pointweave.scene_points import POINTS_FILE, load_view_points, write_points_npz

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = Path(os.environ.get("BURST_SCENES", "/work/cache/train_scenes"))
DEVICE_TREE_MIB = 64  # what one device call carries: working tree + carried folders
MIN_TRAIN_VIEWS = 4   # pointweave train --real-scenes passes over smaller Scenes inside a folder
MIN_EVAL_VIEWS = 3    # one gap-2 triplet


@dataclass(frozen=True)
class PackConfig:
    scenes: Path = DEFAULT_SCENES
    out: Path = DEFAULT_PACK
    train: tuple[str, ...] | None = None  # capture names (None: every TRAINING capture found in scenes)
    eval: tuple[str, ...] | None = None   # None: every VALIDATION capture found
    train_short_side: int = 144
    eval_short_side: int = 288
    cap_mb: float = 50.0
    quality: int = 92
    wheels: bool = False
    overwrite: bool = False


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def pack_scene(src: Path, dst: Path, short_side: int, quality: int) -> dict:
    """Copy the Scene ``src`` into ``dst`` with each photo's short side at most ``short_side`` px; returns its
    record."""
    scene = Scene.load(src)
    points = load_view_points(src)
    (dst / "images").mkdir(parents=True)
    views = []
    for i, view in enumerate(scene.views):
        image = scene.load_image(i)  # EXIF orientation applied: width/height below are as displayed
        h, w = image.shape[:2]
        scale = min(1.0, short_side / min(h, w))
        nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
        if (nw, nh) != (w, h):
            image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        rel = f"images/{i:04d}.jpg"
        save_image(dst / rel, image, quality=quality)
        K = resize_intrinsics(torch.from_numpy(view.K), nw / w, nh / h).numpy()
        views.append(View(view.name, rel, nw, nh, K, view.w2c, view.near, view.far, None))
    provenance = {**scene.provenance, "burst_pack": {"source": str(src), "short_side": short_side}}
    Scene(dst, views, provenance).save(dst)
    if points:
        # one shared xyz table: a point seen by several views is stored once
        per_view = [points.get(v.name, np.zeros((0, 3))).astype(np.float32) for v in scene.views]
        xyz, inverse = np.unique(np.concatenate(per_view), axis=0, return_inverse=True)
        bounds = np.cumsum([0] + [len(p) for p in per_view])
        observed = [inverse.ravel()[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        write_points_npz(dst / POINTS_FILE, xyz, observed)
    Scene.load(dst)  # what the device will read, checked here
    return {"name": src.name, "views": len(views), "points": int(sum(len(p) for p in points.values())),
            "size": [views[0].width, views[0].height], "bytes": folder_bytes(dst)}


def choose(cfg: PackConfig) -> tuple[list[Path], list[Path]]:
    """The training and held-out Scene folders to pack; one-line errors for a bad request."""
    root = cfg.scenes
    if not root.is_dir():
        raise PointWeaveError(f"{root}: no such folder of ingested Scenes; ingest the captures first "
                              "(scripts/ingest_train.py) or pass --scenes DIR")
    held_out = set(VALIDATION)
    leaked = sorted(held_out & set(cfg.train or ()))
    if leaked:
        raise PointWeaveError(f"--train {' '.join(leaked)}: held-out captures (pipelines/training/real_split.py "
                              "VALIDATION) are never trained on; pass them to --eval instead")

    def found(names: tuple[str, ...], named: bool, least: int) -> list[Path]:
        out = []
        for name in names:
            folder = root / name
            if not (folder / SCENE_FILE).is_file():
                if named:
                    raise PointWeaveError(f"{folder}: no {SCENE_FILE}; ingest it first or leave it out")
                continue
            views = len(Scene.load(folder, check_images=False))
            if views < least:
                print(f"burst_pack: warning: {folder}: {views} views, fewer than {least}; skipped", file=sys.stderr)
                continue
            out.append(folder)
        return out

    train = found(cfg.train or TRAINING, cfg.train is not None, MIN_TRAIN_VIEWS)
    evals = found(cfg.eval or VALIDATION, cfg.eval is not None, MIN_EVAL_VIEWS)
    if not train:
        raise PointWeaveError(f"{root}: none of the training captures ({', '.join(TRAINING)}) is ingested there "
                              f"with >= {MIN_TRAIN_VIEWS} views; run scripts/ingest_train.py or pass --scenes DIR")
    if not evals:
        raise PointWeaveError(f"{root}: none of the held-out captures ({', '.join(VALIDATION)}) is ingested there; "
                              "run scripts/ingest_train.py for them or pass --eval NAME ...")
    return train, evals


def download_wheels(folder: Path) -> list[str]:
    """Wheels for the device's python (3.12, x86-64) of this venv's versions of :data:`WHEELS`."""
    from importlib.metadata import PackageNotFoundError, version

    folder.mkdir(parents=True, exist_ok=True)
    platforms = [f"--platform={p}_x86_64" for p in ("manylinux_2_28", "manylinux_2_17", "manylinux2014")]
    specs = []
    for dist in WHEELS:
        try:
            specs.append(f"{dist}=={version(dist)}")
        except PackageNotFoundError:
            specs.append(dist)
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version=3.12",
           "--implementation=cp", *platforms, "-d", str(folder), *specs]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["pip failed"])[-1]
        raise PointWeaveError(f"pip download {' '.join(specs)}: {last}; pack without --wheels")
    return sorted(p.name for p in folder.glob("*.whl"))


def tree_mib() -> float | None:
    """MiB of what a device call sends besides carried folders: tracked and untracked-not-ignored files."""
    try:
        names = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=REPO, check=True,
                               capture_output=True).stdout.split(b"\0")
    except (OSError, subprocess.CalledProcessError):
        return None
    paths = [REPO / os.fsdecode(n) for n in names if n]
    return sum(p.stat().st_size for p in paths if p.is_file()) / 2**20


def pack(cfg: PackConfig) -> dict:
    """Build the pack; returns its manifest. Nothing is left under ``cfg.out`` unless it is complete and fits."""
    train, evals = choose(cfg)
    check_output(cfg.out, cfg.overwrite)
    t0 = time.perf_counter()
    with atomic_dir(cfg.out, overwrite=cfg.overwrite) as tmp:
        records = {"train": [pack_scene(s, tmp / "train" / s.name, cfg.train_short_side, cfg.quality)
                             for s in train],
                   "eval": [pack_scene(s, tmp / "eval" / s.name, cfg.eval_short_side, cfg.quality) for s in evals]}
        wheels = download_wheels(tmp / "wheels") if cfg.wheels else []
        size = folder_bytes(tmp)
        if size > cfg.cap_mb * 1e6:
            raise PointWeaveError(f"{cfg.out}: the pack would be {size / 1e6:.1f} MB, over its {cfg.cap_mb:g} MB "
                                  "cap; lower --train-short-side / --eval-short-side or pack fewer --train captures")
        tree = tree_mib()
        if tree is not None and tree + size / 2**20 > DEVICE_TREE_MIB:
            raise PointWeaveError(f"{cfg.out}: the working tree ({tree:.1f} MiB) plus the pack ({size / 2**20:.1f} "
                                  f"MiB) exceed the {DEVICE_TREE_MIB} MiB a device call carries; pack less "
                                  "(--train-short-side, fewer --train captures) or drop untracked files")
        manifest = {"format": FORMAT, "version": 1, "source": str(cfg.scenes), "bytes": size, "cap_mb": cfg.cap_mb,
                    "tree_mib": None if tree is None else round(tree, 1),
                    "train_short_side": cfg.train_short_side, "eval_short_side": cfg.eval_short_side,
                    "train": records["train"], "eval": records["eval"], "wheels": wheels,
                    "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    "seconds": round(time.perf_counter() - t0, 1)}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest


def add_arguments(ap: argparse.ArgumentParser) -> None:
    d = PackConfig()
    ap.add_argument("--scenes", type=Path, default=d.scenes,
                    help="folder of ingested Scenes, one per capture (default: $BURST_SCENES or %(default)s)")
    ap.add_argument("-o", "--out", type=Path, default=d.out, help="the pack folder (default: %(default)s)")
    ap.add_argument("--train", nargs="+", default=None, metavar="NAME",
                    help="training captures to pack (default: every real_split.TRAINING capture found)")
    ap.add_argument("--eval", nargs="+", default=None, metavar="NAME",
                    help="held-out captures to pack (default: every real_split.VALIDATION capture found)")
    ap.add_argument("--train-short-side", type=int, default=d.train_short_side, metavar="PX",
                    help="training photos' short side (default: %(default)s, for 128² training)")
    ap.add_argument("--eval-short-side", type=int, default=d.eval_short_side, metavar="PX",
                    help="held-out photos' short side (default: %(default)s, for 256² evaluation)")
    ap.add_argument("--cap-mb", type=float, default=d.cap_mb, help="refuse a pack larger than this (MB)")
    ap.add_argument("--quality", type=int, default=d.quality, help="JPEG quality")
    ap.add_argument("--wheels", action="store_true",
                    help=f"add pip wheels of {', '.join(WHEELS)} (this venv's versions) for the device's python")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing pack")


def config_from(args: argparse.Namespace) -> PackConfig:
    for name in ("train_short_side", "eval_short_side"):
        if not 16 <= getattr(args, name) <= 4096:
            raise PointWeaveError(f"--{name.replace('_', '-')} {getattr(args, name)}: choose 16..4096 px")
    if not 0 < args.cap_mb <= 1000 or not 1 <= args.quality <= 100:
        raise PointWeaveError("--cap-mb must lie in (0, 1000] and --quality in [1, 100]")
    return PackConfig(scenes=args.scenes, out=args.out, train=tuple(args.train) if args.train else None,
                      eval=tuple(args.eval) if args.eval else None, train_short_side=args.train_short_side,
                      eval_short_side=args.eval_short_side, cap_mb=args.cap_mb, quality=args.quality,
                      wheels=args.wheels, overwrite=args.overwrite)


def summary_line(manifest: dict, out: Path) -> str:
    names = lambda key: ", ".join(f"{r['name']} ({r['views']})" for r in manifest[key])
    tree = "" if manifest.get("tree_mib") is None else f", beside a {manifest['tree_mib']:g} MiB working tree"
    return (f"burst_pack: {out}: {manifest['bytes'] / 1e6:.1f} MB (cap {manifest['cap_mb']:g}{tree}); "
            f"train {names('train')}; eval {names('eval')}; wheels {len(manifest['wheels'])}")


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog="gpu_burst.sh pack", description=__doc__.splitlines()[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        cfg = config_from(args)
        manifest = pack(cfg)
    except PointWeaveError as err:
        print(f"burst_pack: error: {err}", file=sys.stderr)
        return 2
    print(summary_line(manifest, cfg.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
