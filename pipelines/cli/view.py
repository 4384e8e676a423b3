"""`pointweave view INPUT`: a browser viewer that renders live, edits camera paths and shows support."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pipelines.cli.model_args import (
    add_config_arguments,
    add_model_arguments,
    add_scene_arguments,
    cli_warnings,
    config_from_args,
    number_in,
)

HELP = "Open a browser viewer (viser) of a photo folder, video, Scene or featured PLY: live render, camera paths."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.render.config import FlythroughConfig

    add_scene_arguments(parser)
    group = parser.add_argument_group("server")
    group.add_argument("--host", default="127.0.0.1",
                       help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 shares it on "
                            "the network)")
    group.add_argument("--port", type=number_in(int, 1, 65535), default=8080,
                       help="port (default 8080; the next free one if taken)")
    group.add_argument("-o", "--output-dir", default="out/view",
                       help="where saved camera paths and rendered videos go (default out/view)")
    group.add_argument("--preview-width", type=number_in(int, 16, 4096), default=80,
                       help="width of the frames while moving (default 80)")
    group.add_argument("--render-width", type=number_in(int, 16, 4096), default=256,
                       help="width of the refined view (default 256)")
    group.add_argument("--points-shown", type=number_in(int, 0, 10**7), default=30_000,
                       help="featured points drawn (default 30000)")
    add_config_arguments(group, FlythroughConfig, ["K", "memory_budget_mb"])
    group.add_argument("--quiet", action="store_true", help="no progress messages")
    add_model_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.scenes import require_context_views
    from pipelines.render.config import FlythroughError
    from pipelines.viewer.app import ViewerApp, ViewerOptions, serve_notice
    from pipelines.viewer.source import load_source

    if not 0 <= args.port <= 65535:
        raise FlythroughError(f"--port must be 0-65535, got {args.port}")
    for flag, value in (("--preview-width", args.preview_width), ("--render-width", args.render_width)):
        if not 8 <= value <= 2048:
            raise FlythroughError(f"{flag} must be 8-2048 pixels, got {value}")
    require_context_views(Path(args.input), args.context, "view")  # before the model loads or SfM runs
    cfg = config_from_args(args)
    out = Path(args.output_dir)
    scene_dir = Path(args.scene_dir) if args.scene_dir else out / f"{Path(args.input).stem}_scene"
    with cli_warnings("view"):  # for the whole session: a render's warnings are one line too
        source = load_source(args.input, cfg, scene_dir)
        options = ViewerOptions(host=args.host, port=args.port, output_dir=out, preview_width=args.preview_width,
                                full_width=args.render_width, points_shown=args.points_shown, quiet=args.quiet)
        app = ViewerApp(source, options)
        notice = serve_notice(args.host, app.port)
        if notice:
            print(notice, flush=True)
        taken = f"; port {args.port} was taken" if args.port and app.port != args.port else ""
        print(f"pointweave view: open {app.url}  (Ctrl-C stops the server{taken})", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            running = app.render_thread is not None and app.render_thread.is_alive()
            print("pointweave view: stopped" + (" (the render in progress was abandoned; its partial files are "
                                                "removed)" if running else ""), flush=True)
        finally:
            app.close()
    return 0
