"""`pointweave export-splat INPUT -o scene.ply|scene.splat`: the encoded points as 3D Gaussians."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from pipelines.cli.model_args import (
    add_json_argument,
    add_model_arguments,
    add_output_argument,
    add_overwrite_argument,
    add_quiet_argument,
    add_scene_arguments,
    cli_warnings,
    config_from_args,
)

HELP = ("Encode a photo folder, video or Scene and export its points as 3D Gaussians: a 3D Gaussian Splatting "
        ".ply (SuperSplat, three.js viewers, viser) or an antimatter15 .splat.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scene_arguments(parser)
    add_output_argument(parser, "the file to write: .ply (INRIA 3D Gaussian Splatting layout) or .splat (antimatter15)")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "splats, dropped, path, format")
    add_model_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.scenes import require_context_views
    from pipelines.render.inputs import encode_input
    from pipelines.render.outputs import check_outputs
    from pipelines.render.report import new_stages
    from pointweave.splat_export import SplatOptions, save_splats, splat_format, splats_from_points

    out = Path(args.output)
    fmt = splat_format(out)  # a bad suffix fails before any work
    check_outputs([out], args.overwrite)
    require_context_views(Path(args.input), args.context, "export-splat")
    cfg = config_from_args(args)
    stages = new_stages()
    scene_dir = Path(args.scene_dir) if args.scene_dir else out.with_name(out.stem + "_scene")
    with cli_warnings("export-splat"):
        enc = encode_input(args.input, cfg, scene_dir, stages)
    t0 = time.perf_counter()
    options = SplatOptions(stride=int(getattr(getattr(enc.model, "cfg", None), "stride", 4)))
    splats = splats_from_points(enc.points, enc.similarity, options)
    path = save_splats(splats, out, overwrite=args.overwrite)
    if args.json:
        print(json.dumps({"splats": len(splats), "dropped": splats.dropped, "path": str(path), "format": fmt}))
    else:
        print(f"wrote {len(splats)} Gaussians to {path} ({fmt}, {splats.dropped} dropped) in "
              f"{time.perf_counter() - t0:.1f} s; encode {stages['encode']:.1f} s")
    return 0
