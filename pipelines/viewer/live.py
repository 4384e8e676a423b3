"""One live camera → one image, with the fly-through's per-frame context and a shared encode cache.

:class:`LiveRenderer` is the viewer's per-camera entry point: ``plan_context(camera[None], capture, V)``
names the views that serve the camera (the cheapest set; the fly-through's cross-fade is a video
feature, a still view switches set at once), :class:`~pipelines.render.context_render.ContextRenderer` renders
it from the :class:`~pipelines.render.context_choice.PointSetCache` shared by every request and browser tab.
A saved point set (a featured PLY) renders from its one set instead.

Renders are cancellable: ``cancelled()`` is polled after every stage of every pixel chunk of the model's
render (through its ``timings`` hook), so a camera move stops a refinement within one chunk.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from pipelines.render.context_choice import DEFAULT_MARGIN, ContextPlan, PointSetCache, plan_context
from pipelines.render.support import CaptureGeometry, capture_geometry
from pointweave.cameras import Cameras
from pointweave.options import RenderOptions

from .overlay import SupportReading, read_support

__all__ = ["LiveRenderer", "LiveSettings", "RenderCancelled", "RenderResult", "intrinsics_for", "preview_size",
           "view_size"]

LIVE_CHUNK = 2048  # pixels per render chunk: the cancellation granularity (a few tens of ms on a CPU)
MIN_SIDE = 8


class RenderCancelled(Exception):
    """The camera moved (or settings changed) while this frame was rendering."""


class _CancellableTimings(dict):
    """The model's ``timings`` sink, polled as a cancellation point after every stage of every chunk."""

    def __init__(self, cancelled: Callable[[], bool]):
        super().__init__()
        self.cancelled = cancelled

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        if self.cancelled():
            raise RenderCancelled


@dataclass
class LiveSettings:
    """The controls that change the live render.

    Attributes:
        K: candidates per ray (None: the preset's).
        views: context views per frame.
        point_budget: the encode-time point budget name (None: the preset's).
        full_width: width of the fully refined view.
        preview_width: width of the frames rendered while the camera moves.
        support_overlay: tint the render by the photos' support.
    """

    K: int | None = None
    views: int = 2
    point_budget: str | None = None
    full_width: int = 256
    preview_width: int = 80
    support_overlay: bool = False


@dataclass
class RenderResult:
    """One rendered view: ``image (H, W, 3)`` uint8, the width it was asked at, render ms (without ``encode_ms``, the
    encode of a context set met for the first time), the views it used and its support."""

    image: np.ndarray
    width: int
    ms: float
    views: list[str] = field(default_factory=list)
    support: SupportReading | None = None
    encode_ms: float = 0.0


def view_size(width: int, aspect: float) -> tuple[int, int]:
    """``(H, W)`` of a view ``width`` pixels wide at ``aspect`` (w/h)."""
    width = max(MIN_SIDE, int(width))
    aspect = aspect if math.isfinite(aspect) and aspect > 0 else 1.0
    return max(MIN_SIDE, int(round(width / aspect))), width


def preview_size(aspect: float, width: int, window_pixels: int = 0) -> tuple[int, int]:
    """``(H, W)`` of the coarse first render of a browser view of ``aspect`` (w/h; viser's
    ``client.camera.aspect``): the pixel count of a 4:3 view ``width`` pixels wide (``--preview-width``:
    80 → 4800 pixels, whatever the window's shape), at the browser's aspect, so the preview stretched
    over the window is not distorted. Never more pixels than the window has (``window_pixels``, 0:
    unknown); each side at least ``MIN_SIDE``."""
    aspect = float(aspect) if math.isfinite(aspect) and aspect > 0 else 1.0
    pixels = max(MIN_SIDE * MIN_SIDE, int(width) * int(round(0.75 * int(width))))
    if window_pixels and window_pixels > 0:
        pixels = max(MIN_SIDE * MIN_SIDE, min(pixels, int(window_pixels)))
    W = max(MIN_SIDE, int(round(math.sqrt(pixels * aspect))))
    H = max(MIN_SIDE, int(round(math.sqrt(pixels / aspect))))
    return H, W


def intrinsics_for(fov_y_rad: float, size: tuple[int, int]) -> Tensor:
    """Pinhole ``K (3, 3)`` of a vertical FOV at ``size (H, W)``: square pixels, centred (three.js's camera)."""
    H, W = size
    f = H / (2.0 * math.tan(fov_y_rad / 2.0))
    return torch.tensor([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


class LiveRenderer:
    """Renders single cameras of the viewer (path frame = the fly-through's: ``similarity`` of the scene).

    Args:
        model: the PointWeave model.
        scene: the Scene (None for a saved point set).
        similarity: world → the viewer's frame.
        encode_size: ``(H, W)`` context views are encoded at.
        capture_w2c: ``(N, 4, 4)`` capture cameras in the viewer's frame.
        names: the capture views' names.
        depth: typical scene depth (:func:`~pipelines.render.context_choice.scene_depth`).
        cache: the encode cache shared by every request.
        preset_points: ``{set key: (PointSet, Similarity)}`` already encoded (put in the cache).
        fixed_points: a saved point set (and its similarity) to render every camera from instead.
        device: torch device.
        options: the :class:`~pointweave.options.RenderOptions` the model was loaded with (``ModelInfo.options``;
            None: its defaults); the point-budget setting replaces their budget.
    """

    def __init__(self, model, scene, similarity, encode_size: tuple[int, int], capture_w2c: Tensor,
                 names: list[str], depth: float, cache: PointSetCache, preset_points: dict | None = None,
                 fixed_points: tuple | None = None, device: str = "cpu", settings: LiveSettings | None = None,
                 options: RenderOptions | None = None):
        from pipelines.render.context_render import ContextRenderer

        self.model, self.scene, self.similarity = model, scene, similarity
        self.capture_w2c = capture_w2c.to(torch.float64)
        self.capture: CaptureGeometry = capture_geometry(self.capture_w2c)
        from pipelines.render.frame_context import resolve_transition

        self.transition = resolve_transition("auto", self.capture_w2c)  # as the fly-through's default
        self.names = names
        self.depth = depth
        self.cache = cache
        self.settings = settings or LiveSettings()
        self.base_options = options or RenderOptions()
        self.options = self._with_budget(self.settings.point_budget)
        self.fixed_points = fixed_points
        self.device = torch.device(device)
        self.lock = threading.Lock()  # one model call at a time (the CPU is the limit anyway)
        self.plan = ContextPlan([], {}, self.settings.views)
        self._preset = dict(preset_points or {})
        self.renderer = None
        if scene is not None:
            self.renderer = ContextRenderer(model, scene, self.plan, similarity, encode_size, cache,
                                            knn_k=self.settings.K, chunk=LIVE_CHUNK, device=device,
                                            preset_points=self._preset, options=self.options)
        self.frames = 0

    # ------------------------------------------------------------------ settings
    def _with_budget(self, name: str | None) -> RenderOptions:
        """The base options with point budget ``name`` (None: the base options' own, the preset's by default)."""
        from pointweave.model.budget import parse_budget

        return self.base_options if name is None else replace(self.base_options, point_budget=parse_budget(name))

    def set_point_budget(self, name: str | None) -> None:
        """Encode-time budget: the cached sets were encoded with the old one, so they are dropped."""
        with self.lock:
            self.options = self._with_budget(name)
            if self.renderer is not None:
                self.renderer.options = self.options
            self.settings.point_budget = name
            self.cache.items.clear()
            self.cache.sizes.clear()

    def set_views(self, views: int) -> None:
        n = len(self.names)
        if not 1 <= views <= n:
            raise ValueError(f"context views must be 1-{n}, got {views}")
        self.settings.views = int(views)

    # ------------------------------------------------------------------ rendering
    def context_parts(self, w2c: Tensor) -> list[tuple[frozenset, float]]:
        """The set(s) of capture views that serve camera ``w2c (4, 4)`` with their cross-fade weights,
        as the fly-through blends them (orders fixed when first met); empty without a Scene."""
        if self.renderer is None:
            return []
        V = min(self.settings.views, len(self.names))
        plan = plan_context(w2c[None], self.capture_w2c, V, depth=self.depth, margin_spacings=DEFAULT_MARGIN,
                            transition=self.transition)
        for key, _ in plan.frames[0].parts:
            self.plan.orders.setdefault(key, plan.orders[key])
        return plan.frames[0].parts

    def context_for(self, w2c: Tensor) -> frozenset | None:
        """The heaviest set of :meth:`context_parts` (None without a Scene)."""
        parts = self.context_parts(w2c)
        return parts[0][0] if parts else None

    def support(self, w2c) -> SupportReading:
        return read_support(np.asarray(w2c, dtype=np.float64), self.capture)

    def render(self, w2c, fov_y_rad: float, aspect: float, width: int,
               cancelled: Callable[[], bool] = lambda: False, size: tuple[int, int] | None = None) -> RenderResult:
        """Camera ``w2c (4, 4)`` (viewer frame, OpenCV) with vertical FOV ``fov_y_rad`` at ``width`` pixels
        and ``aspect`` (w/h), or at ``size (H, W)`` when given (the preview: :func:`preview_size`; the
        result's ``width`` stays ``width``, the level it renders). Raises :class:`RenderCancelled` when
        ``cancelled()`` turns true mid-render."""
        w2c = torch.as_tensor(np.asarray(w2c, dtype=np.float64))
        size = tuple(int(x) for x in size) if size is not None else view_size(width, aspect)
        K = intrinsics_for(fov_y_rad, size)
        timings = _CancellableTimings(cancelled)
        with self.lock:
            if cancelled():
                raise RenderCancelled
            t0 = time.perf_counter()
            enc0 = self.renderer.encode_s if self.renderer is not None else 0.0
            if self.renderer is not None:
                # near a change of set both are rendered and cross-faded, like the video: no popping
                parts = self.context_parts(w2c)
                self.renderer.knn_k = self.settings.K
                image = sum(weight * self._render_set(key, w2c, K, size, timings) for key, weight in parts)
                views = [self.names[i] for i in self.plan.orders[parts[0][0]]]
            else:
                image = self._render_fixed(w2c, K, size, timings)
                views = list(self.names)
            encode_ms = 1000.0 * ((self.renderer.encode_s if self.renderer is not None else 0.0) - enc0)
            ms = 1000.0 * (time.perf_counter() - t0) - encode_ms
        self.frames += 1
        image8 = (image.permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
        return RenderResult(image8, int(width), ms, views, self.support(w2c.numpy()), encode_ms)

    def _render_set(self, key, w2c, K, size, timings) -> Tensor:
        points, sim = self.renderer.encoded(key)
        w2c_set = sim.w2c_to_normalized(self.similarity.w2c_to_world(w2c[None]))[0]
        return self._model_render(points, w2c_set, K, size, timings)

    def _render_fixed(self, w2c, K, size, timings) -> Tensor:
        points, _ = self.fixed_points
        return self._model_render(points, w2c, K, size, timings)

    def _model_render(self, points, w2c, K, size, timings) -> Tensor:
        dev = points.positions.device
        cams = Cameras(K.to(dev, torch.float32).view(1, 1, 3, 3), w2c.to(dev, torch.float32).view(1, 1, 4, 4), *size)
        with torch.inference_mode():
            K_ray = None if self.settings.K is None else max(1, min(int(self.settings.K), points.num_points))
            out = self.model.render(points, cams, self.options, K=K_ray, chunk=LIVE_CHUNK, timings=timings)
        return out.image[0, 0].clamp(0.0, 1.0).float().cpu()

    def warm(self, view: int = 0) -> None:
        """Encode the set(s) of capture camera ``view`` (so the first view there does not pay for it)."""
        if self.renderer is not None:
            with self.lock:
                for key, _ in self.context_parts(self.capture_w2c[view]):
                    self.renderer.encoded(key)
