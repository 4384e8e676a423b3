"""`pointweave flythrough INPUT -o out.mp4`: photos, a video or a Scene → a fly-through video."""

from __future__ import annotations

import argparse

from pipelines.cli.model_args import (
    add_context_arguments,
    add_json_argument,
    add_model_arguments,
    add_output_argument,
    add_overwrite_argument,
    add_quiet_argument,
    add_render_arguments,
    add_scene_arguments,
    cli_warnings,
    config_from_args,
    number_in,
    print_video_summary,
)

HELP = "Render a fly-through video (H.264 MP4) of a photo folder, a video or a Scene."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scene_arguments(parser)
    add_output_argument(parser, "the .mp4 to write, or the folder of PNG frames with "
                        "--output-format images (plus _contact.png, _cameras.json, _support.png and _timings.json "
                        "beside it)")
    parser.add_argument("--ply", default=None, help="also export the encoded points to this PLY")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "the run's summary")
    add_render_arguments(parser)
    add_context_arguments(parser)
    add_model_arguments(parser)
    parser.add_argument("--adapt-seconds", type=number_in(float, 0, 86400), default=0.0, metavar="N",
                        help="fine-tune the model on this scene's own photos for N seconds before encoding "
                             "(slower, more accurate; see `pointweave adapt`)")


def capture_note(args: argparse.Namespace, cfg):
    """``cfg`` whose ``on_frame`` prints the capture-gap line of the fly-through's Scene
    (:func:`pipelines.render.report.capture_gap_line`) once, at the first frame, right under the estimate; when
    the input already is a Scene it is printed now instead, before the model loads. ``cfg`` as is with --quiet."""
    from dataclasses import replace
    from pathlib import Path

    from pipelines.render.outputs import output_paths
    from pipelines.render.report import capture_gap_line, say
    from pointweave.scene import SCENE_FILE

    if not cfg.progress:
        return cfg
    video = output_paths(args.output, cfg.output_format)["video"]
    ingested = Path(cfg.scene_dir) if cfg.scene_dir else video.with_name(video.stem + "_scene")  # as run_flythrough
    given = (Path(args.input) / SCENE_FILE).is_file()
    pending = [Path(args.input) if given else ingested]  # the Scene not yet looked at
    then = cfg.on_frame

    def note() -> None:
        line = capture_gap_line(pending.pop()) if pending else None
        if line:
            say(True, line)

    def on_frame(done: int, total: int) -> None:
        note()
        if then is not None:
            then(done, total)

    if given:
        note()
    return replace(cfg, on_frame=on_frame)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pipelines.cli.scenes import require_context_views
    from pipelines.render.flythrough import run_flythrough

    require_context_views(Path(args.input), args.context, "flythrough")  # before the model loads or SfM runs
    with cli_warnings("flythrough"):
        summary = run_flythrough(args.input, args.output, capture_note(args, config_from_args(args)))
    height, width = summary["video_size"]
    print_video_summary(args, summary, f"{summary['frames']} frames, {width}x{height}")
    return 0
