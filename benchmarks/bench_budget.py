#!/usr/bin/env python3
"""Measure the adaptive point budget on the real sets: points kept, PSNR/SSIM change, render time.

Not a test. For each scene, ``--triplets`` neighbour triplets (views i, i + 2 as context, i + 1
as the target, spread over the scene as ``pointweave eval`` spreads them) at ``--size``: encode
once with every point (the budget off), then apply each budget variant to that same point set
and render the target with the preset's K. PSNR/SSIM are the changes against the full set on
the same targets (mean over the triplets); render time is the median of ``--repeats`` renders
after a warm-up, on the first triplet (process CPU time with ``--clock cpu``, steadier on a
busy machine: run with one thread).

A variant is ``MODE`` or ``MODE:key=value,...`` with the fields of
:class:`pointweave.presets.PointBudget`, e.g. ``off:grid_step=2`` (the stride-8 budget),
``merge:merge_tolerance=0.05``, ``merge+confidence:merge_tolerance=0.05,min_confidence=0.15``,
optionally followed by ``@K`` to render it with another K (``off@10``: every point, K = 10) and
``@K:KMIN`` for adaptive K per pixel (``render(k_min=KMIN)``; ``adaptive@20:5``). The reference is
always every point at the preset's K.

    OMP_NUM_THREADS=1 python benchmarks/bench_budget.py --clock cpu -o out/bench_budget.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from pipelines.cli.scenes import scene_for
from pipelines.evaluation.bench import CLOCKS, FULL_POINT_SET, bench_entries, timed_call
from pipelines.evaluation.metrics import psnr, ssim
from pointweave.atomic import atomic_file
from pointweave.model.budget import apply_budget, parse_budget
from pointweave.options import PointBudget
from pointweave.pretrained import load_model
from pointweave.views import prepare_views

SCENES = ["../shared/data/middlebury_templeRing", "../shared/data/fox", "../shared/data/llff_fern"]
VARIANTS = [
    "stride8", "adaptive", "off:grid_step=2,detail_color=0.06", "off:grid_step=2,detail_color=0.15",
    "merge:merge_tolerance=0.05", "merge+confidence:merge_tolerance=0.05,min_confidence=0.15",
    # K as the dial (fixed K = 10 / 5), and adaptive K per pixel (render(k_min=...)) on the adaptive stride
    "off@15", "off@10", "off@5", "adaptive@15", "adaptive@12", "adaptive@10", "adaptive@20:10", "adaptive@20:5",
]


def parse_variant(text: str) -> tuple[PointBudget, int | None, int | None]:
    """``BUDGET[@K[:KMIN]]`` (BUDGET: a named budget or ``MODE:key=value,...``, see
    :func:`pointweave.model.budget.parse_budget`) -> the budget, the render K (None: the preset's) and the
    adaptive-K minimum (None: fixed K)."""
    text, _, k = text.partition("@")
    k, _, kmin = k.partition(":")
    return parse_budget(text), int(k) if k else None, int(kmin) if kmin else None


@torch.inference_mode()
def measure(scene_path: Path, model, variants: list[tuple[str, tuple[PointBudget, int | None, int | None]]],
            args) -> dict:
    clock = CLOCKS[args.clock]
    device = torch.device("cpu")
    scene = scene_for(scene_path, Path(args.cache))
    per_variant: dict[str, dict] = {name: {"points": [], "full": [], "psnr": [], "ssim": [], "render_ms": None}
                                    for name, _ in [("full", (None, None, None)), *variants]}
    for e, (key, entry) in enumerate(bench_entries(scene, 2, args.triplets)):
        ctx, tgt, _ = prepare_views(scene, entry["context"], entry["target"], size=(args.size, args.size))
        gt = tgt.images[0]
        full = model.encode(ctx, FULL_POINT_SET)
        if e == 0:
            model.render(full, tgt.cameras)  # warm-up
        for name, (budget, k, kmin) in [("full", (None, None, None)), *variants]:
            pts = full if budget is None else apply_budget(full, budget, stride=model.cfg.stride)
            run = lambda p=pts, c=tgt.cameras, k=k, kmin=kmin: model.render(p, c, K=k, k_min=kmin)  # noqa: E731
            if e == 0 and (k is not None or kmin is not None):
                run()  # warm-up for this K
            out, t = timed_call(run, clock, device)
            times = [t]
            if e == 0:
                times += [timed_call(run, clock, device)[1] for _ in range(args.repeats - 1)]
                per_variant[name]["render_ms"] = 1e3 * statistics.median(times)
            image = out.image[0].clamp(0, 1).float()
            rec = per_variant[name]
            rec["points"].append(pts.num_points)
            rec["full"].append(full.num_points)
            rec["psnr"].append(float(psnr(image, gt).mean()))
            rec["ssim"].append(float(ssim(image, gt).mean()))
            rec.setdefault("mean_k", []).append(float(out.count.float().mean()))
        print(f"  {scene_path.name} triplet {key} done", file=sys.stderr, flush=True)
    base = per_variant["full"]
    out = {}
    for name, rec in per_variant.items():
        n = len(rec["psnr"])
        out[name] = {
            "points_kept": sum(rec["points"]) / sum(rec["full"]),
            "points": statistics.mean(rec["points"]),
            "psnr": statistics.mean(rec["psnr"]), "ssim": statistics.mean(rec["ssim"]),
            "d_psnr": statistics.mean(rec["psnr"][i] - base["psnr"][i] for i in range(n)),
            "d_ssim": statistics.mean(rec["ssim"][i] - base["ssim"][i] for i in range(n)),
            "d_psnr_worst": min(rec["psnr"][i] - base["psnr"][i] for i in range(n)),
            "render_ms": rec["render_ms"], "render_ratio": rec["render_ms"] / base["render_ms"],
            "mean_k": statistics.mean(rec["mean_k"]), "triplets": n,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=SCENES)
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--triplets", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clock", choices=list(CLOCKS), default="cpu")
    ap.add_argument("--checkpoint", default=None, help="default: the shipped cpu weights")
    ap.add_argument("--cache", default="out/.pointweave_scenes", help="where imported datasets are cached")
    ap.add_argument("-o", "--out", default=None, help="also write the results as JSON")
    args = ap.parse_args(argv)
    model, info = load_model("cpu" if args.checkpoint is None else None, args.checkpoint)
    variants = [(v, parse_variant(v)) for v in args.variants]
    results = {}
    for s in args.scenes:
        results[Path(s).name] = measure(Path(s), model, variants, args)
    print(f"{args.size}x{args.size}, {args.triplets} triplets per scene, K={model.cfg.knn_k}, {info.checkpoint}, "
          f"{torch.get_num_threads()} thread(s), {args.clock} clock")
    print(f"{'scene':<22} {'variant':<58} {'kept':>5} {'PSNR':>6} {'dPSNR':>6} {'worst':>6} {'dSSIM':>7} "
          f"{'mean K':>6} {'rend ms':>8} {'ratio':>5}")
    for scene, res in results.items():
        for name, r in res.items():
            print(f"{scene:<22} {name:<58} {r['points_kept']:>5.2f} {r['psnr']:>6.2f} {r['d_psnr']:>+6.2f} "
                  f"{r['d_psnr_worst']:>+6.2f} {r['d_ssim']:>+7.4f} {r['mean_k']:>6.1f} {r['render_ms']:>8.0f} "
                  f"{r['render_ratio']:>5.2f}")
    if args.out:
        payload = {"size": args.size, "triplets": args.triplets, "clock": args.clock, "checkpoint": info.checkpoint,
                   "threads": torch.get_num_threads(),
                   "variants": {v: {**asdict(b), "K": k or model.cfg.knn_k, "k_min": kmin}
                                for v, (b, k, kmin) in variants},
                   "results": results}
        with atomic_file(args.out, overwrite=True) as tmp:
            tmp.write_text(json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
