"""`pointweave flythrough INPUT -o out.mp4`: photos, a video or a Scene → a fly-through video."""

from __future__ import annotations

import argparse

from pipelines.cli.model_args import (
    add_config_arguments,
    add_context_arguments,
    add_json_argument,
    add_model_arguments,
    add_output_argument,
    add_quiet_argument,
    add_render_arguments,
    add_scene_arguments,
    cli_warnings,
    config_from_args,
    print_video_summary,
)

HELP = "Render a fly-through video (H.264 MP4) of a photo folder, a video or a Scene."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.render.config import FlythroughConfig

    add_scene_arguments(parser)
    add_output_argument(parser, "the .mp4 to write, or the folder of PNG frames with "
                        "--output-format images (plus _contact.png, _cameras.json, _support.png and _timings.json "
                        "beside it)")
    add_config_arguments(parser, FlythroughConfig, ["ply", "overwrite"])
    add_quiet_argument(parser)
    add_json_argument(parser, "the run's summary")
    add_render_arguments(parser)
    add_context_arguments(parser)
    add_model_arguments(parser)
    add_config_arguments(parser, FlythroughConfig, ["adapt_seconds"])
    add_config_arguments(parser, FlythroughConfig, ["detail"])
    add_config_arguments(parser.add_argument_group("cluster"), FlythroughConfig, ["ray"])


def capture_note(args: argparse.Namespace, cfg, then=None):
    """The ``on_frame`` callback for :func:`pipelines.render.flythrough.run_flythrough` that prints the capture-gap
    line of the fly-through's Scene (:func:`pipelines.render.report.capture_gap_line`) once, at the first frame,
    right under the estimate, then calls ``then(done, total)`` (when given); when the input already is a Scene
    the line is printed now instead, before the model loads. With --quiet (``cfg.progress`` off): ``then``."""
    from pathlib import Path

    from pipelines.render.outputs import output_paths
    from pipelines.render.report import capture_gap_line, say
    from pointweave.scene import SCENE_FILE

    if not cfg.progress:
        return then
    video = output_paths(args.output, cfg.output_format)["video"]
    ingested = Path(cfg.scene_dir) if cfg.scene_dir else video.with_name(video.stem + "_scene")  # as run_flythrough
    given = (Path(args.input) / SCENE_FILE).is_file()
    pending = [Path(args.input) if given else ingested]  # the Scene not yet looked at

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
    return on_frame


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pipelines.cli.scenes import require_context_views
    from pipelines.render.flythrough import run_flythrough

    require_context_views(Path(args.input), args.context, "flythrough")  # before the model loads or SfM runs
    with cli_warnings("flythrough"):
        cfg = config_from_args(args)
        summary = run_flythrough(args.input, args.output, cfg, on_frame=capture_note(args, cfg))
    height, width = summary["video_size"]
    print_video_summary(args, summary, f"{summary['frames']} frames, {width}x{height}")
    return 0
