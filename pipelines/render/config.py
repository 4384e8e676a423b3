"""What one fly-through (or ``pointweave render``) is asked to do: :class:`FlythroughConfig`, its
error type, and the checks that refuse an unusable option before any slow stage."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from pipelines.render.context_choice import DEFAULT_MARGIN, TRANSITIONS
from pipelines.render.frame_sinks import OUTPUT_FORMATS
from pipelines.sizes import size_type
from pointweave.errors import PointWeaveError
from pointweave.options import DECODER_PRECISIONS, DecoderPrecision, RefineLevel

__all__ = [
    "BYTES_PER_PIXEL_CANDIDATE",
    "DEFAULT_FPS",
    "ENCODE_LONG_SIDE",
    "FlythroughConfig",
    "FlythroughError",
    "MAX_KEYS",
    "OutputFormat",
    "PER_FRAME_CONTEXT",
    "SIZE_MULTIPLE",
    "TRAJECTORY_KINDS",
    "TrajectoryKind",
    "Transition",
    "check_options",
]

#: The named trajectories; ``FlythroughConfig.trajectory`` also takes a camera path file.
TrajectoryKind = Literal["auto", "interpolate", "orbit", "spiral"]
TRAJECTORY_KINDS: tuple[str, ...] = get_args(TrajectoryKind)
#: How a context switch is drawn: ``auto`` picks one of :data:`pipelines.render.context_choice.TRANSITIONS`.
Transition = Literal["auto", "union", "crossfade"]
#: What the video is written as: an H.264 MP4 or a folder of PNG frames.
OutputFormat = Literal["mp4", "images"]
#: how a video larger than the encode size gets its resolution (:mod:`pointweave.model.detail`)
DetailLevel = Literal["off", "transfer"]
DEFAULT_FPS = 30.0
PER_FRAME_CONTEXT = 2  # views per set with per-frame context: the model is trained on 2
ENCODE_LONG_SIDE = 256  # the paper's working size; encoding cost grows with the pixel count
MAX_VIDEO_LONG_SIDE = 1280  # the default video: the photos' own size up to 720p's long side
SIZE_MULTIPLE = 8  # stride 4, and even 1/4-resolution grids for the backbone's 2x2 windows
MAX_KEYS = 12  # interpolating more keys than this makes a jittery path on dense captures
# Peak-RSS growth of one render chunk per target pixel and candidate, on the cpu preset (C = 32, R = 8),
# doubled for margin.
BYTES_PER_PIXEL_CANDIDATE = 1_000


class FlythroughError(PointWeaveError):
    """A fly-through input or option that cannot be used."""


def _check_budget(text: str) -> None:
    from pointweave.model.budget import parse_budget

    parse_budget(text)


def _check_agreement(text: str) -> None:
    from pointweave.pretrained import parse_agreement

    parse_agreement(text)


def _check_ray(text: str) -> None:
    if not text.strip():
        raise FlythroughError("--ray must be auto or a Ray address such as 10.0.0.5:6379, got an empty text")


def _flag(**spec) -> dict:
    """``field(metadata=...)``: how :mod:`pipelines.cli.from_config` spells the field as a flag."""
    return {"metadata": spec}


@dataclass(frozen=True)
class FlythroughConfig:
    """Options of one fly-through or ``pointweave render`` (the CLI's flags, typed). Each field's docstring
    is its flag's ``--help``. What the job reports to while it runs (a per-frame callback, ingest options)
    are arguments of :func:`pipelines.render.flythrough.run_flythrough`, not options here."""

    frames: int = field(default=120, **_flag(range=(2, 100_000)))
    """frames of the video (default 120; a camera path file fixes its own)"""
    fps: float | None = field(default=None, **_flag(range=(0, 240), low_open=True))
    """frames per second (default: a camera_path.json's own, else 30)"""
    size: tuple[int, int] | None = field(default=None, **_flag(type=size_type(), metavar="WxH"))
    """video size (default: the photos' aspect at their own long side, at most 1280; with --detail off the
    encode size)"""
    detail: DetailLevel = "transfer"
    """above the encode size: transfer (default) renders the network at the encode size's long side and takes
    the detail from the photos where they agree; off renders the network at the video size (slower, softer)"""
    encode_size: tuple[int, int] | None = field(default=None, **_flag(
        type=size_type(minimum=16, multiple=SIZE_MULTIPLE), metavar="WxH"))
    """size the context views are encoded at, multiples of 8 (default: the video size scaled to a long side of
    at most 256, else the first context view's, long side 256)"""
    context: int | None = field(default=None, **_flag(range=(2, 8), metavar="N"))
    """views per context set (2-8; default: 2 per frame; with --fixed-context or for export-ply 4 around an
    object, 3 forward-facing)"""
    fixed_context: bool = False
    """encode one set of views for the whole video (fastest; frames far from those views get worse) instead of
    the views that serve each frame"""
    blend: float = field(default=DEFAULT_MARGIN, **_flag(range=(0, 100), metavar="SPACINGS"))
    """transition width round a change of context set, in capture spacings of camera motion (default 1; 0
    switches hard, fastest)"""
    transition: Transition = "auto"
    """union: frames at a switch render from both sets' views together, so nothing is drawn twice; crossfade:
    blend the two sets' renders; auto (default): union except around an object"""
    output_format: OutputFormat = "mp4"
    """mp4 (H.264, default) or images: one PNG per frame (frame_00000.png, ...) in the folder -o names"""
    K: int | None = field(default=None, **_flag(range=(1, 512)))
    """candidate points per ray, 1-512 (default: the preset's, 20; more than the scene's points is clamped,
    with a warning)"""
    chunk: int | None = field(default=None, **_flag(range=(16, 2**24)))
    """pixels per render chunk (default: from the memory budget)"""
    memory_budget_mb: float = field(default=1024.0, **_flag(flags="--memory-budget", range=(16, 2**20),
                                                            metavar="MB"))
    """memory the per-pixel render stages and the cache of encoded context sets may hold (default 1024 MB)"""
    trajectory: TrajectoryKind | str = "auto"
    """auto, interpolate, orbit, spiral, or a camera_path.json / cameras.json (input world)"""
    preset: str | None = None
    """model preset (default: the checkpoint's, else cpu-sparse, the shipped default; cpu: the stage-5
    weights, without the SfM-point input)"""
    checkpoint: str | None = None
    """weights from `pointweave train` (default: pointweave/weights/<preset>.pt when shipped)"""
    untrained: bool = False
    """no trained weights yet: run with seeded random weights (plumbing check only)"""
    device: str = "cpu"
    """cpu, cuda or cuda:N (default cpu)"""
    point_budget: str | None = field(default=None, **_flag(check=_check_budget, metavar="NAME"))
    """points kept at encode time: stride4, stride8, merge, merge+conf, adaptive, or MODE:key=value,...
    (default: the preset's; 'adaptive' thins to stride 8 where the photos are uniform)"""
    k_min: int | None = field(default=None, **_flag(range=(0, 512), metavar="N"))
    """adaptive K per pixel: pixels with few points nearby attend over as few as N candidates (0: a fixed K
    everywhere; default: the preset's)"""
    decoder_precision: DecoderPrecision | None = None
    """bfloat16: the decoder under bfloat16 autocast, for GPUs and CPUs with native bfloat16 (close to float32,
    not equal; time it with `pointweave bench --decoder-precisions`); default float32"""
    refine: RefineLevel | None = None
    """refine each context view's depth against the scene's other photos before rendering (off: the
    feed-forward points; default: the preset's)"""
    agreement: str | None = field(default=None, **_flag(check=_check_agreement, metavar="TOL|off"))
    """drop points another context view sees through by more than TOL in log depth (off: keep every point;
    default: the preset's)"""
    contact_frames: int = field(default=8, **_flag(range=(1, 64)))
    """frames on the contact sheet (default 8)"""
    crf: int = field(default=18, **_flag(range=(0, 51)))
    """x264 quality 0-51, lower is better (default 18)"""
    ply: str | None = None
    """also export the encoded points to this PLY"""
    scene_dir: str | None = None
    """where an ingested Scene is written (default: <output stem>_scene beside the output)"""
    reingest: bool = False
    """ingest again even if --scene-dir holds this input"""
    overwrite: bool = False
    """replace existing outputs (default: refuse when one exists)"""
    progress: bool = True
    """progress bars and progress lines on stderr (the CLI's --quiet turns them off)"""
    seed: int = field(default=0, **_flag(range=(0, 2**32 - 1)))
    """seed of the --untrained random weights"""
    adapt_seconds: float = field(default=0.0, **_flag(range=(0, 86400), metavar="N"))
    """fine-tune the model on this scene's own photos for N seconds before encoding (slower, more accurate; see
    `pointweave adapt`)"""
    ray: str | None = field(default=None, **_flag(check=_check_ray, metavar="auto|ADDRESS"))
    """render the frames on Ray workers, one torch thread each, each with the model, the Scene and its encodes of
    one run of frames (the frames of one process with one thread): auto joins RAY_ADDRESS or starts a local Ray
    on this machine's cores, an ADDRESS (the head's host:port) joins that cluster (default: off, one process;
    needs pip install -e '.[cluster]')"""

    def __post_init__(self) -> None:
        # the named choices, refused here rather than after the scene is ingested and the model loaded
        choices = (("--transition", self.transition, get_args(Transition)),
                   ("--output-format", self.output_format, OUTPUT_FORMATS),
                   ("--decoder-precision", self.decoder_precision, (None, *DECODER_PRECISIONS)),
                   ("--refine", self.refine, (None, *get_args(RefineLevel))),
                   ("--detail", self.detail, get_args(DetailLevel)))
        for option, value, valid in choices:
            if value not in valid:
                names = ", ".join(str(v) for v in valid if v is not None)
                raise FlythroughError(f"{option} must be one of {names}, got {value!r}")


def context_too_large(scene, views: int) -> FlythroughError:
    """The one line for ``--context`` above the views an ingested Scene has."""
    return FlythroughError(f"{scene.root}: {len(scene)} views, but --context {views} needs at least {views}; "
                           "lower --context (2 is the least), or add photos and ingest again")


def check_options(cfg: FlythroughConfig) -> None:
    """One-line errors for options that cannot work, before any slow stage."""
    if cfg.context is not None and not 2 <= cfg.context <= 8:
        raise FlythroughError(f"--context must be 2-8, got {cfg.context}")
    if cfg.output_format not in OUTPUT_FORMATS:
        raise FlythroughError(f"--output-format must be one of {', '.join(OUTPUT_FORMATS)}, got {cfg.output_format!r}")
    if cfg.transition not in (*TRANSITIONS, "auto"):
        raise FlythroughError(f"--transition must be auto, {' or '.join(TRANSITIONS)}, got {cfg.transition!r}")
    if not (np.isfinite(cfg.blend) and cfg.blend >= 0):
        raise FlythroughError(f"--blend must be a number of capture spacings >= 0, got {cfg.blend}")
    checks = [("--fps", cfg.fps, cfg.fps is None or 0 < cfg.fps <= 240, "> 0 and <= 240"),
              ("--crf", cfg.crf, 0 <= cfg.crf <= 51, "0-51"),
              ("--memory-budget", cfg.memory_budget_mb, cfg.memory_budget_mb >= 16, ">= 16 MB"),
              ("--chunk", cfg.chunk, cfg.chunk is None or cfg.chunk >= 16, ">= 16"),
              ("--K", cfg.K, cfg.K is None or cfg.K >= 1, ">= 1"),
              ("--adapt-seconds", cfg.adapt_seconds, cfg.adapt_seconds >= 0, ">= 0"),
              ("--contact-frames", cfg.contact_frames, cfg.contact_frames >= 1, ">= 1")]
    for option, value, ok, what in checks:
        if not ok:  # NaN fails every comparison, so it lands here too
            raise FlythroughError(f"{option} must be {what}, got {value}")
