"""Fly-through: photos / video / Scene → trajectory → per-frame context → render → MP4 or PNG frames.

Stages (each timed; the summary is printed and written beside the video):

    ingest      photos or a video → Scene folder (pycolmap), or a dataset through its importer;
                skipped for a Scene folder, reused when ``<video>_scene/`` already holds it
    trajectory  auto (:mod:`pipelines.render.auto_path`: a path that stays where the photos are) /
                interpolate / orbit / spiral through the Scene's cameras, or a file; its support
                (:mod:`pipelines.render.support`) is written as ``_support.png`` and into ``_cameras.json``
    encode      per frame, the V views that serve that camera (:mod:`pipelines.render.context_choice`),
                each distinct set encoded once into an LRU cache; ``--fixed-context`` encodes one
                set for the whole video (the fastest, the old behaviour)
    render      ``PointWeave.render`` of every frame from its set(s), cross-faded round a switch
                (:mod:`pipelines.render.context_render`)
    video       H.264 yuv420p MP4 streamed frame by frame (memory flat for any length), or one PNG
                per frame (``--output-format images``)

Everything is in the normalized frame; the cameras JSON is written in the input world.
Outputs are written under temporary names and renamed at the end (Ctrl-C leaves nothing).
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pipelines.render.context_choice import DEFAULT_MARGIN, PointSetCache, plan_context, scene_depth
from pipelines.render.context_render import ContextRenderer, fixed_plan
from pipelines.render.frame_sinks import OUTPUT_FORMATS, open_sink, stream_frames
from pipelines.render.support import capture_geometry, frame_support, save_support_png
from pipelines.render.trajectories import (
    CameraPathError,
    classify_layout,
    interpolate,
    load_camera_path,
    load_cameras_json,
    orbit,
    spiral,
    trajectory_fps,
)
from pointweave.atomic import atomic_file, check_output
from pointweave.cameras import Cameras
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity
from pointweave.scene import SCENE_FILE, Scene
from pointweave.views import fit_intrinsics as views_fit_intrinsics

__all__ = [
    "FlythroughConfig",
    "FlythroughError",
    "TRAJECTORY_KINDS",
    "choose_chunk",
    "default_context_count",
    "fit_intrinsics",
    "output_paths",
    "parse_size",
    "render_frames",
    "run_flythrough",
    "scene_cameras",
    "trajectory_cameras",
    "working_size",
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
            context, :func:`default_context_count` with ``fixed_context``.
        fixed_context: encode one set of views (chosen to cover the Scene) for the whole video
            instead of the views that serve each frame: one encode, the fastest, but frames far
            from those views are worse.
        blend: width of the cross-fade round a context switch, in capture spacings of camera
            motion (0: switch hard).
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


def _counted(frames: Iterator[Tensor], on_frame, total: int) -> Iterator[Tensor]:
    for done, frame in enumerate(frames, start=1):
        if on_frame is not None:
            on_frame(done, total)
        yield frame


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` → ``(H, W)``."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise FlythroughError(f"size must be WIDTHxHEIGHT in pixels (e.g. 256x256), got {text!r}") from None
    if width < 2 or height < 2 or width > 8192 or height > 8192:
        raise FlythroughError(f"size {text!r} must be between 2x2 and 8192x8192")
    return height, width


def output_paths(video: str | os.PathLike, output_format: str = "mp4") -> dict[str, Path]:
    """The files a fly-through writes: ``out.mp4`` (or, for ``images``, the folder ``out/`` of PNG
    frames; an ``.mp4`` suffix given with ``images`` is dropped) and its side files beside it."""
    video = Path(video)
    stem = video.with_suffix("") if video.suffix.lower() == ".mp4" or output_format == "mp4" else video
    if output_format == "images":
        video = stem
    return {"video": video, "contact": stem.with_name(stem.name + "_contact.png"),
            "cameras": stem.with_name(stem.name + "_cameras.json"),
            "timings": stem.with_name(stem.name + "_timings.json"),
            "support": stem.with_name(stem.name + "_support.png")}


def check_outputs(paths: list[Path], overwrite: bool) -> None:
    """Refuse existing or unwritable outputs before any work starts."""
    for path in paths:
        check_output(path, overwrite)
        parent = path.parent if str(path.parent) else Path(".")
        existing = parent
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise FlythroughError(f"{path}: cannot write there ({existing} is not a writable folder); "
                                  "choose another -o")


# ---------------------------------------------------------------------------------------- geometry

def fit_intrinsics(K: np.ndarray, height0: int, width0: int, height: int, width: int) -> np.ndarray:
    """``K`` ``(3, 3)`` of a ``height0 x width0`` image after ``pointweave.views.fit_image``'s
    centre crop to the target aspect and resize to ``height x width``."""
    return views_fit_intrinsics(K, height0, width0, height, width)


def working_size(aspect_hw: tuple[int, int], long_side: int = ENCODE_LONG_SIDE,
                 multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """``(H, W)`` with the aspect of ``aspect_hw``, long side ``long_side``, both multiples of ``multiple``."""
    h0, w0 = aspect_hw
    s = long_side / max(h0, w0)
    h = max(multiple, int(round(h0 * s / multiple)) * multiple)
    w = max(multiple, int(round(w0 * s / multiple)) * multiple)
    return h, w


def scene_cameras(scene: Scene, similarity: Similarity, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """All of the Scene's cameras in the normalized frame, fitted to ``size`` ``(H, W)``:
    w2c ``(N, 4, 4)`` and K ``(N, 3, 3)``, float64."""
    w2c = similarity.w2c_to_normalized(torch.from_numpy(scene.w2c_array()))
    K = np.stack([fit_intrinsics(v.K, v.height, v.width, *size) for v in scene.views])
    return w2c, torch.from_numpy(K)


def default_context_count(scene: Scene) -> int:
    """V for this Scene: more views around an object (each sees one side), fewer for a
    forward-facing capture (every view sees nearly all of it), never more than the Scene has."""
    n = len(scene)
    if n <= 2:
        return 2
    layout = classify_layout(torch.from_numpy(scene.w2c_array())) if n >= 3 else "walk"
    want = {"object": 4, "forward": 3, "walk": 4}[layout]
    return max(2, min(want, n, 8))


def _subsample_keys(n: int, frames: int) -> np.ndarray:
    keep = max(2, min(n, MAX_KEYS, frames // 4 if frames >= 8 else 2))
    return np.unique(np.round(np.linspace(0, n - 1, keep)).astype(np.int64))


def read_trajectory_file(spec: str | os.PathLike, size: tuple[int, int] | None, similarity: Similarity
                         ) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """A nerfstudio ``camera_path.json`` or a ``pointweave.cameras`` file (input world) → normalized
    w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` at ``size`` (default: the file's) and that size; one-line
    errors for anything else."""
    path = Path(spec)
    if path.suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {spec!r}: use one of {', '.join(TRAJECTORY_KINDS)} or a "
                              "camera_path.json / cameras.json file")
    if not path.is_file():
        raise CameraPathError(f"{path}: camera path file not found")
    try:
        head = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CameraPathError(f"{path}: not valid JSON ({err}); fix or re-export the file") from None
    if isinstance(head, dict) and head.get("schema") == "pointweave.cameras":
        w2c, K, file_size, frame = load_cameras_json(path)
        if frame == "world":
            w2c = similarity.w2c_to_normalized(w2c)
        out_size = size or file_size
        K = torch.from_numpy(np.stack([fit_intrinsics(k.numpy(), *file_size, *out_size) for k in K]))
    elif isinstance(head, dict) and ("camera_path" in head or "keyframes" in head):
        w2c, K, out_size = load_camera_path(path, image_size=size, similarity=similarity)
    else:
        raise CameraPathError(f"{path}: unknown trajectory format: expected a nerfstudio camera_path.json "
                              "('camera_path' list) or a pointweave.cameras file ('schema')")
    return w2c, K, out_size


def trajectory_cameras(spec: str, key_w2c: Tensor, key_K: Tensor, frames: int, size: tuple[int, int],
                       similarity: Similarity, near: float | None = None, far: float | None = None,
                       file_size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor, tuple[int, int], str]:
    """The fly-through's cameras in the normalized frame.

    Args:
        spec: a kind in :data:`TRAJECTORY_KINDS`, or a ``.json`` file: nerfstudio ``camera_path.json``
            or a ``pointweave.cameras`` list, in the input world.
        key_w2c, key_K: ``(N, 4, 4)``, ``(N, 3, 3)`` key cameras (normalized frame, capture order,
            intrinsics at ``size``).
        frames: frame count for the generated kinds.
        size: ``(H, W)`` of the generated kinds' output.
        similarity: world → normalized, for files.
        file_size: ``(H, W)`` a file's cameras are refitted to (default: the file's own size).
    Returns:
        w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` (float64), the output size and the kind used.
    """
    if spec in TRAJECTORY_KINDS:
        if frames < 2:
            raise FlythroughError(f"--frames must be at least 2, got {frames}")
        try:
            if spec == "auto":
                from pipelines.render.auto_path import auto_path

                w2c, K, kind, _ = auto_path(key_w2c, key_K, frames)
                spec = f"auto:{kind}"
            elif spec == "orbit":
                w2c, K = orbit(key_w2c, key_K, frames)
            elif spec == "spiral":
                w2c, K = spiral(key_w2c, key_K, frames, near=near, far=far)
            else:
                keys = _subsample_keys(len(key_w2c), frames)
                w2c, K = interpolate(key_w2c[keys], key_K[keys], frames)
        except ValueError as err:
            raise FlythroughError(f"cannot build a {spec} trajectory from these cameras ({err}); "
                                  "try --trajectory interpolate") from None
        out_size = size
    else:
        w2c, K, out_size = read_trajectory_file(spec, file_size, similarity)
        spec = f"file:{Path(spec).name}"
    if not (torch.isfinite(w2c).all() and torch.isfinite(K).all()):
        raise CameraPathError(f"trajectory {spec!r} produced non-finite cameras; check the input cameras")
    return w2c, K, out_size, spec


# ---------------------------------------------------------------------------------------- rendering

def choose_chunk(H: int, W: int, K: int, budget_mb: float, preset_chunk: int) -> int:
    """Pixels per render chunk so the per-pixel stages stay within ``budget_mb``.

    The result never depends on the chunk (only the per-pixel stages are chunked), so this
    trades speed for memory only; a 1920x1080 frame then renders in ~ 2M / chunk pieces.
    """
    per_pixel = BYTES_PER_PIXEL_CANDIDATE * max(1, K)
    fit = int(budget_mb * 2**20 // per_pixel)
    return max(256, min(preset_chunk, fit, H * W))


def render_frames(model, points, w2c: Tensor, K: Tensor, size: tuple[int, int], knn_k: int | None = None,
                  chunk: int | None = None, timings: dict | None = None) -> Iterator[Tensor]:
    """Render each camera ``w2c (F, 4, 4)``, ``K (F, 3, 3)`` from one PointSet.

    Yields frames ``(3, H, W)`` float in [0, 1] on the CPU, one at a time (memory stays flat).
    ``timings`` receives the model's per-stage seconds.
    """
    from pipelines.render.context_render import clamp_k

    H, W = size
    dev = points.device
    knn_k = clamp_k(knn_k, points.num_points)
    for f in range(w2c.shape[0]):
        cams = Cameras(K[f].to(dev, torch.float32).view(1, 1, 3, 3), w2c[f].to(dev, torch.float32).view(1, 1, 4, 4),
                       H, W)
        with torch.inference_mode():
            out = model.render(points, cams, K=knn_k, chunk=chunk, timings=timings)
        yield out.image[0, 0].clamp(0.0, 1.0).cpu()


# ---------------------------------------------------------------------------------------- the job

def _scene_source_matches(scene_dir: Path, source: Path) -> bool:
    try:
        scene = Scene.load(scene_dir, check_images=False)
    except PointWeaveError:
        return False
    recorded = scene.provenance.get("source")
    if recorded is None:
        return False
    try:
        return Path(recorded).resolve() == source.resolve() or Path(recorded).resolve().parent == source.resolve()
    except OSError:
        return False


def resolve_scene(source: str | os.PathLike, scene_dir: Path, reingest: bool, progress: bool,
                  options: dict[str, Any] | None = None) -> tuple[Scene, float, str]:
    """A Scene for ``source``: loaded if it is one, else ingested into ``scene_dir`` (or reused).

    Returns the Scene, the ingest seconds and what was done (``scene``/``reused``/``ingested``).
    """
    source = Path(source)
    if not source.exists():
        raise FlythroughError(f"{source}: no such file or folder; pass a photo folder, a video or a Scene folder")
    if source.is_dir() and (source / SCENE_FILE).is_file():
        return Scene.load(source), 0.0, "scene"
    if (scene_dir / SCENE_FILE).is_file() and not reingest:
        if _scene_source_matches(scene_dir, source):
            return Scene.load(scene_dir), 0.0, "reused"
        raise FlythroughError(f"{scene_dir}: already holds a Scene of another input; pass --scene-dir elsewhere "
                              "or --reingest to replace it")
    if scene_dir.exists() and not reingest and (not scene_dir.is_dir() or any(scene_dir.iterdir())):
        raise FlythroughError(f"{scene_dir}: exists and is not a Scene; pass --scene-dir elsewhere or --reingest "
                              "to replace it")
    from ingest import ingest_any
    from ingest.photos import SfMConfig

    opts = dict(options or {})
    sfm = SfMConfig(progress=progress, **opts.pop("sfm", {}))
    t0 = time.perf_counter()
    scene, _report = ingest_any(source, scene_dir, sfm=sfm, overwrite=True, **opts)
    return scene, time.perf_counter() - t0, "ingested"


def _say(enabled: bool, message: str) -> None:
    if enabled:
        print(message, file=sys.stderr)


def _print_summary(summary: dict, stream=sys.stderr) -> None:
    frames = summary["frames"]
    per_frame = {"render": "ms/frame", "video": "ms/frame"}
    print(f"{'stage':<12} {'seconds':>9}", file=stream)
    for name, sec in summary["stages_s"].items():
        note = f"{1000 * sec / frames:.1f} {per_frame[name]}" if name in per_frame else ""
        print(f"{name:<12} {sec:>9.2f}  {note}", file=stream)
    print(f"{'total':<12} {summary['total_s']:>9.2f}  {frames / summary['total_s']:.2f} frames/s overall",
          file=stream)
    if summary.get("estimate"):
        spent = summary["stages_s"]["render"] + summary["stages_s"]["encode"]
        print(f"estimated {summary['estimate']['estimate_s']:.0f} s for encode + render beforehand, took {spent:.0f} s",
              file=stream)
    ctx = summary.get("context")
    if ctx:
        print(f"context: {ctx['mode']}, {ctx['views_per_set']} views per set, {ctx['sets_encoded']} sets encoded, "
              f"{ctx['cache_hits']} cache hits, {ctx['blended_frames']} cross-faded frames", file=stream)
    support = summary.get("support")
    if support:
        print(f"support: p95 {support['p95_distance_spacings']:.2f} capture spacings from the nearest photo, "
              f"{support['p95_angle_deg']:.1f} deg from its view", file=stream)


def resolve_device(name: str) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` or ``mps``, refused with a clear message when absent."""
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise FlythroughError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FlythroughError(f"device {name!r} asked for but CUDA is not available here; use --device cpu")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise FlythroughError(f"device {name!r} asked for but MPS is not available here; use --device cpu")
    return str(dev)


def encode_size_for(cfg: FlythroughConfig, first_hw: tuple[int, int]) -> tuple[int, int]:
    """The context views' working size (see :class:`FlythroughConfig`)."""
    if cfg.encode_size is not None:
        size = cfg.encode_size
    elif cfg.size is not None:
        size = working_size(cfg.size, long_side=min(ENCODE_LONG_SIDE, max(cfg.size)))
    else:  # never upsample small inputs: it costs encode time and adds nothing
        size = working_size(first_hw, long_side=min(ENCODE_LONG_SIDE, max(first_hw)))
    if size[0] % SIZE_MULTIPLE or size[1] % SIZE_MULTIPLE:
        size = working_size(size, long_side=max(size))
    return size


@dataclass
class Encoded:
    """What the front half of a fly-through produced: the Scene, the model and the path frame.

    ``context`` are the views that define the path frame (``similarity``: world → that frame),
    chosen to cover the Scene; ``points`` is their PointSet when it was encoded (fixed context, a PLY
    export), else None (per-frame context encodes sets as the frames need them).
    """

    scene: Scene
    points: Any  # pointweave.model.PointSet, batch 1, or None
    similarity: Similarity
    context: list[int]
    encode_size: tuple[int, int]
    model: Any
    info: Any  # pointweave.pretrained.ModelInfo
    near: float
    far: float
    how: str


def _frame_rate(cfg: FlythroughConfig, kind: str, frames: int) -> float:
    """``--fps`` when given, else a camera path file's own rate (its frames are its cameras), else
    :data:`DEFAULT_FPS`."""
    if cfg.fps is not None:
        return float(cfg.fps)
    if kind.startswith("file:"):
        return float(trajectory_fps(cfg.trajectory, frames, DEFAULT_FPS))
    return DEFAULT_FPS


def check_options(cfg: FlythroughConfig) -> None:
    """One-line errors for options that cannot work, before any slow stage."""
    if cfg.context is not None and not 2 <= cfg.context <= 8:
        raise FlythroughError(f"--context must be 2-8, got {cfg.context}")
    if cfg.output_format not in OUTPUT_FORMATS:
        raise FlythroughError(f"--output-format must be one of {', '.join(OUTPUT_FORMATS)}, got {cfg.output_format!r}")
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


def prepare_input(source: str | os.PathLike, cfg: FlythroughConfig, scene_dir: Path,
                  stages: dict[str, float]) -> tuple[Scene, Any, Any, str]:
    """Ingest if needed, load (and optionally adapt) the model: ``(scene, model, info, how)``."""
    from pointweave.pretrained import load_model

    device = resolve_device(cfg.device)
    check_options(cfg)
    scene, stages["ingest"], how = resolve_scene(source, scene_dir, cfg.reingest, cfg.progress, cfg.ingest_options)
    if len(scene) < 2:
        raise FlythroughError(f"{scene.path}: has {len(scene)} view; PointWeave needs at least 2")
    _say(cfg.progress, f"scene {scene.root}: {len(scene)} views ({how}"
         + (f" in {stages['ingest']:.1f} s)" if how == "ingested" else ")"))
    t0 = time.perf_counter()
    model, info = load_model(cfg.preset, cfg.checkpoint, device=device, allow_untrained=cfg.untrained,
                             seed=cfg.seed, point_budget=cfg.point_budget, k_min=cfg.k_min)
    stages["load_model"] = time.perf_counter() - t0
    if cfg.adapt_seconds > 0:
        # the accuracy end of the dial: fine-tune on this scene's own photos first
        from pipelines.training.adapt import AdaptConfig, adapt

        t0 = time.perf_counter()
        adapt(model, scene, AdaptConfig(seconds=cfg.adapt_seconds, seed=cfg.seed), device=device,
              progress=cfg.progress)
        stages["adapt"] = time.perf_counter() - t0
    return scene, model, info, how


def encode_input(source: str | os.PathLike, cfg: FlythroughConfig, scene_dir: Path,
                 stages: dict[str, float], encode: bool = True) -> Encoded:
    """Ingest if needed, load the model, choose the covering context set and its normalization
    (the path frame) and, with ``encode``, encode it (``export-ply``, ``--fixed-context``, ``--ply``)."""
    from ingest.select import select_context
    from pointweave.normalize import normalize_poses
    from pointweave.views import prepare_views

    scene, model, info, how = prepare_input(source, cfg, scene_dir, stages)
    t0 = time.perf_counter()
    V = cfg.context or default_context_count(scene)
    if V > len(scene):
        raise FlythroughError(f"{scene.path}: --context {V} but the Scene has only {len(scene)} views")
    context = select_context(scene, V)
    first = scene.views[context[0]]
    enc_size = encode_size_for(cfg, (first.height, first.width))
    points = None
    if encode:
        with torch.inference_mode():
            ctx, _, sim = prepare_views(scene, context, size=enc_size)
            points = model.encode(ctx.to(resolve_device(cfg.device)))
        near, far = float(ctx.near.min()), float(ctx.far.max())
        stages["encode"] += time.perf_counter() - t0
        _say(cfg.progress, f"encoded {V} context views ({', '.join(scene.views[i].name for i in context)}) at "
             f"{enc_size[1]}x{enc_size[0]} into {points.num_points} points in {stages['encode']:.1f} s "
             f"({'trained' if info.trained else 'UNTRAINED'} {info.preset} model)")
    else:
        w2c = torch.from_numpy(np.stack([scene.views[i].w2c for i in context]))
        _, _, sim = normalize_poses(w2c, None, [scene.views[i].name for i in context])
        nears = [v.near for v in scene.views if v.near is not None]
        fars = [v.far for v in scene.views if v.far is not None]
        near = min(nears) / sim.scale if nears else None
        far = max(fars) / sim.scale if fars else None
    return Encoded(scene, points, sim, context, enc_size, model, info, near, far, how)


def save_points(enc: Encoded, path: str | os.PathLike, frame: str = "world", seed: int = 0,
                overwrite: bool = False):
    """Export ``enc.points`` with :func:`pointweave.ply.save_ply`, recording how to render them again."""
    from pointweave.ply import save_ply

    scene = enc.scene
    return save_ply(enc.points, path, enc.similarity, preset=enc.info.preset, frame=frame,
                    source_images=[str(scene.image_path(i).resolve()) for i in enc.context],
                    context_indices=enc.context,
                    extra={"scene": str(Path(scene.root).resolve()), "model": enc.info.to_dict(), "seed": int(seed),
                           "encode_size": list(enc.encode_size)}, overwrite=overwrite)


def render_settings(model, device_type: str, out_size: tuple[int, int], cfg: FlythroughConfig) -> tuple[int, int]:
    """``(K, chunk)`` of a fly-through's renders."""
    knn_k = cfg.K or model.cfg.knn_k
    preset_chunk = model.cfg.render_chunk
    if device_type == "cuda":  # the GPU preset chunk, where the model has one
        preset_chunk = getattr(model.cfg, "render_chunk_gpu", preset_chunk)
    return knn_k, cfg.chunk or choose_chunk(*out_size, knn_k, cfg.memory_budget_mb, preset_chunk)


def render_outputs(model, points, similarity: Similarity, w2c: Tensor, K: Tensor, out_size: tuple[int, int],
                   video: Path, cfg: FlythroughConfig, stages: dict[str, float]) -> dict[str, Any]:
    """Render every camera from one PointSet into ``video``, then its contact sheet and cameras JSON
    (``pointweave render``: points without their photos)."""
    from pipelines.render.trajectories import save_cameras_json
    from pipelines.render.video import save_contact_sheet

    paths = output_paths(video, cfg.output_format)
    knn_k, chunk = render_settings(model, points.device.type, out_size, cfg)
    model_timings: dict[str, float] = {}
    frames = render_frames(model, points, w2c, K, out_size, knn_k=knn_k, chunk=chunk, timings=model_timings)
    sink = open_sink(paths["video"], cfg.output_format, cfg.fps, cfg.crf, cfg.overwrite)
    kept, _ = stream_frames(_counted(frames, cfg.on_frame, w2c.shape[0]), w2c.shape[0], sink, cfg.contact_frames,
                            cfg.progress, stages)
    save_contact_sheet(paths["contact"], kept, cols=min(4, len(kept)), overwrite=True)
    save_cameras_json(paths["cameras"], w2c, K, out_size, similarity=similarity)
    return {"K": knn_k, "chunk": chunk, "model_render_stages_s": model_timings}


def nearest_photo_sheet(path: Path, scene: Scene, kept: list[np.ndarray], indices: list[int],
                        nearest: np.ndarray, size: tuple[int, int]) -> Path:
    """Contact sheet of frames, each above the capture photo nearest to its camera (same size), so
    a reader sees at once whether the video looks like its photos."""
    from pipelines.render.video import save_contact_sheet
    from pointweave.views import fit_image

    cells = []
    for frame, f in zip(kept, indices, strict=True):
        view = scene.views[int(nearest[f])]
        photo, _ = fit_image(scene.load_image(int(nearest[f])), view.K, *size)
        photo8 = (np.clip(photo, 0, 1) * 255 + 0.5).astype(np.uint8)
        gap = np.full((2, size[1], 3), 255, np.uint8)
        cells.append(np.concatenate([frame[: size[0], : size[1]], gap, photo8], axis=0))
    return save_contact_sheet(path, cells, cols=min(4, len(cells)), overwrite=True)


def finish_summary(summary: dict, stages: dict[str, float], t_start: float, timings_path: Path,
                   progress: bool) -> dict:
    """Add totals and per-frame figures, write the summary JSON atomically, print the table."""
    total = time.perf_counter() - t_start
    stages["other"] = max(0.0, total - sum(v for k, v in stages.items() if k != "other"))
    num = summary["frames"]
    summary.update({"stages_s": stages, "total_s": total, "render_ms_per_frame": 1000.0 * stages["render"] / num,
                    "video_ms_per_frame": 1000.0 * stages["video"] / num,
                    "encode_and_render_ms_per_frame": 1000.0 * (stages["render"] + stages["encode"]) / num})
    with atomic_file(timings_path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    if progress:
        _print_summary(summary)
    return summary


def new_stages() -> dict[str, float]:
    return {"ingest": 0.0, "load_model": 0.0, "encode": 0.0, "trajectory": 0.0, "render": 0.0, "video": 0.0}


def _check_request(output: str | os.PathLike, cfg: FlythroughConfig, with_ply: bool) -> dict[str, Path]:
    """Outputs and the trajectory option checked before any slow stage; returns the output paths."""
    check_options(cfg)
    paths = output_paths(output, cfg.output_format)
    if cfg.output_format == "mp4" and paths["video"].suffix.lower() != ".mp4":
        raise FlythroughError(f"{paths['video']}: the output must be an .mp4 file (or pass --output-format images "
                              "for a folder of PNG frames)")
    to_check = list(paths.values())
    if with_ply and cfg.ply:
        from pointweave.ply import sidecar_paths

        to_check += [Path(cfg.ply), *sidecar_paths(cfg.ply)]
    check_outputs(to_check, cfg.overwrite)
    if cfg.trajectory not in TRAJECTORY_KINDS and Path(cfg.trajectory).suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {cfg.trajectory!r}: use one of {', '.join(TRAJECTORY_KINDS)} "
                              "or a camera_path.json / cameras.json file")
    if cfg.trajectory not in TRAJECTORY_KINDS:  # fail before the slow stages, not after them
        read_trajectory_file(cfg.trajectory, cfg.size, Similarity.identity())
    return paths


def context_plan(enc: Encoded, w2c: Tensor, key_w2c: Tensor, cfg: FlythroughConfig):
    """The per-frame (or fixed) context plan of the path ``w2c (F, 4, 4)`` (path frame)."""
    if cfg.fixed_context:
        return fixed_plan(enc.context, w2c.shape[0])
    V = cfg.context or min(PER_FRAME_CONTEXT, len(enc.scene))
    if V > len(enc.scene):
        raise FlythroughError(f"{enc.scene.path}: --context {V} but the Scene has only {len(enc.scene)} views")
    scale = enc.similarity.scale
    near = np.array([np.nan if v.near is None else v.near / scale for v in enc.scene.views])
    far = np.array([np.nan if v.far is None else v.far / scale for v in enc.scene.views])
    depth = scene_depth(key_w2c, near, far)
    return plan_context(w2c, key_w2c, V, depth=depth, margin_spacings=cfg.blend)


def _announce_estimate(renderer: ContextRenderer, plan, w2c: Tensor, K: Tensor, out_size: tuple[int, int],
                       cfg: FlythroughConfig) -> tuple[Tensor, dict]:
    """Render the first frame as a probe and print what the whole video will take, before it starts."""
    t0 = time.perf_counter()
    enc0 = renderer.encode_s
    first = next(renderer.frames(w2c[:1], K[:1], out_size, plan_frames=plan.frames[:1]))
    probe_s = time.perf_counter() - t0
    encode_s = renderer.encode_s - enc0
    parts0 = len(plan.frames[0].parts)
    render_part = max(probe_s - encode_s, 1e-6) / parts0
    encodes_done = renderer.cache.encoded
    per_encode = encode_s / max(encodes_done, 1)
    parts = sum(len(f.parts) for f in plan.frames)
    estimate = render_part * parts + per_encode * max(0, plan.distinct_sets - encodes_done)
    info = {"probe_s": probe_s, "render_s_per_set_frame": render_part, "encode_s_per_set": per_encode,
            "estimate_s": estimate}
    _say(cfg.progress, f"{w2c.shape[0]} frames at {out_size[1]}x{out_size[0]} from {plan.distinct_sets} context "
         f"set(s) of {plan.num_views} views ({plan.blended_frames} cross-faded frames): about {estimate:.0f} s "
         f"(probe: {1000 * render_part:.0f} ms per render, {per_encode:.2f} s per encode)")
    return first, info


def frame_step_summary(steps: list[float], plan) -> dict:
    """Largest consecutive-frame change (mean absolute difference, [0, 1]) at the frames where the
    heaviest context set changes versus everywhere else: a switch that pops shows as the larger."""
    switches = set(plan.switches())
    at = [s for i, s in enumerate(steps, start=1) if i in switches]
    rest = [s for i, s in enumerate(steps, start=1) if i not in switches]
    return {"switch_frames": sorted(switches), "max_at_switch": max(at) if at else None,
            "max_elsewhere": max(rest) if rest else None, "mean": float(np.mean(steps)) if steps else None,
            "per_frame": [round(s, 5) for s in steps]}


def run_flythrough(source: str | os.PathLike, output: str | os.PathLike, cfg: FlythroughConfig) -> dict:
    """The whole fly-through (see the module docstring). Returns the summary written to
    ``<video>_timings.json``: stage seconds, sizes, context sets and cache, support, trajectory, model."""
    from pipelines.render.trajectories import save_cameras_json

    t_start = time.perf_counter()
    paths = _check_request(output, cfg, with_ply=True)
    stages = new_stages()
    video = paths["video"]
    scene_dir = Path(cfg.scene_dir) if cfg.scene_dir else video.with_name(video.stem + "_scene")
    enc = encode_input(source, cfg, scene_dir, stages, encode=cfg.fixed_context or bool(cfg.ply))

    t0 = time.perf_counter()
    out_size = cfg.size or enc.encode_size
    key_w2c, key_K = scene_cameras(enc.scene, enc.similarity, out_size)
    w2c, K, out_size, kind = trajectory_cameras(cfg.trajectory, key_w2c, key_K, cfg.frames, out_size,
                                                enc.similarity, near=enc.near, far=enc.far, file_size=cfg.size)
    cfg = replace(cfg, fps=_frame_rate(cfg, kind, w2c.shape[0]))
    capture = capture_geometry(key_w2c)
    support = frame_support(w2c, capture)
    if kind.startswith("file:") and not support.supported:
        warnings.warn(f"{cfg.trajectory}: the path leaves the photos' support (p95 "
                      f"{support.p95_distance_spacings:.1f} capture spacings from the nearest photo, "
                      f"{support.p95_angle_deg:.0f} deg from its view; bounds 1.5 and 30): expect frames no photo saw; "
                      f"see {paths['support'].name}", stacklevel=2)
    plan = context_plan(enc, w2c, key_w2c, cfg)
    stages["trajectory"] = time.perf_counter() - t0

    device = resolve_device(cfg.device)
    knn_k, chunk = render_settings(enc.model, torch.device(device).type, out_size, cfg)
    cache = PointSetCache(cfg.memory_budget_mb * 2**20)
    preset = {frozenset(enc.context): (enc.points, enc.similarity)} if enc.points is not None else None
    renderer = ContextRenderer(enc.model, enc.scene, plan, enc.similarity, enc.encode_size, cache, knn_k=knn_k,
                               chunk=chunk, device=device, preset_points=preset)
    t0 = time.perf_counter()
    first, estimate = _announce_estimate(renderer, plan, w2c, K, out_size, cfg)
    probe_s = time.perf_counter() - t0

    steps: list[float] = []  # mean |frame - previous frame|: popping shows as a peak at a switch

    def frames():
        previous = first
        yield first
        for frame in renderer.frames(w2c[1:], K[1:], out_size, plan_frames=plan.frames[1:]):
            steps.append(float((frame - previous).abs().mean()))
            previous = frame
            yield frame

    sink = open_sink(video, cfg.output_format, cfg.fps, cfg.crf, cfg.overwrite)
    kept, kept_idx = stream_frames(_counted(frames(), cfg.on_frame, w2c.shape[0]), w2c.shape[0], sink,
                                   cfg.contact_frames, cfg.progress, stages)
    # the encodes happen inside the frame loop (on first use of a set): book them as encode time
    stages["render"] = max(0.0, stages["render"] + probe_s - renderer.encode_s)
    stages["encode"] += renderer.encode_s
    nearest_photo_sheet(paths["contact"], enc.scene, kept, kept_idx, support.nearest, out_size)
    save_support_png(paths["support"], capture, w2c, support)
    per_camera = [{"support": row, "context": [{"views": [enc.scene.views[i].name for i in plan.orders[key]],
                                                "weight": round(float(weight), 4)} for key, weight in f.parts]}
                  for row, f in zip(support.per_frame([v.name for v in enc.scene.views]), plan.frames, strict=True)]
    save_cameras_json(paths["cameras"], w2c, K, out_size, similarity=enc.similarity, per_camera=per_camera,
                      meta={"support": support.summary(), "trajectory": kind})
    if cfg.ply:
        t0 = time.perf_counter()
        save_points(enc, cfg.ply, seed=cfg.seed, overwrite=True)
        stages["export_ply"] = time.perf_counter() - t0
    scene = enc.scene
    summary = {
        "input": str(source), "scene": str(Path(scene.root)), "scene_source": enc.how, "views_in_scene": len(scene),
        "context": {"mode": "fixed" if cfg.fixed_context else "per-frame", "views_per_set": plan.num_views,
                    "distinct_sets": plan.distinct_sets, "blended_frames": plan.blended_frames,
                    "switches": len(plan.switches()), **cache.stats()},
        "context_views": enc.context, "context_names": [scene.views[i].name for i in enc.context],
        "encode_size": list(enc.encode_size), "video_size": list(out_size), "frames": int(w2c.shape[0]),
        "fps": cfg.fps, "trajectory": kind, "support": support.summary(), "estimate": estimate,
        "frame_steps": frame_step_summary(steps, plan),
        "points": int(enc.points.num_points) if enc.points is not None else None, "model": enc.info.to_dict(),
        "device": cfg.device, "K": knn_k, "chunk": chunk, "model_render_stages_s": renderer.model_timings,
        "outputs": {k: str(v) for k, v in paths.items()} | ({"ply": str(cfg.ply)} if cfg.ply else {}),
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("ingest_options", "on_frame")},
    }
    return finish_summary(summary, stages, t_start, paths["timings"], cfg.progress)


def model_for_points(info, cfg: FlythroughConfig):
    """The model that produced a saved point set: ``--checkpoint``, else the checkpoint its
    sidecar names, else (with ``--untrained``) the same seeded random weights."""
    from pointweave.ply import PlyError
    from pointweave.pretrained import load_model

    recorded = info.extra.get("model", {}) if isinstance(info.extra.get("model"), dict) else {}
    checkpoint = cfg.checkpoint
    if checkpoint is None and recorded.get("checkpoint") and Path(recorded["checkpoint"]).is_file():
        checkpoint = recorded["checkpoint"]
    preset = cfg.preset or info.preset
    if preset != info.preset:
        raise PlyError(f"the points were encoded with preset {info.preset!r}, not {preset!r}; drop --preset or "
                       "export them again")
    untrained = checkpoint is None and (cfg.untrained or recorded.get("trained") is False)
    if checkpoint is None and not cfg.untrained:
        raise FlythroughError("the points were encoded with untrained weights; pass --untrained to render them "
                              "with the same seeded random weights, or --checkpoint PATH"
                              if recorded.get("trained") is False else
                              "no checkpoint given and the one the sidecar names is not here; pass --checkpoint")
    seed = int(info.extra.get("seed", cfg.seed))
    model, model_info = load_model(preset, checkpoint, device=resolve_device(cfg.device), allow_untrained=untrained,
                                   seed=seed, k_min=cfg.k_min)
    if (model.cfg.point_dim, model.cfg.rank) != (info.point_dim, info.rank):
        raise PlyError(f"the points have C={info.point_dim}, R={info.rank} but the model has C={model.cfg.point_dim}, "
                       f"R={model.cfg.rank}; use the checkpoint they were exported with")
    return model, model_info


def run_render(points_path: str | os.PathLike, output: str | os.PathLike, cfg: FlythroughConfig,
               scene_path: str | os.PathLike | None = None) -> dict:
    """`pointweave render --points points.ply`: the fly-through's back half from a saved point set.

    Trajectory keys are the Scene's cameras (``scene_path``, else the one the sidecar names when it
    is still there, exactly as the fly-through used), else the context cameras stored with the points.
    """
    from pointweave.ply import load_ply

    t_start = time.perf_counter()
    paths = _check_request(output, cfg, with_ply=False)
    video = paths["video"]
    stages = new_stages()
    t0 = time.perf_counter()
    device = resolve_device(cfg.device)
    points, info = load_ply(points_path, device=device)
    model, model_info = model_for_points(info, cfg)
    stages["load_model"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    enc_h, enc_w = points.cameras.height, points.cameras.width
    out_size = cfg.size or (enc_h, enc_w)
    scene_path = scene_path or info.extra.get("scene")
    keys_from = "context"
    if scene_path and (Path(scene_path) / SCENE_FILE).is_file():
        scene = Scene.load(scene_path, check_images=False)
        key_w2c, key_K = scene_cameras(scene, info.similarity, out_size)
        keys_from = str(scene_path)
    else:
        key_w2c = points.cameras.w2c[0].double().cpu()
        key_K = torch.from_numpy(np.stack([fit_intrinsics(k.double().numpy(), enc_h, enc_w, *out_size)
                                           for k in points.cameras.K[0].cpu()]))
    w2c, K, out_size, kind = trajectory_cameras(cfg.trajectory, key_w2c, key_K, cfg.frames, out_size,
                                                info.similarity, near=float(points.near.min()),
                                                far=float(points.far.max()), file_size=cfg.size)
    cfg = replace(cfg, fps=_frame_rate(cfg, kind, w2c.shape[0]))
    stages["trajectory"] = time.perf_counter() - t0
    render_info = render_outputs(model, points, info.similarity, w2c, K, out_size, video, cfg, stages)
    summary = {
        "points_file": str(points_path), "keys": keys_from, "video_size": list(out_size), "frames": int(w2c.shape[0]),
        "fps": cfg.fps, "trajectory": kind, "points": int(points.num_points), "model": model_info.to_dict(),
        "device": device, **render_info, "outputs": {k: str(v) for k, v in paths.items()},
    }
    return finish_summary(summary, stages, t_start, paths["timings"], cfg.progress)
