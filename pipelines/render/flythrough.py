"""Fly-through: photos / video / Scene → trajectory → per-frame context → render → MP4 or PNG frames.

The job is a composition of the render room's parts, one job each:

    inputs          :mod:`pipelines.render.inputs`: photos or a video → Scene folder (pycolmap), or a
                    dataset through its importer; skipped for a Scene folder, reused when
                    ``<video>_scene/`` already holds it; the model loaded; the covering context set
    trajectory      :mod:`pipelines.render.path_cameras`: auto (:mod:`pipelines.render.auto_path`, a path
                    that stays where the photos are) / interpolate / orbit / spiral through the Scene's
                    cameras, or a file; its support (:mod:`pipelines.render.support`) is written as
                    ``_support.png`` and into ``_cameras.json``
    context         :mod:`pipelines.render.frame_context`: per frame, the V views that serve that camera
                    (:mod:`pipelines.render.context_choice`), each distinct set encoded once into an LRU
                    cache; ``--fixed-context`` encodes one set for the whole video (the fastest)
    render          :mod:`pipelines.render.frame_loop`: ``PointWeave.render`` of every frame from its
                    set(s), cross-faded round a switch (:mod:`pipelines.render.context_render`); with ``--ray``
                    contiguous runs of frames on Ray workers (:mod:`pipelines.render.ray_render`)
    video           :mod:`pipelines.render.frame_sinks`, :mod:`pipelines.render.video`: H.264 yuv420p MP4
                    streamed frame by frame (memory flat for any length), or one PNG per frame
    report          :mod:`pipelines.render.report`: the stage table and ``_timings.json``

Options and their checks are :mod:`pipelines.render.config`, the output files
:mod:`pipelines.render.outputs`. Everything is in the normalized frame; the cameras JSON is written
in the input world. Outputs are written under temporary names and renamed at the end (Ctrl-C leaves
nothing).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pipelines.render.camera_files import save_cameras_json
from pipelines.render.config import FlythroughConfig
from pipelines.render.context_choice import ContextPlan, PointSetCache
from pipelines.render.context_render import ContextRenderer
from pipelines.render.frame_context import context_plan
from pipelines.render.frame_loop import counted, probe_estimate, render_frames, render_settings, stepped_frames
from pipelines.render.frame_sinks import open_sink, stream_frames
from pipelines.render.inputs import (
    Encoded,
    default_video_size,
    encode_input,
    model_for_points,
    resolve_device,
    save_points,
)
from pipelines.render.outputs import check_request, output_paths
from pipelines.render.path_cameras import PathCameras, frame_rate, scene_cameras, trajectory_cameras
from pipelines.render.report import finish_summary, frame_step_summary, new_stages
from pipelines.render.support import CaptureGeometry, FrameSupport, capture_geometry, frame_support, save_support_png
from pipelines.render.video import nearest_photo_sheet, save_contact_sheet
from pointweave.model.detail import detail_setting
from pointweave.normalize import Similarity
from pointweave.options import RenderOptions
from pointweave.scene import SCENE_FILE, Scene
from pointweave.views import fit_intrinsics

__all__ = ["run_flythrough", "run_render"]


@dataclass
class Route:
    """Where the fly-through goes and what serves each frame: the path, the capture it flies
    through, the path's support by the photos, and the per-frame context plan."""

    path: PathCameras
    capture: CaptureGeometry
    support: FrameSupport
    plan: ContextPlan


@dataclass
class FrameRun:
    """What the rendering loop left: the contact-sheet frames and their indices, the renderer (its
    cache and timings), the first-frame estimate, each frame's change from the previous one."""

    kept: list[np.ndarray]
    kept_indices: list[int]
    renderer: ContextRenderer
    estimate: dict
    steps: list[float]


def plan_route(enc: Encoded, cfg: FlythroughConfig, support_png: Path) -> Route:
    """The path through the Scene's cameras (warning when a file's path leaves the photos' support)
    and its context plan."""
    first = enc.scene.views[enc.context[0]]
    out_size = cfg.size or default_video_size(cfg, (first.height, first.width), enc.encode_size)
    key_w2c, key_K = scene_cameras(enc.scene, enc.similarity, out_size)
    path = PathCameras(*trajectory_cameras(cfg.trajectory, key_w2c, key_K, cfg.frames, out_size, enc.similarity,
                                           near=enc.near, far=enc.far, file_size=cfg.size))
    capture = capture_geometry(key_w2c)
    support = frame_support(path.w2c, capture)
    if path.kind.startswith("file:") and not support.supported:
        warnings.warn(f"{cfg.trajectory}: the path leaves the photos' support (p95 "
                      f"{support.p95_distance_spacings:.1f} capture spacings from the nearest photo, "
                      f"{support.p95_angle_deg:.0f} deg from its view; bounds 1.5 and 30): expect frames no photo saw; "
                      f"see {support_png.name}", stacklevel=3)
    return Route(path, capture, support, context_plan(enc, path.w2c, key_w2c, cfg))


def render_video(enc: Encoded, route: Route, cfg: FlythroughConfig, video: Path, stages: dict[str, float],
                 on_frame: Callable[[int, int], None] | None = None) -> FrameRun:
    """Every frame of the route from its context set(s), streamed into ``video`` (``on_frame(done, total)``
    after each); the encodes done inside the loop are booked as encode time."""
    path, plan = route.path, route.plan
    device = resolve_device(cfg.device)
    knn_k, chunk = render_settings(enc.model, torch.device(device).type, path.size, cfg)
    cache = PointSetCache(cfg.memory_budget_mb * 2**20)
    preset = {frozenset(enc.context): (enc.points, enc.similarity)} if enc.points is not None else None
    renderer = ContextRenderer(enc.model, enc.scene, plan, enc.similarity, enc.encode_size, cache, knn_k=knn_k,
                               chunk=chunk, device=device, preset_points=preset, options=enc.info.options,
                               detail=detail_setting(cfg.detail))
    t0 = time.perf_counter()
    first, estimate = probe_estimate(renderer, plan, path.w2c, path.K, path.size, cfg.progress)
    probe_s = time.perf_counter() - t0
    steps: list[float] = []  # mean |frame - previous frame|: popping shows as a peak at a switch
    frames = stepped_frames(renderer, plan, first, path.w2c, path.K, path.size, steps)
    sink = open_sink(video, cfg.output_format, cfg.fps, cfg.crf, cfg.overwrite)
    kept, kept_idx = stream_frames(counted(frames, on_frame, path.frames), path.frames, sink,
                                   cfg.contact_frames, cfg.progress, stages)
    stages["render"] = max(0.0, stages["render"] + probe_s - renderer.encode_s)
    stages["encode"] += renderer.encode_s
    return FrameRun(kept, kept_idx, renderer, estimate, steps)


def write_side_files(enc: Encoded, route: Route, run: FrameRun, paths: dict[str, Path]) -> None:
    """The contact sheet (frames over their nearest photos), the support plot and the cameras JSON
    (per frame: its support and context sets)."""
    path, plan, support, views = route.path, route.plan, route.support, enc.scene.views
    nearest_photo_sheet(paths["contact"], enc.scene, run.kept, run.kept_indices, support.nearest, path.size)
    save_support_png(paths["support"], route.capture, path.w2c, support)
    per_camera = [{"support": row, "context": [{"views": [views[i].name for i in plan.orders[key]],
                                                "weight": round(float(weight), 4)} for key, weight in f.parts]}
                  for row, f in zip(support.per_frame([v.name for v in views]), plan.frames, strict=True)]
    save_cameras_json(paths["cameras"], path.w2c, path.K, path.size, similarity=enc.similarity, per_camera=per_camera,
                      meta={"support": support.summary(), "trajectory": path.kind})


def flythrough_summary(source, enc: Encoded, route: Route, run: FrameRun, cfg: FlythroughConfig,
                       paths: dict[str, Path]) -> dict[str, Any]:
    """The summary written to ``<video>_timings.json`` (before the stage totals are added)."""
    scene, path, plan, renderer = enc.scene, route.path, route.plan, run.renderer
    return {
        "input": str(source), "scene": str(Path(scene.root)), "scene_source": enc.how, "views_in_scene": len(scene),
        "context": {"mode": "fixed" if cfg.fixed_context else "per-frame", "views_per_set": plan.num_views,
                    "distinct_sets": plan.distinct_sets, "blended_frames": plan.blended_frames,
                    "transition": plan.transition,
                    "switches": len(plan.switches()), **renderer.cache.stats()},
        "context_views": enc.context, "context_names": [scene.views[i].name for i in enc.context],
        "encode_size": list(enc.encode_size), "video_size": list(path.size), "frames": path.frames,
        "fps": cfg.fps, "trajectory": path.kind, "support": route.support.summary(), "estimate": run.estimate,
        "frame_steps": frame_step_summary(run.steps, plan),
        "points": int(enc.points.num_points) if enc.points is not None else None, "model": enc.info.to_dict(),
        "device": cfg.device, "K": renderer.knn_k, "chunk": renderer.chunk,
        "model_render_stages_s": renderer.model_timings,
        "outputs": {k: str(v) for k, v in paths.items()} | ({"ply": str(cfg.ply)} if cfg.ply else {}),
        "config": asdict(cfg),
    }


def run_flythrough(source: str | os.PathLike, output: str | os.PathLike, cfg: FlythroughConfig, *,
                   on_frame: Callable[[int, int], None] | None = None,
                   ingest_options: dict[str, Any] | None = None) -> dict:
    """The whole fly-through (see the module docstring). ``on_frame(done, total)`` runs as each frame is
    rendered (a viewer's progress; raising KeyboardInterrupt there stops the job and removes its partial
    outputs); ``ingest_options`` go to the importer when ``source`` needs ingesting. Returns the summary
    written to ``<video>_timings.json``: stage seconds, sizes, context sets and cache, support, trajectory,
    model."""
    t_start = time.perf_counter()
    paths = check_request(output, cfg, with_ply=True)
    if cfg.ray:  # one line before any slow stage when Ray is not installed
        from pipelines.render.ray_render import render_video_on_ray, require_ray

        require_ray()
    stages = new_stages()
    video = paths["video"]
    scene_dir = Path(cfg.scene_dir) if cfg.scene_dir else video.with_name(video.stem + "_scene")
    enc = encode_input(source, cfg, scene_dir, stages, encode=cfg.fixed_context or bool(cfg.ply),
                       ingest_options=ingest_options)
    t0 = time.perf_counter()
    route = plan_route(enc, cfg, paths["support"])
    cfg = replace(cfg, fps=frame_rate(cfg, route.path.kind, route.path.frames))
    stages["trajectory"] = time.perf_counter() - t0
    if cfg.ray:
        run = FrameRun(*render_video_on_ray(enc, route.path, route.plan, cfg, video, stages, on_frame))
    else:
        run = render_video(enc, route, cfg, video, stages, on_frame)
    write_side_files(enc, route, run, paths)
    if cfg.ply:
        t0 = time.perf_counter()
        save_points(enc, cfg.ply, seed=cfg.seed, overwrite=True)
        stages["export_ply"] = time.perf_counter() - t0
    summary = flythrough_summary(source, enc, route, run, cfg, paths)
    if cfg.ray:
        summary["ray"] = run.renderer.summary()
    return finish_summary(summary, stages, t_start, paths["timings"], cfg.progress)


# ------------------------------------------------------------- `pointweave render`: from saved points

def render_outputs(model, points, similarity: Similarity, w2c: Tensor, K: Tensor, out_size: tuple[int, int],
                   video: Path, cfg: FlythroughConfig, stages: dict[str, float],
                   options: RenderOptions | None = None,
                   on_frame: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Render every camera from one PointSet into ``video``, then its contact sheet and cameras JSON
    (``pointweave render``: points without their photos)."""
    paths = output_paths(video, cfg.output_format)
    knn_k, chunk = render_settings(model, points.device.type, out_size, cfg)
    model_timings: dict[str, float] = {}
    frames = render_frames(model, points, w2c, K, out_size, knn_k=knn_k, chunk=chunk, timings=model_timings,
                           options=options)
    sink = open_sink(paths["video"], cfg.output_format, cfg.fps, cfg.crf, cfg.overwrite)
    kept, _ = stream_frames(counted(frames, on_frame, w2c.shape[0]), w2c.shape[0], sink, cfg.contact_frames,
                            cfg.progress, stages)
    save_contact_sheet(paths["contact"], kept, cols=min(4, len(kept)), overwrite=True)
    save_cameras_json(paths["cameras"], w2c, K, out_size, similarity=similarity)
    return {"K": knn_k, "chunk": chunk, "model_render_stages_s": model_timings}


def key_cameras_of_points(points, info, out_size: tuple[int, int], scene_path) -> tuple[Tensor, Tensor, str]:
    """Trajectory keys for saved points: the Scene's cameras (``scene_path``, else the one the
    sidecar names when it is still there), else the context cameras stored with the points."""
    enc_h, enc_w = points.cameras.height, points.cameras.width
    scene_path = scene_path or info.extra.get("scene")
    if scene_path and (Path(scene_path) / SCENE_FILE).is_file():
        scene = Scene.load(scene_path, check_images=False)
        return (*scene_cameras(scene, info.similarity, out_size), str(scene_path))
    key_w2c = points.cameras.w2c[0].double().cpu()
    key_K = torch.from_numpy(np.stack([fit_intrinsics(k.double().numpy(), enc_h, enc_w, *out_size)
                                       for k in points.cameras.K[0].cpu()]))
    return key_w2c, key_K, "context"


def run_render(points_path: str | os.PathLike, output: str | os.PathLike, cfg: FlythroughConfig,
               scene_path: str | os.PathLike | None = None, *,
               on_frame: Callable[[int, int], None] | None = None) -> dict:
    """`pointweave render --points points.ply`: the fly-through's back half from a saved point set
    (``on_frame`` as in :func:`run_flythrough`).

    Trajectory keys are the Scene's cameras (``scene_path``, else the one the sidecar names when it
    is still there, exactly as the fly-through used), else the context cameras stored with the points.
    """
    from pointweave.ply import load_ply

    t_start = time.perf_counter()
    paths = check_request(output, cfg, with_ply=False)
    stages = new_stages()
    t0 = time.perf_counter()
    device = resolve_device(cfg.device)
    points, info = load_ply(points_path, device=device)
    model, model_info = model_for_points(info, cfg)
    stages["load_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out_size = cfg.size or (points.cameras.height, points.cameras.width)
    key_w2c, key_K, keys_from = key_cameras_of_points(points, info, out_size, scene_path)
    w2c, K, out_size, kind = trajectory_cameras(cfg.trajectory, key_w2c, key_K, cfg.frames, out_size,
                                                info.similarity, near=float(points.near.min()),
                                                far=float(points.far.max()), file_size=cfg.size)
    cfg = replace(cfg, fps=frame_rate(cfg, kind, w2c.shape[0]))
    stages["trajectory"] = time.perf_counter() - t0
    render_info = render_outputs(model, points, info.similarity, w2c, K, out_size, paths["video"], cfg, stages,
                                 options=model_info.options, on_frame=on_frame)
    summary = {
        "points_file": str(points_path), "keys": keys_from, "video_size": list(out_size), "frames": int(w2c.shape[0]),
        "fps": cfg.fps, "trajectory": kind, "points": int(points.num_points), "model": model_info.to_dict(),
        "device": device, **render_info, "outputs": {k: str(v) for k, v in paths.items()},
    }
    return finish_summary(summary, stages, t_start, paths["timings"], cfg.progress)
