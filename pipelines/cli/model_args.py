"""Arguments shared by `flythrough`, `export-ply` and `render`: the model, the device, the scene."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
import warnings
from collections.abc import Iterator

from pipelines.cli.from_config import add_config_arguments, number_in, seed_type  # noqa: F401 - the subcommands import them from here

# The habits every command shares: the same option, the same name and meaning everywhere.
QUIET_HELP = ("no progress bars or progress lines on stderr; the result on stdout, warnings and errors still "
              "print")
JSON_HELP = "print the report as one JSON object on stdout, and nothing else there"
OVERWRITE_HELP = "replace existing outputs (default: refuse when one exists)"


def add_output_argument(parser: argparse.ArgumentParser, what: str, required: bool = True, default=None) -> None:
    """``-o/--output/--out``: the one output option of every command, ``args.output``; ``what`` it names."""
    parser.add_argument("-o", "--output", "--out", dest="output", required=required, default=default,
                        metavar="OUTPUT", help=f"{what} (-o, --output and --out are one option)")


def add_overwrite_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)


def add_quiet_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help=QUIET_HELP)


def add_json_argument(parser: argparse.ArgumentParser, what: str = "") -> None:
    parser.add_argument("--json", action="store_true", help=JSON_HELP + (f" ({what})" if what else ""))


@contextlib.contextmanager
def progress_bars(enabled: bool) -> Iterator[None]:
    """No tqdm bar anywhere while the body runs when not ``enabled`` (``--quiet``), also in library code
    that takes no ``progress`` flag: every bar is made with ``disable=True``, and ``TQDM_DISABLE=1`` is set
    for child processes (tqdm reads it when imported). Both are put back afterwards."""
    if enabled:
        yield
        return
    from tqdm import std

    original = std.tqdm.__init__

    def quiet_init(self, *args, **kwargs):
        kwargs["disable"] = True
        original(self, *args, **kwargs)

    previous = os.environ.get("TQDM_DISABLE")
    std.tqdm.__init__ = quiet_init
    os.environ["TQDM_DISABLE"] = "1"
    try:
        yield
    finally:
        std.tqdm.__init__ = original
        if previous is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = previous


def _flythrough_config():
    from pipelines.render.config import FlythroughConfig

    return FlythroughConfig


def add_model_arguments(parser: argparse.ArgumentParser, point_budget: bool = True, k_min: bool = True) -> None:
    """The model flags; ``point_budget`` adds ``--refine``, ``--agreement`` and ``--point-budget`` (commands that
    encode, not those that train or render already-encoded points), ``k_min`` adds ``--k-min`` and
    ``--decoder-precision`` (commands that render)."""
    names = ["preset", "checkpoint", "untrained", "seed", "device"]
    names += ["k_min", "decoder_precision"] if k_min else []
    names += ["refine", "agreement", "point_budget"] if point_budget else []
    add_config_arguments(parser.add_argument_group("model"), _flythrough_config(), names)


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="a photo folder, a video file, a dataset folder or a Scene folder")
    add_config_arguments(parser.add_argument_group("scene"), _flythrough_config(),
                         ["context", "encode_size", "scene_dir", "reingest"])


def add_context_arguments(parser: argparse.ArgumentParser) -> None:
    """Per-frame context options (commands that render from photos, not from saved points)."""
    add_config_arguments(parser.add_argument_group("per-frame context"), _flythrough_config(),
                         ["fixed_context", "blend", "transition"])


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser.add_argument_group("video"), _flythrough_config(),
                         ["trajectory", "frames", "fps", "size", "K", "chunk", "memory_budget_mb", "output_format",
                          "contact_frames", "crf"])


def config_from_args(args: argparse.Namespace):
    """A :class:`pipelines.render.config.FlythroughConfig` from whatever of its flags ``args`` has
    (``--quiet``: ``progress`` off)."""
    from pipelines.cli import from_config

    return from_config.config_from_args(_flythrough_config(), args, progress=not getattr(args, "quiet", False))


def print_video_summary(args: argparse.Namespace, summary: dict, what: str) -> None:
    """``--json``: the whole summary on stdout; else one line: the video written, ``what`` it holds
    and the render speed."""
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
    else:
        print(f"wrote {summary['outputs']['video']} ({what}, {summary['render_ms_per_frame']:.0f} ms/frame render)")


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def cli_warnings(command: str) -> Iterator[None]:
    """Warnings as one line ``pointweave COMMAND: warning: ...`` on stderr, without source lines;
    SIGTERM (``kill``, a CI timeout) cleans up like Ctrl-C: partial outputs are removed."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = lambda message, *a, **k: print(f"pointweave {command}: warning: {message}",
                                                                  file=sys.stderr)
            yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
