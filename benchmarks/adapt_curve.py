#!/usr/bin/env python3
"""Per-scene adaptation curve: held-out PSNR after 0, 15, 60 and 240 s of adaptation.

For each real set, a few targets spread along the capture are held out (never a context or target
view during adaptation); each is scored with its two capture neighbours as context, at the eval
size (default 256x256), against the nearest-view and forward-splat baselines on the same triplets.
The model is fine-tuned with :func:`pipelines.training.adapt.adapt` on the remaining views; scoring runs
between steps when the adaptation clock passes each checkpoint and is not charged to the budget.
With several ``--params`` choices the curve is run once per choice (from the same shipped
weights), which is how the default choice was picked.

Writes ``curve.json``, ``curve.csv``, ``curve.png`` (PSNR vs adaptation seconds, per set and
choice, the nearest-view level dashed) and ``grids/<set>_<params>_<seconds>s.png``
(render | target | error for the first held-out triplet), and prints a table.

    .venv/bin/python benchmarks/adapt_curve.py -o out/adapt_curve                       # temple + fox, 240 s
    .venv/bin/python benchmarks/adapt_curve.py --sets ../shared/data/middlebury_templeRing \
        --params all renderer decoder --checkpoints 0 60 -o out/adapt_params          # the choice
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch

from pipelines.cli.scenes import scene_for
from pipelines.evaluation.baselines import forward_splat, nearest_view
from pipelines.evaluation.evaluate import error_map  # (the grids of `pointweave eval`)
from pipelines.evaluation.metrics import psnr, ssim
from pipelines.evaluation.plots import line_plot
from pipelines.training.adapt import PARAM_GROUPS, AdaptConfig, adapt
from pointweave.atomic import atomic_file
from pointweave.images import save_image
from pointweave.model.refine import support_count
from pointweave.pretrained import load_model
from pointweave.scene import Scene
from pointweave.views import prepare_with_support

DEFAULT_SETS = ["../shared/data/middlebury_templeRing", "../shared/data/fox"]


def held_out_triplets(n_views: int, count: int) -> list[tuple[int, int, int]]:
    """``count`` (previous, target, next) triplets with targets spread over ``1..n-2`` and no
    target used as another triplet's context (so every held-out view stays unseen)."""
    targets: list[int] = []
    for t in np.linspace(1, n_views - 2, count):
        t = int(round(t))
        if all(abs(t - u) >= 2 for u in targets):
            targets.append(t)
    return [(t - 1, t, t + 1) for t in targets]


@torch.no_grad()
def score(model, scene: Scene, triplets, size, grid_path: Path | None, options=None) -> dict:
    """Mean PSNR/SSIM over the held-out triplets, for the model and the baselines (splat uses the model's depth).

    ``options`` (a RenderOptions, None: the feed-forward model) may refine the context depths against the
    Scene's other photos; no held-out target is ever one of them."""
    model.eval()
    per: dict[str, dict[str, list[float]]] = {}
    held_out = [t for _, t, _ in triplets]
    for n, (a, t, b) in enumerate(triplets):
        ctx, tgt, support, _ = prepare_with_support(scene, [a, b], [t], support_count=support_count(options),
                                                    size=size, exclude=held_out)
        gt = tgt.images[0]
        points = model.encode(ctx, options, support)
        renders = {"model": model.render(points, tgt.cameras, options).image[0].clamp(0, 1),
                   "nearest": nearest_view(ctx.cameras, ctx.images, tgt.cameras)[0][0],
                   "splat": forward_splat(ctx.cameras, ctx.images, points.depths, tgt.cameras)[0][0]}
        for method, image in renders.items():
            entry = per.setdefault(method, {"psnr": [], "ssim": []})
            entry["psnr"].append(float(psnr(image, gt).mean()))
            entry["ssim"].append(float(ssim(image, gt).mean()))
        if grid_path is not None and n == 0:
            r = renders["model"][0].permute(1, 2, 0).numpy()
            g = gt[0].permute(1, 2, 0).numpy()
            grid_path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(grid_path, overwrite=True) as tmp:
                save_image(tmp, np.concatenate([r, g, error_map(r, g)], axis=1))
    return {m: {k: float(np.mean(v)) for k, v in d.items()} for m, d in per.items()}


def run_curve(path: Path, params: str, args, out: Path) -> list[dict]:
    scene = scene_for(path, out.parent / ".pointweave_scenes")  # shared with the eval and sweep outputs beside it
    triplets = held_out_triplets(len(scene), args.targets)
    holdout = sorted({t for _, t, _ in triplets})
    size = (args.size, args.size)
    model, info = load_model(checkpoint=args.checkpoint, refine=args.refine, agreement=args.agreement)
    options = info.options if args.refine != "off" or args.agreement != "off" else None
    checkpoints = sorted(args.checkpoints)
    rows: list[dict] = []
    calls = [0]  # adapt() calls back once before every step, so steps done = calls - 1

    def record(m, spent: float, force: bool = False) -> None:
        calls[0] += 0 if force else 1
        while checkpoints and (spent >= checkpoints[0] or force):
            mark = checkpoints.pop(0)
            grid = out / "grids" / f"{path.name}_{params}_{mark:g}s.png"
            result = score(m, scene, triplets, size, grid_path=grid, options=options)
            rows.append({"set": path.name, "params": params, "seconds": mark, "spent": spent,
                         "steps": max(0, calls[0] - 1),
                         "model_psnr": result["model"]["psnr"], "model_ssim": result["model"]["ssim"],
                         "nearest_psnr": result["nearest"]["psnr"], "nearest_ssim": result["nearest"]["ssim"],
                         "splat_psnr": result["splat"]["psnr"], "splat_ssim": result["splat"]["ssim"],
                         "held_out": [scene.views[t].name for t in holdout]})
            print(f"  {path.name} [{params}] {mark:>5g} s: model {rows[-1]['model_psnr']:.2f} dB "
                  f"(nearest {rows[-1]['nearest_psnr']:.2f}, splat {rows[-1]['splat_psnr']:.2f})", flush=True)

    cfg = AdaptConfig(seconds=float(max(checkpoints)), params=params, lr=args.lr,
                      size=(args.adapt_size, args.adapt_size), holdout=holdout, seed=0)
    t0 = time.perf_counter()
    log = adapt(model, scene, cfg, callback=record)
    record(model, log[-1]["seconds"] if log else 0.0, force=True)  # any mark the budget did not reach
    for row in rows:
        row["wall_s"] = time.perf_counter() - t0
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", nargs="+", default=DEFAULT_SETS)
    parser.add_argument("--params", nargs="+", default=["all"], choices=list(PARAM_GROUPS))
    parser.add_argument("--checkpoints", nargs="+", type=float, default=[0, 15, 60, 240])
    parser.add_argument("--targets", type=int, default=6, help="held-out triplets per set")
    parser.add_argument("--size", type=int, default=256, help="evaluation size (square)")
    parser.add_argument("--adapt-size", type=int, default=AdaptConfig().size[0], help="adaptation crop size")
    parser.add_argument("--lr", type=float, default=AdaptConfig().lr)
    parser.add_argument("--checkpoint", default=None, help="base weights (default: the shipped ones)")
    parser.add_argument("-o", "--out", default="out/adapt_curve")
    parser.add_argument("--refine", default="off", help="score with this depth refinement (pointweave eval --refine)")
    parser.add_argument("--agreement", default="off", help="score with this agreement tolerance, or off")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for raw in args.sets:
        for params in args.params:
            rows += run_curve(Path(raw), params, args, out)
    meta = {"size": args.size, "adapt_size": args.adapt_size, "lr": args.lr, "threads": torch.get_num_threads(),
            "checkpoint": args.checkpoint or "shipped"}
    with atomic_file(out / "curve.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    fields = [k for k in rows[0] if k != "held_out"]
    with atomic_file(out / "curve.csv", overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    series = {}
    for row in rows:
        key = f"{row['set']} {row['params']}"
        xs, ys = series.setdefault(key, ([], []))
        xs.append(row["seconds"])
        ys.append(row["model_psnr"])
        nkey = f"{row['set']} nearest"
        series.setdefault(nkey, ([], []))
        series[nkey][0].append(row["seconds"])
        series[nkey][1].append(row["nearest_psnr"])
    line_plot(out / "curve.png", series, title="held-out PSNR vs adaptation time",
              xlabel="adaptation seconds", ylabel="PSNR (dB)")
    print(f"\n{'set':<24} {'params':<9} {'s':>5} {'steps':>5} {'model':>7} {'nearest':>8} {'splat':>7} {'SSIM':>6}")
    for row in rows:
        print(f"{row['set']:<24} {row['params']:<9} {row['seconds']:>5g} {row['steps']:>5} {row['model_psnr']:>7.2f} "
              f"{row['nearest_psnr']:>8.2f} {row['splat_psnr']:>7.2f} {row['model_ssim']:>6.3f}")


if __name__ == "__main__":
    main()
