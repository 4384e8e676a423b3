"""What one fly-through (or ``pointweave render``) is asked to do: :class:`FlythroughConfig`, its
error type, and the checks that refuse an unusable option before any slow stage."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipelines.render.context_choice import DEFAULT_MARGIN, TRANSITIONS
from pipelines.render.frame_sinks import OUTPUT_FORMATS
from pointweave.errors import PointWeaveError

__all__ = [
    "BYTES_PER_PIXEL_CANDIDATE",
    "DEFAULT_FPS",
    "ENCODE_LONG_SIDE",
    "FlythroughConfig",
    "FlythroughError",
    "MAX_KEYS",
    "PER_FRAME_CONTEXT",
    "SIZE_MULTIPLE",
    "TRAJECTORY_KINDS",
    "check_options",
]

TRAJECTORY_KINDS = ("auto", "interpolate", "orbit", "spiral")
DEFAULT_FPS = 30.0
PER_FRAME_CONTEXT = 2  # views per set with per-frame context: the model is trained on 2 (measured: see README)
ENCODE_LONG_SIDE = 256  # the paper's working size; encoding cost grows with the pixel count
SIZE_MULTIPLE = 8  # stride 4, and even 1/4-resolution grids for the backbone's 2x2 windows
MAX_KEYS = 12  # interpolating more keys than this makes a jittery path on dense captures
# Peak-RSS growth of one render chunk per target pixel and candidate, measured on the cpu preset
# (C = 32, R = 8) as ≈ 500 bytes (chunk 4096 vs 16384 at K = 20: +110 MB); doubled for margin.
BYTES_PER_PIXEL_CANDIDATE = 1_000


class FlythroughError(PointWeaveError):
    """A fly-through input or option that cannot be used."""


@dataclass
class FlythroughConfig:
    """Options of one fly-through (the CLI's flags, typed).

    Attributes:
        frames: number of video frames (ignored when ``trajectory`` is a file, which fixes them).
        fps: video frame rate; None: a camera path file's own ``fps``, else :data:`DEFAULT_FPS`.
        size: ``(H, W)`` of the video; default: ``encode_size``.
        encode_size: ``(H, W)`` the context views are encoded at; default: ``size`` scaled to a
            long side of at most 256 (multiples of 8), else the first context view's size capped
            at a long side of 256.
        context: views per context set (2-8); default :data:`PER_FRAME_CONTEXT` with per-frame
            context, :func:`pipelines.render.frame_context.default_context_count` with ``fixed_context``.
        fixed_context: encode one set of views (chosen to cover the Scene) for the whole video
            instead of the views that serve each frame: one encode, the fastest, but frames far
            from those views are worse.
        blend: width of the transition round a context switch, in capture spacings of camera
            motion (0: switch hard).
        transition: ``"union"`` (render the switch from both sets' union of views), ``"crossfade"``
            (blend the two sets' renders) or ``"auto"`` (union except around an object; see
            :func:`pipelines.render.frame_context.resolve_transition` and
            :mod:`pipelines.render.context_choice`).
        output_format: ``mp4`` (H.264) or ``images`` (a folder of PNG frames).
        K: candidates per ray (default: the preset's).
        chunk: target pixels per render chunk (default: from ``memory_budget_mb``).
        memory_budget_mb: what the per-pixel render stages may hold at once.
        trajectory: ``auto``/``interpolate``/``orbit``/``spiral`` or a ``camera_path.json`` /
            ``cameras.json`` file in the input world.
        preset, checkpoint, untrained, device: the model (see :func:`pointweave.pretrained.load_model`).
        point_budget: a named point budget (:data:`pointweave.model.budget.BUDGET_SETTINGS`) applied at
            encode time instead of the preset's default; None keeps the preset's.
        k_min: adaptive K per pixel (``PointWeave.render(k_min=...)``); None keeps the preset's.
        decoder_precision: ``"float32"``/``"bfloat16"`` (:class:`pointweave.options.RenderOptions`); None: float32.
        refine: depth refinement level against the scene's other photos (``--refine``); None: the preset's.
        agreement: ``"off"`` or a log-depth tolerance of the cross-view agreement filter; None: the preset's.
        contact_frames: frames on the contact sheet.
        crf: x264 quality (lower is better).
        ply: also export the encoded points to this PLY (see :mod:`pointweave.ply`).
        scene_dir: where an ingested Scene goes (default ``<video stem>_scene`` beside the video).
        reingest: ingest again even if ``scene_dir`` already holds this input's Scene.
        overwrite: replace existing outputs.
        progress: show progress bars.
        seed: seed of the untrained model's random weights.
    """

    frames: int = 120
    fps: float | None = None  # None: a camera path file's own rate, else DEFAULT_FPS
    size: tuple[int, int] | None = None
    encode_size: tuple[int, int] | None = None
    context: int | None = None
    fixed_context: bool = False
    blend: float = DEFAULT_MARGIN
    transition: str = "auto"
    output_format: str = "mp4"
    K: int | None = None
    chunk: int | None = None
    memory_budget_mb: float = 1024.0
    trajectory: str = "auto"
    preset: str | None = None
    checkpoint: str | None = None
    untrained: bool = False
    device: str = "cpu"
    point_budget: str | None = None
    k_min: int | None = None
    decoder_precision: str | None = None
    refine: str | None = None
    agreement: str | None = None
    contact_frames: int = 8
    crf: int = 18
    ply: str | None = None
    scene_dir: str | None = None
    reingest: bool = False
    overwrite: bool = False
    progress: bool = True
    seed: int = 0
    adapt_seconds: float = 0.0          # > 0: per-scene adaptation (pipelines.training.adapt) before encoding
    ingest_options: dict[str, Any] = field(default_factory=dict)
    on_frame: Any = None                # on_frame(done, total) as each frame is rendered (the viewer's progress)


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
