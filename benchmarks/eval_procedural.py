"""Held-out procedural scenes: the model against the two baselines that need no learning.

Seeds 0..N-1 are never used in training (training sample ids start at
``TrainConfig.data_seed_offset``). Prints JSON and a table, per regime and overall.

    .venv/bin/python benchmarks/eval_procedural.py --checkpoint runs/cpu64/last.pt --size 64x64 --num 50
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import defaultdict

import numpy as np
import torch
from tqdm import tqdm

from pipelines.evaluation.baselines import forward_splat, nearest_view
from pipelines.evaluation.metrics import psnr
from pipelines.sizes import size_type
from pipelines.training.data import ProceduralDataset, collate
from pointweave.pretrained import load_model
from synth.scenes import ProceduralConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--untrained", action="store_true")
    parser.add_argument("--size", type=size_type(), default=(64, 64), metavar="WxH")
    parser.add_argument("--num", type=int, default=50)
    parser.add_argument("--K", type=int, default=None)
    parser.add_argument("--point-budget", default=None,
                        help="a named point budget or MODE:key=value,... (default: the preset's)")
    parser.add_argument("--photometric", choices=["realistic", "consistent"], default="realistic",
                        help="realistic: the training generator (each view its own exposure and white balance, "
                             "which no method can predict for a target); consistent: one exposure per capture "
                             "(noise, blur, JPEG and vignetting kept)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    h, w = args.size
    model, info = load_model(checkpoint=args.checkpoint, allow_untrained=args.untrained,
                             point_budget=args.point_budget)
    options = dataclasses.replace(info.options, K=args.K)  # the checkpoint's defaults, --point-budget, --K
    cfg = ProceduralConfig(size=(h, w), num_context=2, num_target=1)
    if args.photometric == "consistent":
        cfg.photometric = dataclasses.replace(cfg.photometric, exposure_sigma=0.0, white_balance_sigma=0.0)
    data = ProceduralDataset(cfg)
    scores: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    with torch.inference_mode():
        for seed in tqdm(range(args.num), desc="held-out scenes"):
            batch = collate([data[seed]])
            points = model.encode(batch.context, options)
            render = model.render(points, batch.target_cameras, options).image.clamp(0, 1)
            near = nearest_view(batch.context.cameras, batch.context.images, batch.target_cameras)[0]
            splat = forward_splat(batch.context.cameras, batch.context.images, points.depths,
                                  batch.target_cameras)[0]
            gt = batch.target_images
            for method, image in (("model", render), ("nearest", near), ("splat", splat)):
                value = float(psnr(image, gt).mean())
                scores[batch.regimes[0]][method].append(value)
                scores["all"][method].append(value)
    result = {"checkpoint": info.checkpoint, "trained": info.trained, "size": [h, w], "num": args.num,
              "point_budget": dataclasses.asdict(model.budget_for(options)),
              "photometric": args.photometric,
              "psnr": {regime: {m: float(np.mean(v)) for m, v in methods.items()}
                       for regime, methods in scores.items()},
              "count": {regime: len(methods["model"]) for regime, methods in scores.items()}}
    print(json.dumps(result, indent=1))
    print(f"{'regime':<10} {'n':>3} {'model':>7} {'splat':>7} {'nearest':>8}")
    for regime, methods in result["psnr"].items():
        print(f"{regime:<10} {result['count'][regime]:>3} {methods['model']:>7.2f} {methods['splat']:>7.2f} "
              f"{methods['nearest']:>8.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main()
