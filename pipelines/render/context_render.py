"""The frame loop of a fly-through: every frame rendered from the context set(s) its plan names.

Each context set is normalized on its own (LagerNVS, its first view the identity), so a path camera
given in the path's frame is mapped to the input world (``path_similarity``) and from there into the
set's frame before rendering; sets are encoded on first use and kept in a
:class:`~pipelines.render.context_choice.PointSetCache`. A frame with two sets in its plan is the weighted
sum of both renders (the cross-fade round a switch). The fixed-set mode is the same loop with a
one-set plan whose set is the path's own frame (the mapping is then the identity).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator

import torch
from torch import Tensor

from pipelines.render.context_choice import ContextPlan, FrameContext, PointSetCache
from pipelines.render.depth_memo import PhotoDepthMemo
from pipelines.render.photo_cache import PhotoCache, photo_size
from pointweave.cameras import Cameras
from pointweave.model.detail import DetailConfig, transfer_detail
from pointweave.normalize import Similarity
from pointweave.options import RenderOptions
from pointweave.scene import Scene

__all__ = ["ContextRenderer", "clamp_k", "working_size"]


def working_size(size: tuple[int, int], encode_size: tuple[int, int]) -> tuple[int, int] | None:
    """``(H, W)`` the network renders at for an output of ``size``: the output's aspect at the encode size's
    long side, or None when the output is no larger (it is rendered directly)."""
    long = max(encode_size)
    if max(size) <= long:
        return None
    ratio = long / max(size)
    return max(8, int(round(size[0] * ratio))), max(8, int(round(size[1] * ratio)))


def clamp_k(knn_k: int | None, num_points: int, warned: set | None = None) -> int | None:
    """``knn_k`` limited to the points there are (asking for more only costs time); warns once per
    ``warned`` set."""
    if knn_k is None or knn_k <= num_points:
        return knn_k
    if warned is None or knn_k not in warned:
        warnings.warn(f"--K {knn_k} is more than the {num_points} points of this context set; using K {num_points}",
                      stacklevel=3)
        if warned is not None:
            warned.add(knn_k)
    return max(1, num_points)


class ContextRenderer:
    """Renders path cameras from a Scene with a :class:`~pipelines.render.context_choice.ContextPlan`.

    Args:
        model: a PointWeave model (``encode``/``render``).
        scene: the posed photos.
        plan: which sets each frame uses (:func:`~pipelines.render.context_choice.plan_context`).
        path_similarity: world → the frame the path cameras are given in.
        encode_size: ``(H, W)`` the context views are encoded at.
        cache: where encoded sets are kept.
        knn_k, chunk: K and chunk of the renders (override ``options``'; ``PointWeave.render``).
        options: the :class:`~pointweave.options.RenderOptions` to encode and render with (None: the
            model's defaults); :attr:`options` may be replaced later (the viewer's point budget).
        preset_points: ``{set key: (PointSet, Similarity)}`` already encoded (the fixed set of a
            run that also exports it), put in the cache first.
        detail: above the encode size, render at the working size (:func:`working_size`) and lift to
            the output with the photos' detail (:func:`~pointweave.model.detail.transfer_detail`);
            None or mode ``off``: render at the output size.
    """

    def __init__(self, model, scene: Scene, plan: ContextPlan, path_similarity: Similarity,
                 encode_size: tuple[int, int], cache: PointSetCache, knn_k: int | None = None,
                 chunk: int | None = None, device: str | torch.device = "cpu",
                 preset_points: dict | None = None, options: RenderOptions | None = None,
                 detail: DetailConfig | None = None) -> None:
        self.model, self.scene, self.plan = model, scene, plan
        self.path_similarity = path_similarity
        self.encode_size = encode_size
        self.cache = cache
        self.knn_k, self.chunk = knn_k, chunk
        self.options = options
        self.device = torch.device(device)
        self.encode_s = 0.0
        self.model_timings: dict[str, float] = {}
        self._warned: set = set()
        self.depth_memo = PhotoDepthMemo()  # --refine: each photo refined once, whichever set it is met in
        self.detail = detail if detail is not None and detail.mode != "off" else None
        self._photos: PhotoCache | None = None
        for key, value in (preset_points or {}).items():
            cache.put(key, value)

    def encoded(self, key: frozenset) -> tuple:
        """``(PointSet, Similarity)`` of a set of the plan, from the cache or encoded now."""
        from pointweave.model.refine import support_count
        from pointweave.views import prepare_with_support

        def encode():
            t0 = time.perf_counter()
            with torch.inference_mode():
                ctx, _, support, sim = prepare_with_support(
                    self.scene, self.plan.orders[key], support_count=support_count(self.options),
                    size=self.encode_size, sparse_points=getattr(self.model, "reads_sparse_depth", True))
                memo = self.depth_memo.for_set(self.plan.orders[key], sim.scale)
                points = self.model.encode(ctx.to(self.device), self.options,
                                           None if support is None else support.to(self.device), memo=memo)
            self.encode_s += time.perf_counter() - t0
            return points, sim

        return self.cache.get(key, encode)

    def render_one(self, key: frozenset, w2c_path: Tensor, K: Tensor, size: tuple[int, int]) -> Tensor:
        """One camera ``w2c (4, 4)`` (path frame), ``K (3, 3)`` from one set → ``(3, H, W)`` on the CPU."""
        work = working_size(size, self.encode_size) if self.detail is not None else None
        points, out, cams = self._render(key, w2c_path, K, size, work)
        if work is None:
            return out.image[0, 0].clamp(0.0, 1.0).float().cpu()
        return self.lift(key, points, out, cams, size).clamp(0.0, 1.0).float().cpu()

    def _render(self, key: frozenset, w2c_path: Tensor, K: Tensor, size: tuple[int, int],
                work: tuple[int, int] | None):
        """``(PointSet, RenderOutput, output-size Cameras)`` of one camera from set ``key``, rendered at ``work``
        (or at ``size`` when None)."""
        points, sim = self.encoded(key)
        w2c_set = sim.w2c_to_normalized(self.path_similarity.w2c_to_world(w2c_path.to(torch.float64)[None]))[0]
        cams = Cameras(K.to(self.device, torch.float32).view(1, 1, 3, 3),
                       w2c_set.to(self.device, torch.float32).view(1, 1, 4, 4), *size)
        with torch.inference_mode():
            out = self.model.render(points, cams if work is None else cams.resized(*work), self.options,
                                    K=clamp_k(self.knn_k, points.num_points, self._warned),
                                    chunk=self.chunk, timings=self.model_timings)
        return points, out, cams

    def _blend_dominant(self, frame: FrameContext, w2c_path: Tensor, K: Tensor, size: tuple[int, int],
                        work: tuple[int, int]) -> Tensor:
        """A two-set frame as the blend of the working-size renders, upsampled, plus the heavier set's detail."""
        from pointweave.model.detail import upscale

        renders = [(key, weight, *self._render(key, w2c_path, K, size, work)) for key, weight in frame.parts]
        image = sum(weight * upscale(out.image[:, 0].float(), *size)[0] for _, weight, _, out, _ in renders)
        key, _, points, out, cams = max(renders, key=lambda r: r[1])
        with torch.inference_mode():
            lifted = self.lift(key, points, out, cams, size)
        return (image + lifted - upscale(out.image[:, 0].float(), *size)[0]).clamp(0.0, 1.0).float().cpu()

    def lift(self, key: frozenset, points, out, cams: Cameras, size: tuple[int, int]) -> Tensor:
        """The working-size render ``out`` of set ``key`` lifted to ``size`` with its photos' detail: ``(3, H, W)``."""
        t0 = time.perf_counter()
        if self._photos is None or self._photos.fit_size != self._photo_size(size):
            self._photos = PhotoCache(self.scene, self._photo_size(size), device=self.device,
                                      oversample=self.detail.photo_scale)
        photos, K_photos = self._photos.stack(self.plan.orders[key])
        photo_cams = Cameras(K_photos, points.cameras.w2c.float(), *self._photos.size)
        t1 = time.perf_counter()
        with torch.inference_mode():
            image, _ = transfer_detail(out.image[:, 0], out.depth[:, 0], cams[:, 0], photos, photo_cams,
                                       points.depths, points.cameras, self.detail)
        self.model_timings["photos"] = self.model_timings.get("photos", 0.0) + t1 - t0
        self.model_timings["detail"] = self.model_timings.get("detail", 0.0) + time.perf_counter() - t1
        return image[0]

    @property
    def photo_loads(self) -> int:
        """Photos read and fitted for detail transfer so far."""
        return self._photos.loads if self._photos is not None else 0

    def _photo_size(self, size: tuple[int, int]) -> tuple[int, int]:
        view = self.scene.views[0]
        return photo_size(self.encode_size, size, (view.height, view.width))

    def frames(self, w2c: Tensor, K: Tensor, size: tuple[int, int],
               plan_frames: list[FrameContext] | None = None) -> Iterator[Tensor]:
        """Frames ``(3, H, W)`` in [0, 1] for cameras ``w2c (F, 4, 4)``, ``K (F, 3, 3)`` (path frame),
        with the plan's frames (or ``plan_frames``, the plan's entries for exactly these cameras)."""
        plan_frames = self.plan.frames if plan_frames is None else plan_frames
        if len(plan_frames) != w2c.shape[0]:
            raise ValueError(f"the plan has {len(plan_frames)} frames, the path {w2c.shape[0]}")
        work = working_size(size, self.encode_size) if self.detail is not None else None
        for f, frame in enumerate(plan_frames):
            if work is not None and len(frame.parts) > 1 and self.detail.blend == "dominant":
                yield self._blend_dominant(frame, w2c[f], K[f], size, work)
                continue
            image = None
            for key, weight in frame.parts:
                part = self.render_one(key, w2c[f], K[f], size) * weight
                image = part if image is None else image + part
            yield image.clamp(0.0, 1.0)
