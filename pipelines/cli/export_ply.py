"""`pointweave export-ply INPUT -o points.ply`: the encoded PointSet as a PLY + sidecar + .npz."""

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

HELP = "Encode a photo folder, video or Scene and export its featured points as a PLY."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scene_arguments(parser)
    add_output_argument(parser, "the .ply to write (its .pointweave.json sidecar and .pointweave.npz companion go "
                        "beside it)")
    parser.add_argument("--frame", choices=("world", "normalized"), default="world",
                        help="frame of x y z / normals: the input world (default) or the model's normalized frame")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "points, ply, sidecar, companion, seconds")
    add_model_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.scenes import require_context_views
    from pipelines.render.inputs import encode_input, save_points
    from pipelines.render.outputs import check_outputs
    from pipelines.render.report import new_stages
    from pointweave.ply import PlyError, sidecar_paths

    out = Path(args.output)
    if out.suffix.lower() != ".ply":
        raise PlyError(f"{out}: the output must end in .ply")
    check_outputs([out, *sidecar_paths(out)], args.overwrite)
    require_context_views(Path(args.input), args.context, "export-ply")
    cfg = config_from_args(args)
    stages = new_stages()
    scene_dir = Path(args.scene_dir) if args.scene_dir else out.with_name(out.stem + "_scene")
    with cli_warnings("export-ply"):
        enc = encode_input(args.input, cfg, scene_dir, stages)
    t0 = time.perf_counter()
    ply, sidecar, companion = save_points(enc, out, frame=args.frame, seed=args.seed, overwrite=args.overwrite)
    seconds = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"points": int(enc.points.num_points), "ply": str(ply), "sidecar": str(sidecar),
                          "companion": str(companion), "seconds": seconds, "encode_seconds": stages["encode"]}))
        return 0
    print(f"wrote {enc.points.num_points} points to {ply} (+ {sidecar.name}, {companion.name}) in "
          f"{seconds:.1f} s; encode {stages['encode']:.1f} s")
    return 0
