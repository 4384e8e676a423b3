"""`pointweave export-dataset SCENE -o DIR --format nerfstudio|colmap`: a GPU trainer's dataset, no SfM again."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

HELP = ("Export a Scene (or anything `pointweave ingest` reads) as a nerfstudio transforms.json or a COLMAP "
        "text model with its photos, for GPU trainers (splatfacto, gsplat).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ingest.export_dataset import FORMATS
    from pipelines.cli.model_args import (
        add_json_argument,
        add_output_argument,
        add_overwrite_argument,
        add_quiet_argument,
    )

    parser.add_argument("input", help="a Scene folder, or a photo folder, video or dataset `pointweave ingest` reads")
    add_output_argument(parser, "the dataset folder to write")
    parser.add_argument("--format", choices=FORMATS, required=True,
                        help="nerfstudio: transforms.json + images/ + sparse_pc.ply; colmap: sparse/0/*.txt + images/")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "format, frames, points, path")


def run(args: argparse.Namespace) -> int:
    from ingest.errors import IngestError
    from ingest.export_dataset import export_dataset
    from pipelines.cli.model_args import cli_warnings
    from pipelines.cli.scenes import scene_for
    from pointweave.atomic import check_output
    from pointweave.errors import PointWeaveError

    out = check_output(args.output, args.overwrite)  # refuse before any import
    source = Path(args.input)
    if not source.exists():
        raise PointWeaveError(f"{source}: not found; give a Scene folder or a photo folder, video or dataset")
    with cli_warnings("export-dataset"):
        try:
            scene = scene_for(source, out.parent / ".pointweave_scenes")
        except IngestError as err:  # ingest's own fix (its --format) would mislead here
            why = str(err).splitlines()[0].removeprefix(f"{source}: ").split("; ")[0]
            raise PointWeaveError(f"{source}: not a Scene folder (no scene.json) and not an input `pointweave "
                                  f"ingest` reads ({why}); give a Scene folder, or run `pointweave ingest` on it "
                                  "first") from None
        result = export_dataset(scene, out, args.format, overwrite=args.overwrite)
        if not result.points:
            warnings.warn(f"{scene.root}: the Scene has no SfM points, so the export has none; initialise the "
                          "trainer randomly (gsplat: --init_type random)", stacklevel=1)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:  # the result, also with --quiet (which silences progress only, as everywhere)
        print(f"wrote {result.frames} frames and {result.points} points as a {result.format} dataset to "
              f"{result.path}")
    return 0
