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

from pipelines.sizes import size_type

# ``--encode-size``: both sides multiples of 8 (the stride-4 grid and the backbone's 2x2 windows at
# 1/4 resolution) and at least 16
encode_size_type = size_type(minimum=16, multiple=8)


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def number_in(kind, low=None, high=None, low_open: bool = False):
    """An argparse type: ``kind`` (int or float) within ``[low, high]`` (``(low, high]`` with
    ``low_open``); the error names the range and the value, argparse adds the option."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got "
                                             f"{text!r}") from None
        if kind is float and value != value:  # NaN
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
        too_low = low is not None and (value <= low if low_open else value < low)
        too_high = high is not None and value > high
        if too_low or too_high:
            lo = "" if low is None else f"{'>' if low_open else '>='} {_fmt(low)}"
            hi = "" if high is None else f"<= {_fmt(high)}"
            raise argparse.ArgumentTypeError(f"must be {' and '.join(x for x in (lo, hi) if x)}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse's "invalid int value" wording
    # the range, for the test that walks every option of every command (tests/test_cli_option_walk.py)
    parse.kind, parse.low, parse.high, parse.low_open = kind, low, high, low_open
    return parse


# Seeds: what numpy and torch accept everywhere.
seed_type = number_in(int, 0, 2**32 - 1)


def budget_type(text: str) -> str:
    """argparse type for ``--point-budget``: checked here, kept as text (the config stores the name)."""
    from pointweave.errors import PointWeaveError
    from pointweave.model.budget import parse_budget

    try:
        parse_budget(text)
    except PointWeaveError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def agreement_type(text: str) -> str:
    """argparse type for ``--agreement``: checked here, kept as text."""
    from pointweave.errors import PointWeaveError
    from pointweave.pretrained import parse_agreement

    try:
        parse_agreement(text)
    except PointWeaveError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


# The habits every command shares (issue #31): the same option, the same name and meaning everywhere.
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


def add_model_arguments(parser: argparse.ArgumentParser, point_budget: bool = True, k_min: bool = True) -> None:
    """The model flags; ``point_budget`` adds ``--point-budget`` (commands that encode, not those that
    train or render already-encoded points), ``k_min`` adds ``--k-min`` (commands that render)."""
    group = parser.add_argument_group("model")
    group.add_argument("--preset", default=None,
                       help="model preset (default: the checkpoint's, else cpu-sparse, the shipped default; "
                            "cpu: the stage-5 weights, without the SfM-point input)")
    group.add_argument("--checkpoint", default=None,
                       help="weights from `pointweave train` (default: pointweave/weights/<preset>.pt when shipped)")
    group.add_argument("--untrained", action="store_true",
                       help="no trained weights yet: run with seeded random weights (plumbing check only)")
    group.add_argument("--seed", type=seed_type, default=0, help="seed of the --untrained random weights")
    group.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    if k_min:
        group.add_argument("--k-min", type=number_in(int, 0, 512), default=None, metavar="N",
                           help="adaptive K per pixel: pixels with few points nearby attend over as few as N "
                                "candidates (0: a fixed K everywhere; default: the preset's)")
        group.add_argument("--decoder-precision", choices=("float32", "bfloat16"), default=None,
                           help="bfloat16: the decoder under bfloat16 autocast, for GPUs and CPUs with native "
                                "bfloat16 (~0.002 colour RMS from float32; time it with `pointweave bench "
                                "--decoder-precisions`); default float32")
    if not point_budget:
        return
    from pointweave.model.budget import BUDGET_SETTINGS
    from pointweave.model.refine import REFINE_LEVELS

    group.add_argument("--refine", default=None, choices=list(REFINE_LEVELS),
                       help="refine each context view's depth against the scene's other photos before rendering "
                            "(off: the feed-forward points; default: the preset's)")
    group.add_argument("--agreement", default=None, type=agreement_type, metavar="TOL|off",
                       help="drop points another context view sees through by more than TOL in log depth "
                            "(off: keep every point; default: the preset's)")
    group.add_argument("--point-budget", default=None, type=budget_type, metavar="NAME",
                       help="points kept at encode time: " + ", ".join(BUDGET_SETTINGS)
                       + ", or MODE:key=value,... (default: the preset's; 'adaptive' thins to stride 8 where "
                       "the photos are uniform)")


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="a photo folder, a video file, a dataset folder or a Scene folder")
    group = parser.add_argument_group("scene")
    group.add_argument("--context", type=number_in(int, 2, 8), default=None, metavar="N",
                       help="views per context set (2-8; default: 2 per frame; with --fixed-context or for "
                            "export-ply 4 around an object, 3 forward-facing)")
    group.add_argument("--encode-size", type=encode_size_type, default=None, metavar="WxH",
                       help="size the context views are encoded at, multiples of 8 (default: long side 256)")
    group.add_argument("--scene-dir", default=None,
                       help="where an ingested Scene is written (default: <output stem>_scene beside the output)")
    group.add_argument("--reingest", action="store_true", help="ingest again even if --scene-dir holds this input")


def add_context_arguments(parser: argparse.ArgumentParser) -> None:
    """Per-frame context options (commands that render from photos, not from saved points)."""
    group = parser.add_argument_group("per-frame context")
    group.add_argument("--fixed-context", action="store_true",
                       help="encode one set of views for the whole video (fastest; frames far from those "
                            "views get worse) instead of the views that serve each frame")
    group.add_argument("--blend", type=number_in(float, 0, 100), default=1.0, metavar="SPACINGS",
                       help="transition width round a change of context set, in capture spacings of camera "
                            "motion (default 1; 0 switches hard, fastest)")
    group.add_argument("--transition", choices=("auto", "union", "crossfade"), default="auto",
                       help="union: frames at a switch render from both sets' views together, so nothing is "
                            "drawn twice; crossfade: blend the two sets' renders; auto (default): union except "
                            "around an object")


def add_render_arguments(parser: argparse.ArgumentParser, default_frames: int = 120) -> None:
    group = parser.add_argument_group("video")
    group.add_argument("--trajectory", default="auto",
                       help="auto, interpolate, orbit, spiral, or a camera_path.json / cameras.json (input world)")
    group.add_argument("--frames", type=number_in(int, 2, 100_000), default=default_frames,
                       help=f"frames (default {default_frames})")
    group.add_argument("--fps", type=number_in(float, 0, 240, low_open=True), default=None,
                       help="frames per second (default: a camera_path.json's own, else 30)")
    group.add_argument("--size", type=size_type(), default=None, metavar="WxH",
                       help="video size (default: the encode size)")
    group.add_argument("--K", type=number_in(int, 1, 512), default=None,
                       help="candidate points per ray, 1-512 (default: the preset's, 20; more than the scene's "
                            "points is clamped, with a warning)")
    group.add_argument("--chunk", type=number_in(int, 16, 2**24), default=None,
                       help="pixels per render chunk (default: from the budget)")
    group.add_argument("--memory-budget", type=number_in(float, 16, 2**20), default=1024.0, metavar="MB",
                       help="memory the per-pixel render stages may hold (default 1024 MB)")
    group.add_argument("--output-format", choices=("mp4", "images"), default="mp4",
                       help="mp4 (H.264, default) or images: one PNG per frame (frame_00000.png, ...) in the "
                            "folder -o names")
    group.add_argument("--contact-frames", type=number_in(int, 1, 64), default=8,
                       help="frames on the contact sheet (default 8)")
    group.add_argument("--crf", type=number_in(int, 0, 51), default=18,
                       help="x264 quality 0-51, lower is better (default 18)")


def config_from_args(args: argparse.Namespace):
    """A :class:`pipelines.render.config.FlythroughConfig` from whatever of these flags ``args`` has."""
    from pipelines.render.config import FlythroughConfig

    names = {
        "frames": "frames", "fps": "fps", "size": "size", "encode_size": "encode_size", "context": "context",
        "K": "K", "chunk": "chunk", "memory_budget": "memory_budget_mb", "trajectory": "trajectory",
        "preset": "preset", "checkpoint": "checkpoint", "untrained": "untrained", "device": "device",
        "point_budget": "point_budget", "k_min": "k_min", "decoder_precision": "decoder_precision",
        "contact_frames": "contact_frames", "crf": "crf", "scene_dir": "scene_dir", "reingest": "reingest",
        "overwrite": "overwrite", "seed": "seed", "adapt_seconds": "adapt_seconds",
        "fixed_context": "fixed_context", "output_format": "output_format", "blend": "blend",
        "transition": "transition", "refine": "refine", "agreement": "agreement",
    }
    kwargs = {field: getattr(args, arg) for arg, field in names.items() if hasattr(args, arg)}
    kwargs["progress"] = not getattr(args, "quiet", False)
    if getattr(args, "ply", None):
        kwargs["ply"] = args.ply
    return FlythroughConfig(**kwargs)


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
