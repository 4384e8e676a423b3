"""Fly-through: photos / video / Scene → context views → encode once → trajectory → MP4.

Stages (each timed; the summary is printed and written beside the video):

    ingest      photos or a video → Scene folder (pycolmap), or a dataset through its importer;
                skipped for a Scene folder, reused when ``<video>_scene/`` already holds it
    encode      choose V context views, normalize (LagerNVS), ``PointWeave.encode`` once
    trajectory  auto / interpolate / orbit / spiral through the Scene's cameras, or a file
    render      ``PointWeave.render`` of every frame from the same PointSet (never re-encoded)
    video       H.264 yuv420p MP4 streamed frame by frame (memory flat for any length)

Everything is in the normalized frame; the cameras JSON is written in the input world.
Outputs are written under temporary names and renamed at the end (Ctrl-C leaves nothing).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pointweave.atomic import atomic_file, check_output
from pointweave.cameras import Cameras
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity
from pointweave.scene import SCENE_FILE, Scene
from pointweave.views import fit_intrinsics as views_fit_intrinsics

from .trajectories import (
    CameraPathError,
    classify_layout,
    interpolate,
    load_camera_path,
    load_cameras_json,
    orbit,
    spiral,
)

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
    "write_video",
]

TRAJECTORY_KINDS = ("auto", "interpolate", "orbit", "spiral")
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
        fps: video frame rate.
        size: ``(H, W)`` of the video; default: ``encode_size``.
        encode_size: ``(H, W)`` the context views are encoded at; default: ``size`` scaled to a
            long side of at most 256 (multiples of 8), else the first context view's size capped
            at a long side of 256.
        context: number of context views (2-8); default :func:`default_context_count`.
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
    fps: float = 30.0
    size: tuple[int, int] | None = None
    encode_size: tuple[int, int] | None = None
    context: int | None = None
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
    adapt_seconds: float = 0.0          # > 0: per-scene adaptation (pipelines.adapt) before encoding
    ingest_options: dict[str, Any] = field(default_factory=dict)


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


def output_paths(video: str | os.PathLike) -> dict[str, Path]:
    """The files a fly-through writes beside ``out.mp4``."""
    video = Path(video)
    stem = video.with_suffix("")
    return {"video": video, "contact": stem.with_name(stem.name + "_contact.png"),
            "cameras": stem.with_name(stem.name + "_cameras.json"),
            "timings": stem.with_name(stem.name + "_timings.json")}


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
    elif isinstance(head, dict) and "camera_path" in head:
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
        kind = classify_layout(key_w2c) if spec == "auto" and len(key_w2c) >= 3 else spec
        kind = {"auto": "interpolate", "walk": "interpolate", "object": "orbit", "forward": "spiral"}.get(kind, kind)
        try:
            if kind == "orbit":
                w2c, K = orbit(key_w2c, key_K, frames)
            elif kind == "spiral":
                w2c, K = spiral(key_w2c, key_K, frames, near=near, far=far)
            else:
                keys = _subsample_keys(len(key_w2c), frames)
                w2c, K = interpolate(key_w2c[keys], key_K[keys], frames)
        except ValueError as err:
            raise FlythroughError(f"cannot build a {kind} trajectory from these cameras ({err}); "
                                  "try --trajectory interpolate") from None
        spec = kind if spec == kind else f"{spec}:{kind}"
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
    H, W = size
    dev = points.device
    for f in range(w2c.shape[0]):
        cams = Cameras(K[f].to(dev, torch.float32).view(1, 1, 3, 3), w2c[f].to(dev, torch.float32).view(1, 1, 4, 4),
                       H, W)
        with torch.inference_mode():
            out = model.render(points, cams, K=knn_k, chunk=chunk, timings=timings)
        yield out.image[0, 0].clamp(0.0, 1.0).cpu()


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, file=sys.stderr, dynamic_ncols=True,
                smoothing=0.1)


def write_video(frames: Iterator[Tensor], total: int, video: Path, fps: float, crf: int, overwrite: bool,
                contact_count: int, progress: bool, stage: dict[str, float]) -> list[np.ndarray]:
    """Stream ``frames`` into ``video``; returns the contact-sheet frames (uint8 ``(H, W, 3)``).

    ``stage`` gets ``render`` (time waiting for frames) and ``video`` (time in the encoder).
    """
    from .video import VideoWriter, to_uint8_hwc

    wanted = set(np.unique(np.round(np.linspace(0, total - 1, max(1, min(contact_count, total)))).astype(int)))
    kept: list[np.ndarray] = []
    bar = _progress(total, "render", progress)
    try:
        with VideoWriter(video, fps=fps, crf=crf, overwrite=overwrite) as writer:
            it = iter(frames)
            for i in range(total):
                t0 = time.perf_counter()
                frame = next(it)
                t1 = time.perf_counter()
                image = to_uint8_hwc(frame)
                writer.write(image)
                t2 = time.perf_counter()
                stage["render"] = stage.get("render", 0.0) + t1 - t0
                stage["video"] = stage.get("video", 0.0) + t2 - t1
                if i in wanted:
                    kept.append(image)
                bar.update(1)
            t0 = time.perf_counter()
        stage["video"] = stage.get("video", 0.0) + time.perf_counter() - t0  # ffmpeg's flush
    finally:
        bar.close()
    return kept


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
    """What the front half of a fly-through produced: one PointSet and how it was made."""

    scene: Scene
    points: Any  # pointweave.model.PointSet, batch 1
    similarity: Similarity
    context: list[int]
    encode_size: tuple[int, int]
    model: Any
    info: Any  # pointweave.pretrained.ModelInfo
    near: float
    far: float
    how: str


def encode_input(source: str | os.PathLike, cfg: FlythroughConfig, scene_dir: Path,
                 stages: dict[str, float]) -> Encoded:
    """Ingest if needed, load the model, choose and normalize context views, encode once."""
    from ingest.select import select_context
    from pointweave.pretrained import load_model
    from pointweave.views import prepare_views

    device = resolve_device(cfg.device)
    if cfg.context is not None and not 2 <= cfg.context <= 8:
        raise FlythroughError(f"--context must be 2-8, got {cfg.context}")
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
        from pipelines.adapt import AdaptConfig, adapt

        t0 = time.perf_counter()
        adapt(model, scene, AdaptConfig(seconds=cfg.adapt_seconds, seed=cfg.seed), device=device,
              progress=cfg.progress)
        stages["adapt"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    V = cfg.context or default_context_count(scene)
    if V > len(scene):
        raise FlythroughError(f"{scene.path}: --context {V} but the Scene has only {len(scene)} views")
    context = select_context(scene, V)
    first = scene.views[context[0]]
    enc_size = encode_size_for(cfg, (first.height, first.width))
    with torch.inference_mode():
        ctx, _, sim = prepare_views(scene, context, size=enc_size)
        points = model.encode(ctx.to(device))
    stages["encode"] = time.perf_counter() - t0
    _say(cfg.progress, f"encoded {V} context views ({', '.join(scene.views[i].name for i in context)}) at "
         f"{enc_size[1]}x{enc_size[0]} into {points.num_points} points in {stages['encode']:.1f} s "
         f"({'trained' if info.trained else 'UNTRAINED'} {info.preset} model)")
    return Encoded(scene, points, sim, context, enc_size, model, info, float(ctx.near.min()),
                   float(ctx.far.max()), how)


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


def render_outputs(model, points, similarity: Similarity, w2c: Tensor, K: Tensor, out_size: tuple[int, int],
                   video: Path, cfg: FlythroughConfig, stages: dict[str, float]) -> dict[str, Any]:
    """Render every camera from ``points`` into ``video``, then its contact sheet and cameras JSON."""
    from .trajectories import save_cameras_json
    from .video import save_contact_sheet

    paths = output_paths(video)
    H, W = out_size
    knn_k = cfg.K or model.cfg.knn_k
    preset_chunk = model.cfg.render_chunk
    if points.device.type == "cuda":  # the GPU preset chunk, where the model has one
        preset_chunk = getattr(model.cfg, "render_chunk_gpu", preset_chunk)
    chunk = cfg.chunk or choose_chunk(H, W, knn_k, cfg.memory_budget_mb, preset_chunk)
    model_timings: dict[str, float] = {}
    frames = render_frames(model, points, w2c, K, out_size, knn_k=knn_k, chunk=chunk, timings=model_timings)
    kept = write_video(frames, w2c.shape[0], video, cfg.fps, cfg.crf, cfg.overwrite, cfg.contact_frames,
                       cfg.progress, stages)
    save_contact_sheet(paths["contact"], kept, cols=min(4, len(kept)), overwrite=True)
    save_cameras_json(paths["cameras"], w2c, K, out_size, similarity=similarity)
    return {"K": knn_k, "chunk": chunk, "model_render_stages_s": model_timings}


def finish_summary(summary: dict, stages: dict[str, float], t_start: float, timings_path: Path,
                   progress: bool) -> dict:
    """Add totals and per-frame figures, write the summary JSON atomically, print the table."""
    total = time.perf_counter() - t_start
    stages["other"] = max(0.0, total - sum(v for k, v in stages.items() if k != "other"))
    num = summary["frames"]
    summary.update({"stages_s": stages, "total_s": total, "render_ms_per_frame": 1000.0 * stages["render"] / num,
                    "video_ms_per_frame": 1000.0 * stages["video"] / num})
    with atomic_file(timings_path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    if progress:
        _print_summary(summary)
    return summary


def new_stages() -> dict[str, float]:
    return {"ingest": 0.0, "load_model": 0.0, "encode": 0.0, "trajectory": 0.0, "render": 0.0, "video": 0.0}


def run_flythrough(source: str | os.PathLike, output: str | os.PathLike, cfg: FlythroughConfig) -> dict:
    """The whole fly-through (see the module docstring). Returns the summary written to
    ``<video>_timings.json``: stage seconds, sizes, context views, trajectory, model."""
    t_start = time.perf_counter()
    paths = output_paths(output)
    video = paths["video"]
    if video.suffix.lower() != ".mp4":
        raise FlythroughError(f"{video}: the output must be an .mp4 file")
    to_check = list(paths.values())
    if cfg.ply:
        from pointweave.ply import sidecar_paths

        to_check += [Path(cfg.ply), *sidecar_paths(cfg.ply)]
    check_outputs(to_check, cfg.overwrite)
    if cfg.trajectory not in TRAJECTORY_KINDS and Path(cfg.trajectory).suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {cfg.trajectory!r}: use one of {', '.join(TRAJECTORY_KINDS)} "
                              "or a camera_path.json / cameras.json file")
    if cfg.trajectory not in TRAJECTORY_KINDS:  # fail before the slow stages, not after them
        read_trajectory_file(cfg.trajectory, cfg.size, Similarity.identity())
    stages = new_stages()
    scene_dir = Path(cfg.scene_dir) if cfg.scene_dir else video.with_name(video.stem + "_scene")
    enc = encode_input(source, cfg, scene_dir, stages)

    t0 = time.perf_counter()
    out_size = cfg.size or enc.encode_size
    key_w2c, key_K = scene_cameras(enc.scene, enc.similarity, out_size)
    w2c, K, out_size, kind = trajectory_cameras(cfg.trajectory, key_w2c, key_K, cfg.frames, out_size,
                                                enc.similarity, near=enc.near, far=enc.far, file_size=cfg.size)
    stages["trajectory"] = time.perf_counter() - t0

    render_info = render_outputs(enc.model, enc.points, enc.similarity, w2c, K, out_size, video, cfg, stages)
    if cfg.ply:
        t0 = time.perf_counter()
        save_points(enc, cfg.ply, seed=cfg.seed, overwrite=True)
        stages["export_ply"] = time.perf_counter() - t0
    scene = enc.scene
    summary = {
        "input": str(source), "scene": str(Path(scene.root)), "scene_source": enc.how, "views_in_scene": len(scene),
        "context_views": enc.context, "context_names": [scene.views[i].name for i in enc.context],
        "encode_size": list(enc.encode_size), "video_size": list(out_size), "frames": int(w2c.shape[0]),
        "fps": cfg.fps, "trajectory": kind, "points": int(enc.points.num_points), "model": enc.info.to_dict(),
        "device": cfg.device, **render_info,
        "outputs": {k: str(v) for k, v in paths.items()} | ({"ply": str(cfg.ply)} if cfg.ply else {}),
        "config": {k: v for k, v in asdict(cfg).items() if k != "ingest_options"},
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
    paths = output_paths(output)
    video = paths["video"]
    if video.suffix.lower() != ".mp4":
        raise FlythroughError(f"{video}: the output must be an .mp4 file")
    check_outputs(list(paths.values()), cfg.overwrite)
    if cfg.trajectory not in TRAJECTORY_KINDS and Path(cfg.trajectory).suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {cfg.trajectory!r}: use one of {', '.join(TRAJECTORY_KINDS)} "
                              "or a camera_path.json / cameras.json file")
    if cfg.trajectory not in TRAJECTORY_KINDS:
        read_trajectory_file(cfg.trajectory, cfg.size, Similarity.identity())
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
    stages["trajectory"] = time.perf_counter() - t0
    render_info = render_outputs(model, points, info.similarity, w2c, K, out_size, video, cfg, stages)
    summary = {
        "points_file": str(points_path), "keys": keys_from, "video_size": list(out_size), "frames": int(w2c.shape[0]),
        "fps": cfg.fps, "trajectory": kind, "points": int(points.num_points), "model": model_info.to_dict(),
        "device": device, **render_info, "outputs": {k: str(v) for k, v in paths.items()},
    }
    return finish_summary(summary, stages, t_start, paths["timings"], cfg.progress)
