"""`pointweave render --points points.ply -o out.mp4`: a fly-through from exported points."""

from __future__ import annotations

import argparse

from pipelines.cli.model_args import (
    add_json_argument,
    add_model_arguments,
    add_output_argument,
    add_overwrite_argument,
    add_quiet_argument,
    add_render_arguments,
    cli_warnings,
    config_from_args,
    print_video_summary,
)

HELP = "Render a video from a PLY written by `pointweave export-ply` (no re-encoding)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", required=True, help="points.ply (with its .pointweave.json and .npz beside it)")
    add_output_argument(parser, "the .mp4 to write")
    parser.add_argument("--scene", default=None,
                        help="Scene whose cameras the trajectory passes (default: the one the sidecar names, "
                             "else the context cameras)")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "the run's summary")
    add_render_arguments(parser)
    add_model_arguments(parser, point_budget=False)


def run(args: argparse.Namespace) -> int:
    from pipelines.render.flythrough import run_render

    with cli_warnings("render"):
        summary = run_render(args.points, args.output, config_from_args(args), scene_path=args.scene)
    print_video_summary(args, summary, f"{summary['frames']} frames from {summary['points']} points")
    return 0
