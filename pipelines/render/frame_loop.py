"""The rendering loop of a fly-through: render settings (K, chunk within a memory budget), the
frames of one PointSet, and the per-frame-context loop with its first-frame time estimate and
frame-to-frame change (a context switch that pops shows as a peak)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import torch
from torch import Tensor

from pipelines.render.config import BYTES_PER_PIXEL_CANDIDATE, FlythroughConfig
from pipelines.render.context_choice import ContextPlan
from pipelines.render.context_render import ContextRenderer, clamp_k
from pipelines.render.report import say
from pointweave.cameras import Cameras
from pointweave.options import RenderOptions

__all__ = ["choose_chunk", "counted", "probe_estimate", "render_frames", "render_settings", "stepped_frames"]


def choose_chunk(H: int, W: int, K: int, budget_mb: float, preset_chunk: int) -> int:
    """Pixels per render chunk so the per-pixel stages stay within ``budget_mb``.

    The result never depends on the chunk (only the per-pixel stages are chunked), so this
    trades speed for memory only; a 1920x1080 frame then renders in ~ 2M / chunk pieces.
    """
    per_pixel = BYTES_PER_PIXEL_CANDIDATE * max(1, K)
    fit = int(budget_mb * 2**20 // per_pixel)
    return max(256, min(preset_chunk, fit, H * W))


def render_settings(model, device_type: str, out_size: tuple[int, int], cfg: FlythroughConfig) -> tuple[int, int]:
    """``(K, chunk)`` of a fly-through's renders."""
    knn_k = cfg.K or model.cfg.knn_k
    with torch.no_grad():  # the device's default chunk for inference (larger where the fused CPU kernel runs)
        preset_chunk = model.default_chunk(device_type, knn_k)
    return knn_k, cfg.chunk or choose_chunk(*out_size, knn_k, cfg.memory_budget_mb, preset_chunk)


def render_frames(model, points, w2c: Tensor, K: Tensor, size: tuple[int, int], knn_k: int | None = None,
                  chunk: int | None = None, timings: dict | None = None,
                  options: RenderOptions | None = None) -> Iterator[Tensor]:
    """Render each camera ``w2c (F, 4, 4)``, ``K (F, 3, 3)`` from one PointSet.

    Yields frames ``(3, H, W)`` float in [0, 1] on the CPU, one at a time (memory stays flat).
    ``timings`` receives the model's per-stage seconds; ``options`` the render options (``knn_k`` and
    ``chunk``, when given, override theirs).
    """
    H, W = size
    dev = points.device
    knn_k = clamp_k(knn_k, points.num_points)
    for f in range(w2c.shape[0]):
        cams = Cameras(K[f].to(dev, torch.float32).view(1, 1, 3, 3), w2c[f].to(dev, torch.float32).view(1, 1, 4, 4),
                       H, W)
        with torch.inference_mode():
            out = model.render(points, cams, options, K=knn_k, chunk=chunk, timings=timings)
        yield out.image[0, 0].clamp(0.0, 1.0).cpu()


def counted(frames: Iterator[Tensor], on_frame, total: int) -> Iterator[Tensor]:
    """``frames``, calling ``on_frame(done, total)`` (when given) as each one is yielded."""
    for done, frame in enumerate(frames, start=1):
        if on_frame is not None:
            on_frame(done, total)
        yield frame


def probe_estimate(renderer: ContextRenderer, plan: ContextPlan, w2c: Tensor, K: Tensor, out_size: tuple[int, int],
                   progress: bool) -> tuple[Tensor, dict]:
    """Render the first frame as a probe and print what the whole video will take, before it starts."""
    t0 = time.perf_counter()
    enc0 = renderer.encode_s
    detail0, photos0 = (renderer.model_timings.get(k, 0.0) for k in ("detail", "photos"))
    first = next(renderer.frames(w2c[:1], K[:1], out_size, plan_frames=plan.frames[:1]))
    probe_s = time.perf_counter() - t0
    encode_s = renderer.encode_s - enc0
    detail_s = renderer.model_timings.get("detail", 0.0) - detail0
    photos_s = renderer.model_timings.get("photos", 0.0) - photos0  # read and fitted once per photo
    parts0 = len(plan.frames[0].parts)
    render_part = max(probe_s - encode_s, 1e-6) / parts0
    encodes_done = renderer.cache.encoded
    per_encode = encode_s / max(encodes_done, 1)
    parts = sum(len(f.parts) for f in plan.frames)
    # a cross-fade frame blending the working-size renders lifts one set ("dominant"): one detail
    # transfer a frame, not one a set
    one_lift = renderer.detail is not None and renderer.detail.blend == "dominant"
    lifts, lifts0 = (len(plan.frames), 1) if one_lift else (parts, parts0)
    network_part = max(probe_s - encode_s - detail_s - photos_s, 0.0) / parts0
    loaded = renderer.photo_loads
    photos_left = len({v for views in plan.orders.values() for v in views}) - loaded if loaded else 0
    estimate = (network_part * parts + detail_s / lifts0 * lifts + photos_s / max(loaded, 1) * max(0, photos_left)
                + per_encode * max(0, plan.distinct_sets - encodes_done))
    info = {"probe_s": probe_s, "render_s_per_set_frame": render_part, "encode_s_per_set": per_encode,
            "estimate_s": estimate}
    say(progress, f"{w2c.shape[0]} frames at {out_size[1]}x{out_size[0]} from {plan.distinct_sets} context "
        f"set(s) of {plan.num_views} views ({plan.blended_frames} {plan.transition} frames round a switch): about "
        f"{estimate:.0f} s "
        f"(probe: {1000 * render_part:.0f} ms per render, {per_encode:.2f} s per encode)")
    return first, info


def stepped_frames(renderer: ContextRenderer, plan: ContextPlan, first: Tensor, w2c: Tensor, K: Tensor,
                   out_size: tuple[int, int], steps: list[float]) -> Iterator[Tensor]:
    """``first`` (the probe frame), then frames 1.. of the path; appends each frame's mean absolute
    change from the previous one to ``steps``."""
    previous = first
    yield first
    for frame in renderer.frames(w2c[1:], K[1:], out_size, plan_frames=plan.frames[1:]):
        steps.append(float((frame - previous).abs().mean()))
        previous = frame
        yield frame
