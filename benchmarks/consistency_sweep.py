#!/usr/bin/env python3
"""Consistency sweeps (paper §4.3, after PVSM) of the model and the baselines on real photo sets.

For each set, ``--triplets`` neighbour triplets (views i and i+2 as context, i+1 as target,
spread over the capture like `pointweave eval`) are scored under camera roll, field of view,
pixel anisotropy and world scale (with and without normalization); the grid and the valid-pixel
rule are documented in ``pipelines/evaluation/sweeps.py``. Writes to ``-o``: ``consistency.json``,
``consistency.csv``, ``per_target.csv``, ``table.txt``, ``psnr_<set>.png``, ``psnr_mean.png``,
``ssim_mean.png`` and ``examples/<set>_<entry>_<axis>.png``; prints the table.

    .venv/bin/python benchmarks/consistency_sweep.py --sets ../shared/data/middlebury_templeRing \\
        ../shared/data/fox ../shared/data/llff_fern --size 256 --triplets 3 -o out/consistency

Dataset folders are imported once into ``<out parent>/.pointweave_scenes`` (the cache `pointweave
eval` uses). Default weights: the shipped ``pointweave/weights/cpu.pt``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pipelines.sizes import size_type


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip()) if text.strip() else ()


def main(argv: list[str] | None = None) -> int:
    from pipelines.evaluation.sweeps import AXES, METHODS, SweepGrid

    default = SweepGrid()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", nargs="+", required=True, help="Scene folders or dataset folders")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--size", type=size_type(square=True, minimum=16, multiple=4), default=(256, 256),
                        help="N or WxH (default 256)")
    parser.add_argument("--triplets", type=int, default=3, help="triplets (entries) per set (default 3)")
    parser.add_argument("--gap", type=int, default=2, help="context views i and i+gap, targets between (default 2)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--axes", nargs="+", default=list(AXES), choices=AXES, help="axes to run (default all)")
    parser.add_argument("--roll", type=_floats, default=default.roll_deg, help="comma-separated degrees")
    parser.add_argument("--focal", type=_floats, default=default.focal_scale, help="comma-separated focal scales")
    parser.add_argument("--anisotropy", type=_floats, default=default.anisotropy, help="comma-separated fx/fy factors")
    parser.add_argument("--scale", type=_floats, default=default.world_scale, help="comma-separated world scales")
    parser.add_argument("--K", type=int, default=None, help="candidate points per ray (default: the preset's)")
    parser.add_argument("--examples", type=int, default=1, help="entries per set saved as example PNGs (default 1)")
    parser.add_argument("--checkpoint", default=None, help="weights (default: the shipped ones)")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--untrained", action="store_true", help="seeded random weights (plumbing check)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)

    import torch

    from pipelines.cli.scenes import scene_for
    from pipelines.evaluation.evaluate import spread_index
    from pipelines.evaluation.sweeps import (
        SweepConfig,
        format_sweep_table,
        summarize_sweep,
        sweep_sets,
        write_sweep_outputs,
    )
    from pointweave.options import RenderOptions
    from pointweave.pretrained import load_model

    axes = set(args.axes)
    grid = SweepGrid(roll_deg=args.roll if "roll" in axes else (),
                     focal_scale=args.focal if "fov" in axes else (),
                     anisotropy=args.anisotropy if "anisotropy" in axes else (),
                     world_scale=args.scale if axes & {"scale", "scale_unnormalized"} else (),
                     normalize=tuple(n for n, a in ((True, "scale"), (False, "scale_unnormalized")) if a in axes))
    cfg = SweepConfig(size=args.size, methods=tuple(args.methods), options=RenderOptions(K=args.K),
                      examples=args.examples, grid=grid)
    out = Path(args.out)
    model, info = load_model(args.preset, args.checkpoint, device=args.device, allow_untrained=args.untrained,
                             seed=args.seed)
    sets = []
    for raw in args.sets:
        path = Path(raw)
        scene = scene_for(path, out.parent / ".pointweave_scenes")
        sets.append((path.name, scene, spread_index(scene, args.gap, args.triplets)))
    t0 = time.perf_counter()
    with torch.inference_mode():
        rows = sweep_sets(model, sets, cfg, device=args.device, example_dir=out / "examples")
    summary = summarize_sweep(rows)
    meta = {"sets": [str(s) for s in args.sets], "size": list(cfg.size), "methods": list(cfg.methods),
            "K": cfg.options.K,
            "grid": grid.to_dict(), "entries": {name: index for name, _, index in sets},
            "model": info.to_dict(), "seconds": time.perf_counter() - t0,
            "definition": "pipelines/evaluation/sweeps.py module docstring (roll about the optical axis, focal scale "
                          "about the principal point, fx/fy factor at constant sqrt(fx fy), world scale before "
                          "normalization; PSNR/SSIM over valid pixels of the homography-warped GT)"}
    write_sweep_outputs(out, rows, summary, meta)
    print(format_sweep_table(summary))
    print(f"wrote {out}/ (consistency.json, consistency.csv, table.txt, psnr_*.png) in {meta['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
