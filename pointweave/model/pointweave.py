"""PointWeave (§3): ``encode`` once per scene, ``render`` any number of target cameras.

``encode(context, options) -> PointSet``   §3.1: backbone depth → points on the stride-4 grid → b_j, A_j, n_j
``render(points, cameras, options) -> RenderOutput``, per target camera (stages in :mod:`.stages`):
    project → per chunk of pixels: knn (N_i) → attention (eq. 1–2: z_i, the cue values)
    → retrieval (x_i = o_i + d̂_i d_i, W) → then per frame: cues → decode (eq. 3, NAFNet → RGB).

Only the per-pixel stages are chunked (their memory grows with K); the decoder sees the
whole frame, so the result is identical whatever the chunk size. How to render (K, adaptive K,
chunk, budget, knn backend, retrieval) is a :class:`~pointweave.options.RenderOptions` argument;
the model's ``cfg`` says only what the network is and is never changed by a render.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..cameras import Cameras, pixel_grid
from ..config import ModelConfig
from ..errors import PointWeaveError
from ..options import DEFAULT_CHUNK, FUSED_CPU_CHUNK, PointBudget, RenderOptions, RenderPlan
from ..presets import get_preset, preset_budget
from ..views import Views
from . import fused
from .agreement import drop_contradicted
from .attention import RayPointAttention
from .backbone import DepthBackbone, depth_from_tau
from .budget import apply_budget
from .decoder import NAFDecoder
from .points import PointHeads, PointSet, lift_points
from .refine import DepthMemo, refine_point_set
from .retrieval import retrieval_views
from .stages import (
    NUM_CUES,
    Cues,
    FrameRays,
    StageTimer,
    attend,
    decode,
    entropy_scale,
    find_neighbours,
    pixel_chunks,
    point_table,
    project,
    retrieve,
)

__all__ = ["PointWeave", "RenderOutput", "NUM_CUES"]

STAGE_CLOCK = time.perf_counter  # the clock of ``render(timings=...)`` (benchmarks may swap in process_time)


@dataclass
class RenderOutput:
    """What ``render`` returns for T target cameras, each ``(B, T, ...)``.

    Attributes:
        image: ``(B, T, 3, H, W)`` decoder output (linear, not clamped: clamp to [0, 1] to display).
        depth: ``(B, T, H, W)`` d̂, the attention-weighted distance along the unit ray (§3.3).
        mass: ``(B, T, H, W)`` Σ_j α_ij, the point-attention mass (1 − background weight).
        entropy: ``(B, T, H, W)`` entropy of the attention over candidates and background.
        gap: ``(B, T, H, W)`` gap between the two largest point weights.
        perp: ``(B, T, H, W)`` perpendicular distance of the highest-weighted point to the ray.
        features: ``(B, T, C, H, W)`` Z, the attention feature map (eq. 2).
        context: ``(B, T, 10, H, W)`` W, the retrieved colours, validity and occlusion (§3.3).
        count: ``(B, T, H, W)`` number of valid candidates per pixel (≤ K).
    """

    image: Tensor
    depth: Tensor
    mass: Tensor
    entropy: Tensor
    gap: Tensor
    perp: Tensor
    features: Tensor
    context: Tensor
    count: Tensor

    @classmethod
    def stack(cls, frames: list[RenderOutput]) -> RenderOutput:
        """Per-target outputs ``(B, ...)`` -> one ``(B, T, ...)``."""
        if len(frames) == 1:  # a view, not a copy of every full-frame map (the fly-through's case)
            return cls(**{f.name: getattr(frames[0], f.name).unsqueeze(1) for f in dataclasses.fields(cls)})
        return cls(**{f.name: torch.stack([getattr(x, f.name) for x in frames], dim=1)
                      for f in dataclasses.fields(cls)})

    @property
    def cues(self) -> Tensor:
        """``(B, T, 5, H, W)``: [d̂, mass, entropy, gap, perp] as returned (raw)."""
        return torch.stack([self.depth, self.mass, self.entropy, self.gap, self.perp], dim=2)



class PointWeave(nn.Module):
    """The PointWeave network. ``PointWeave("cpu")`` or ``PointWeave(get_preset("paper"))``.

    ``cfg`` (a frozen :class:`~pointweave.config.ModelConfig`) is what the network is; encode and render
    take a :class:`~pointweave.options.RenderOptions` for how to run it and never change ``cfg``.
    """

    def __init__(self, cfg: ModelConfig | str = "paper"):
        super().__init__()
        if isinstance(cfg, str):
            cfg = get_preset(cfg)
        if not isinstance(cfg, ModelConfig):
            raise PointWeaveError(f"PointWeave needs a ModelConfig or a preset name, got {type(cfg).__name__}")
        self.cfg = cfg
        C, R = cfg.point_dim, cfg.rank
        self.backbone = DepthBackbone(cfg.backbone, C, cfg.stride)
        self.point_heads = PointHeads(C, R)
        self.attention = RayPointAttention(cfg.attention, C, R)
        self.decoder = NAFDecoder(cfg.decoder, C + NUM_CUES, 5 * cfg.context_views_for_retrieval)

    # ------------------------------------------------------------------ introspection
    @property
    def reads_sparse_depth(self) -> bool:
        """Whether ``encode`` reads ``Views.sparse_depth`` (a ``sparse_depth_input`` backbone): callers skip
        rasterizing a Scene's points for a model that ignores them."""
        return bool(self.cfg.backbone.sparse_depth_input)

    def parameter_counts(self) -> dict[str, int]:
        parts = {"backbone": self.backbone, "point heads": self.point_heads, "attention": self.attention,
                 "decoder": self.decoder}
        counts = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
        counts["total"] = sum(counts.values())
        return counts

    # ------------------------------------------------------------------ §3.1
    def encode(self, context: Views, options: RenderOptions | None = None, support: Views | None = None,
               memo: DepthMemo | None = None) -> PointSet:
        """Context views (normalized frame) -> :class:`PointSet`. Runs once per scene.

        ``context.images`` ``(B, V, 3, H, W)`` with V ≥ 2 and H, W multiples of the stride;
        ``context.cameras`` batch ``(B, V)``; ``context.near/far`` ``(B, V)``; ``context.sparse_depth``
        ``(B, V, H, W)`` or None (read only by a backbone with ``sparse_depth_input``). Then, as ``options`` say:
        ``refine`` corrects each view's depth against the other context views and ``support`` (more photos of the
        scene, same frame, batch ``(B, S)``; ``memo`` keeps refined photos across encodes, see
        :func:`~pointweave.model.refine.refine_depths`), ``agreement`` drops points another view contradicts, and
        ``point_budget`` (None: the model's default) thins the points.
        """
        images = context.images
        if images is None or images.ndim != 5 or images.shape[2] != 3:
            raise PointWeaveError("encode needs context images of shape (B, V, 3, H, W)")
        B, V, _, H, W = images.shape
        s = self.cfg.stride
        if V < 2:
            raise PointWeaveError(f"PointWeave needs at least 2 context views, got {V}")
        if H % s or W % s:
            raise PointWeaveError(f"image size {H}x{W} must be a multiple of the stride {s}")
        if (context.cameras.height, context.cameras.width) != (H, W):
            raise PointWeaveError("context cameras' image size differs from the images'")
        cams = context.cameras
        near = context.near.to(images.device, torch.float32)
        far = context.far.to(images.device, torch.float32)
        if not bool(((near > 0) & (far > near)).all()):
            raise PointWeaveError("need 0 < near < far for every context view")
        sparse = context.sparse_depth
        if sparse is not None and tuple(sparse.shape) != (B, V, H, W):
            raise PointWeaveError(f"context sparse_depth has shape {tuple(sparse.shape)}, expected {(B, V, H, W)}")
        out = self.backbone(images, cams, near, far, None if sparse is None else sparse.to(images.device))
        h, w = H // s, W // s
        mode = self.cfg.backbone.depth_sampling
        depth_pts = depth_from_tau(out.tau_points, near[..., None, None], far[..., None, None], mode)
        positions, dirs, view = lift_points(depth_pts, cams, s)  # p_j, n_j
        q = out.point_features.permute(0, 1, 3, 4, 2).reshape(B, V * h * w, -1)  # q_j
        base, mats = self.point_heads(q)  # b_j, A_j
        colors = F.avg_pool2d(images.reshape(B * V, 3, H, W).float(), s)
        colors = colors.reshape(B, V, 3, h, w).permute(0, 1, 3, 4, 2).reshape(B, V * h * w, 3)
        points = PointSet(
            positions=positions,
            base=base,
            mats=mats,
            dirs=dirs,
            colors=colors,
            confidence=out.confidence.reshape(B, V * h * w).float(),
            source_view=view,
            images=images,
            cameras=cams,
            depths=out.depth,
            near=near,
            far=far,
            coarse_depths=out.coarse_depth,
        )
        # per-scene geometry is an inference step: training sees the feed-forward points, as the paper's
        if options is not None and options.refine != "off" and not self.training:
            sup = None
            if support is not None and support.images is not None:
                sup = (support.images.to(images.device), support.cameras.to(images.device))
            points, _ = refine_point_set(points, sup, options.refine, stride=s, sparse_depth=sparse, memo=memo)
        if options is not None and options.agreement is not None and not self.training:
            points, _ = drop_contradicted(points, options.agreement)
        # the adaptive point budget: inference only unless the budget says in_training
        return apply_budget(points, self.budget_for(options), stride=s, training=self.training)

    # ------------------------------------------------------------------ options
    def budget_for(self, options: RenderOptions | None) -> PointBudget:
        """The point budget ``encode`` applies with ``options``: theirs, else the preset's
        (:func:`~pointweave.presets.preset_budget`)."""
        if options is not None and options.point_budget is not None:
            return options.point_budget
        return preset_budget(self.cfg.name)

    # ------------------------------------------------------------------ §3.2–3.3
    def render(self, points: PointSet, target_cameras: Cameras, options: RenderOptions | None = None, *,
               timings: dict | None = None, K: int | None = None, chunk: int | None = None,
               k_min: int | None = None, k_radius: float | None = None, knn_backend: str | None = None,
               retrieval: bool | None = None) -> RenderOutput:
        """Render target cameras from a point set: project → knn → attention → retrieval → cues → decode.

        Args:
            points: from :meth:`encode`.
            target_cameras: batch ``(B, T)`` (or ``(B,)`` for T = 1), in the same normalized frame;
                their ``height``/``width`` set the output size.
            options: how to render (:class:`~pointweave.options.RenderOptions`; None: the model's defaults).
            timings: if given, wall seconds per stage ("knn", "attention", "retrieval", "decoder")
                are added to it.
            K, chunk, k_min, k_radius, knn_backend, retrieval: shorthand for the same fields of
                ``options`` (``render(points, cams, K=10)`` is ``render(points, cams, RenderOptions(K=10))``).
        """
        given = {"K": K, "chunk": chunk, "k_min": k_min, "k_radius": k_radius, "knn_backend": knn_backend,
                 "retrieval": retrieval}
        options = dataclasses.replace(options or RenderOptions(), **{k: v for k, v in given.items() if v is not None})
        plan = options.plan(self.cfg.knn_k, points.device)
        if options.chunk is None:
            plan = dataclasses.replace(plan, chunk=self.default_chunk(points.device, plan.K, points.positions,
                                                                      points.base, points.mats))
        cams = target_cameras
        if cams.K.ndim == 3:
            cams = cams.reshape(cams.K.shape[0], 1)
        B, T = cams.batch_shape
        if B != points.batch_size:
            raise PointWeaveError(f"{B} target camera batches for a point set of batch {points.batch_size}")
        cams = cams.to(device=points.device)
        timer = StageTimer(timings, points.device, STAGE_CLOCK)
        table = point_table(points, plan.K)
        log_depths = torch.log(points.depths.float().clamp_min(1e-12)).unsqueeze(2)  # (B, V, 1, H, W)
        views = retrieval_views(points.num_views, self.cfg.context_views_for_retrieval)
        return RenderOutput.stack([self._render_target(points, cams[:, ti], table, log_depths, views, plan, timer)
                                   for ti in range(T)])

    def default_chunk(self, device: torch.device | str, K: int, *tensors: Tensor) -> int:
        """Pixels per chunk of the per-pixel stages when ``render`` is given none: the device's
        :data:`~pointweave.options.DEFAULT_CHUNK`, or :data:`~pointweave.options.FUSED_CPU_CHUNK` where the
        fused CPU kernel will run (no autograd through ``tensors``, a K it handles)."""
        device = torch.device(device)
        if device.type == "cpu" and fused.usable(self.attention, *tensors, K=K):
            return FUSED_CPU_CHUNK
        return DEFAULT_CHUNK.get(device.type, DEFAULT_CHUNK["cpu"])

    def _render_target(self, points: PointSet, cam: Cameras, table: Tensor, log_depths: Tensor, views: list[int],
                       plan: RenderPlan, timer: StageTimer) -> RenderOutput:
        """One target camera (batch ``(B,)``): the per-pixel stages chunk by chunk, then cues and decode.

        Returns a :class:`RenderOutput` without the T axis (``(B, ...)`` fields).
        """
        H, W = cam.height, cam.width
        B, C = points.batch_size, self.cfg.point_dim
        target = project(points, cam, plan, self.cfg.stride, self.cfg.attention.depth_eps, timer)
        pix = pixel_grid(H, W, device=points.device, dtype=torch.float32).reshape(-1, 2)
        frame = FrameRays(H * W)
        retrieval = dict(images=points.images, cameras=points.cameras, log_depths=log_depths, views=views,
                         clip=self.cfg.decoder.occlusion_clip,
                         ramp=self.cfg.decoder.validity_ramp) if plan.retrieval else None
        for s0, s1 in pixel_chunks(H * W, plan.chunk):
            with timer("knn"):
                near = find_neighbours(target, pix[s0:s1], plan.K)
            with timer("attention"):  # on the CPU the fused kernel does the retrieval here too
                part = attend(self.attention, points, table, target, near, s0, s1, plan, retrieval=retrieval)
            with timer("retrieval"):
                wmap = retrieve(points, target, part, s0, s1, log_depths, views, clip=self.cfg.decoder.occlusion_clip,
                                enabled=plan.retrieval, ramp=self.cfg.decoder.validity_ramp)
            frame.put(part, wmap, s0, s1)
            del part, wmap, near
        rays, wmap = frame.result()
        z = rays.z.reshape(B, H, W, C).permute(0, 3, 1, 2)
        wmap = wmap.reshape(B, H, W, -1).permute(0, 3, 1, 2)
        del frame, target, pix  # the rays: not held through the decoder (1080p peak memory)
        cues = Cues.from_rays(rays, H, W)
        with timer("decoder"):
            rgb = decode(self.decoder, z, cues.decoder_input(entropy_scale(plan, rays.slots, H, W)), wmap,
                         plan.decoder_precision, plan.decoder_border)
        return RenderOutput(image=rgb, depth=cues.depth, mass=cues.mass, entropy=cues.entropy, gap=cues.gap,
                            perp=cues.perp, features=z, context=wmap, count=rays.count.reshape(B, H, W))

    def forward(self, context: Views, target_cameras: Cameras, options: RenderOptions | None = None, *,
                K: int | None = None, chunk: int | None = None) -> tuple[PointSet, RenderOutput]:
        """encode + render, for training."""
        points = self.encode(context, options)
        return points, self.render(points, target_cameras, options, K=K, chunk=chunk)
