"""`pointweave eval`: the paper's protocol with the baselines, on Scene folders or dataset folders."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

HELP = "Evaluate PSNR/SSIM/LPIPS of the model and the baselines on scenes (Scene or dataset folders)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.cli.model_args import (
        add_json_argument,
        add_model_arguments,
        add_output_argument,
        add_overwrite_argument,
        add_quiet_argument,
        number_in,
    )
    from pipelines.evaluation.evaluate import METHODS
    from pipelines.sizes import size_type

    parser.add_argument("inputs", nargs="+", help="Scene folders, or dataset folders `pointweave ingest` can import")
    add_output_argument(parser, "output folder: summary.json, CSVs, grids/")
    parser.add_argument("--index", default=None,
                        help="RealEstate10K-style index JSON {key: {context: [...], target: [...]}} (one input)")
    parser.add_argument("--gap", type=number_in(int, 1, 1000), default=2,
                        help="built-in index: views i and i+gap as context, the views between as targets")
    parser.add_argument("--max-entries", type=number_in(int, 1, 10**6), default=10,
                        help="built-in index: entries per scene")
    parser.add_argument("--step", type=number_in(int, 1, 10**9), default=None,
                        help="built-in index: first-view step between entries (default: spread over the scene)")
    parser.add_argument("--size", type=size_type(), default=(256, 256), metavar="WxH", help="evaluation size")
    parser.add_argument("--K", type=number_in(int, 1, 512), default=None,
                        help="candidate points per ray (default: the preset's)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--no-normalize", action="store_true", help="skip LagerNVS normalization (ablation)")
    parser.add_argument("--no-sparse-points", action="store_true",
                        help="do not give a sparse-depth model (cpu-sparse) the Scenes' SfM points (ablation)")
    parser.add_argument("--vgg16-weights", default=None, help="torchvision vgg16-397923af.pth for LPIPS-VGG")
    parser.add_argument("--grids", type=number_in(int, 0, 1000), default=4,
                        help="PNG grids per scene (target | render | error)")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "summary.json's meta and methods, and the output folder")
    add_model_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.model_args import progress_bars

    with progress_bars(not args.quiet):  # evaluate_scene's bar and a dataset input's ingest bars
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import torch

    from pipelines.cli.scenes import check_triplet_views, scene_for
    from pipelines.evaluation.evaluate import (
        EvalConfig,
        evaluate_scene,
        format_table,
        load_index,
        photo_set_index,
        spread_index,
        summarize,
        write_outputs,
    )
    from pipelines.evaluation.metrics import load_lpips_vgg
    from pointweave.atomic import check_output
    from pointweave.errors import PointWeaveError
    from pointweave.pretrained import load_model

    out = check_output(args.output, args.overwrite)
    if args.index and len(args.inputs) != 1:
        raise PointWeaveError("--index describes one scene; pass exactly one input with it")
    # every scene and its index first: a scene too small fails before the model loads or anything is written
    jobs = []
    for raw in args.inputs:
        path = Path(raw)
        scene = scene_for(path, out.parent / ".pointweave_scenes")
        if args.index:
            index = load_index(args.index, scene)
        else:
            check_triplet_views(path, scene, args.gap, "eval")
            index = (photo_set_index(scene, gap=args.gap, step=args.step, max_entries=args.max_entries)
                     if args.step else spread_index(scene, args.gap, args.max_entries))
        jobs.append((path, scene, index))
    model, info = load_model(args.preset, args.checkpoint, device=args.device, allow_untrained=args.untrained,
                             seed=args.seed, point_budget=args.point_budget, k_min=args.k_min,
                             decoder_precision=args.decoder_precision, refine=args.refine,
                             agreement=args.agreement)
    lpips = load_lpips_vgg(args.vgg16_weights, device=args.device)
    if lpips is None:
        print("pointweave eval: LPIPS-VGG unavailable (no VGG16 ImageNet weights on disk; pass --vgg16-weights); "
              "reported as null", file=sys.stderr)
    options = dataclasses.replace(info.options, K=args.K)  # the model's defaults, --point-budget, --k-min, --K
    cfg = EvalConfig(size=tuple(args.size), options=options, methods=tuple(args.methods),
                     normalize=not args.no_normalize, grids=args.grids,
                     sparse_points=not getattr(args, "no_sparse_points", False))
    rows = []
    t0 = time.perf_counter()
    staging = out.with_name(f".{out.name}.partial")
    staging.mkdir(parents=True, exist_ok=True)
    try:
        with torch.inference_mode():
            for path, scene, index in jobs:
                rows += evaluate_scene(model, scene, index, cfg, path.name, out_dir=staging, lpips=lpips,
                                       device=args.device)
        summary = summarize(rows)
        meta = {"inputs": [str(p) for p in args.inputs], "size": list(cfg.size), "K": options.K or model.cfg.knn_k,
                "k_min": options.k_min, "decoder_precision": options.decoder_precision,
                "point_budget": dataclasses.asdict(model.budget_for(options)),
                "normalize": cfg.normalize, "sparse_points": cfg.sparse_points, "refine": str(options.refine),
                "agreement": None if options.agreement is None else options.agreement.tolerance,
                "gap": args.gap, "checkpoint": str(info.checkpoint) if info else None,
                "preset": getattr(info, "preset", None), "untrained": bool(args.untrained),
                "lpips": "available" if lpips is not None else "unavailable", "seconds": time.perf_counter() - t0}
        write_outputs(staging, rows, summary, meta)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)  # nothing half-written (Ctrl-C, SIGTERM, a bad view)
        raise
    if out.exists():
        shutil.rmtree(out)
    staging.rename(out)
    if args.json:
        print(json.dumps({"output": str(out), "meta": meta, "methods": summary}, default=str))
        return 0
    print(format_table(summary))
    print(json.dumps({m: {k: s[k] for k in ("psnr", "ssim", "lpips")} for m, s in summary.items()}))
    return 0
