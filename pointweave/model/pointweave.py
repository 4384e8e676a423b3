"""PointWeave (§3): ``encode`` once per scene, ``render`` any number of target cameras.

``encode(context) -> PointSet``      §3.1: backbone depth → points on the stride-4 grid → b_j, A_j, n_j
``render(points, cameras) -> RenderOutput``
    per target camera, per chunk of pixels:
        KNN by projection (N_i)  →  ray-to-point attention (eq. 1–2: z_i, α)
        →  d̂_i, x_i and the retrieval W (§3.3)  →  the five cues
    then per target: Z̃ = [Z, cues] and W → φ_Z + φ_W (eq. 3) → NAFNet decoder → RGB.

Only the per-pixel stages are chunked (their memory grows with K); the decoder sees the
whole frame, so the result is identical whatever the chunk size.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..cameras import Cameras, pixel_grid
from ..errors import PointWeaveError
from ..presets import ModelConfig, get_preset
from ..views import Views
from .attention import AttentionResult, RayPointAttention, ray_frame
from .backbone import DepthBackbone, depth_from_tau
from .budget import apply_budget
from .decoder import NAFDecoder
from .knn import ProjectedPointIndex
from .points import PointHeads, PointSet, lift_points
from .retrieval import retrieval_views, retrieve_context

__all__ = ["PointWeave", "RenderOutput", "NUM_CUES"]

NUM_CUES = 5  # depth, point-attention mass, entropy, top-2 gap, perpendicular distance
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

    @property
    def cues(self) -> Tensor:
        """``(B, T, 5, H, W)``: [d̂, mass, entropy, gap, perp] as returned (raw)."""
        return torch.stack([self.depth, self.mass, self.entropy, self.gap, self.perp], dim=2)


def _chunks(n: int, chunk: int, min_tail: int = 16) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` covering ``range(n)``; a tail shorter than ``min_tail`` joins the previous
    chunk (BLAS takes other code paths for a handful of rows, and the result must not depend on
    the chunking)."""
    bounds = [(s, min(n, s + chunk)) for s in range(0, n, chunk)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < min_tail:
        (a, _), (_, b) = bounds[-2], bounds[-1]
        bounds[-2:] = [(a, b)]
    return bounds


def _adaptive_radius2(target: Cameras, context: Cameras, stride: int, k_radius: float) -> Tensor:
    """``(B,)`` squared adaptive-K radius in target pixels: ``k_radius`` lifting cells of the context views,
    scaled by the focal ratio (a target camera that zooms in sees the context grid's cells larger)."""
    def focal(K: Tensor) -> Tensor:
        return torch.sqrt((K[..., 0, 0] * K[..., 1, 1]).abs().float())

    ratio = focal(target.K) / focal(context.K).mean(-1)
    return (k_radius * stride * ratio) ** 2


def _k_levels(uv: Tensor, idx: Tensor, valid: Tensor, queries: Tensor, radius2: Tensor, k_min: int, K: int) -> Tensor:
    """``(n,)`` long: each pixel's candidate count under adaptive K (the same for every batch element: the max).

    ``uv`` ``(B, M, 2)`` projected points, ``idx``/``valid`` ``(B, n, K)``, ``queries`` ``(n, 2)`` pixel centres:
    the candidates within the radius, rounded up to a multiple of ``k_min``, clamped to [k_min, K].
    """
    with torch.no_grad():
        cand = torch.gather(uv.float(), 1, idx.reshape(idx.shape[0], -1, 1).expand(-1, -1, 2)).view(*idx.shape, 2)
        d2 = ((cand - queries.to(cand.dtype).unsqueeze(1)) ** 2).sum(-1)  # (B, n, K)
        inside = (valid & (d2 <= radius2.view(-1, 1, 1))).sum(-1).amax(0)  # (n,)
        levels = torch.div(inside + k_min - 1, k_min, rounding_mode="floor") * k_min
        return levels.clamp(k_min, K)


class _Timer:
    """Accumulates wall time per stage into a dict (synchronizing CUDA around each stage)."""

    def __init__(self, sink: dict | None, device: torch.device):
        self.sink = sink
        self.cuda = device.type == "cuda"

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.sink is None:
            yield
            return
        if self.cuda:
            torch.cuda.synchronize()
        t0 = STAGE_CLOCK()
        yield
        if self.cuda:
            torch.cuda.synchronize()
        self.sink[name] = self.sink.get(name, 0.0) + STAGE_CLOCK() - t0


class PointWeave(nn.Module):
    """The PointWeave network. ``PointWeave("cpu")`` or ``PointWeave(get_preset("paper"))``."""

    def __init__(self, cfg: ModelConfig | str = "paper"):
        super().__init__()
        if isinstance(cfg, str):
            cfg = get_preset(cfg)
        self.cfg = cfg
        C, R = cfg.point_dim, cfg.rank
        self.backbone = DepthBackbone(cfg.backbone, C, cfg.stride)
        self.point_heads = PointHeads(C, R)
        self.attention = RayPointAttention(cfg.attention, C, R)
        self.decoder = NAFDecoder(cfg.decoder, C + NUM_CUES, 5 * cfg.context_views_for_retrieval)

    # ------------------------------------------------------------------ introspection
    def parameter_counts(self) -> dict[str, int]:
        parts = {"backbone": self.backbone, "point heads": self.point_heads, "attention": self.attention,
                 "decoder": self.decoder}
        counts = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
        counts["total"] = sum(counts.values())
        return counts

    # ------------------------------------------------------------------ §3.1
    def encode(self, context: Views) -> PointSet:
        """Context views (normalized frame) -> :class:`PointSet`. Runs once per scene.

        ``context.images`` ``(B, V, 3, H, W)`` with V ≥ 2 and H, W multiples of the stride;
        ``context.cameras`` batch ``(B, V)``; ``context.near/far`` ``(B, V)``.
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
        out = self.backbone(images, cams, near, far)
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
        # the adaptive point budget (issue #7): inference only unless the budget says in_training
        return apply_budget(points, self.cfg.point_budget, stride=s, training=self.training)

    # ------------------------------------------------------------------ §3.2–3.3
    def render(
        self,
        points: PointSet,
        target_cameras: Cameras,
        K: int | None = None,
        chunk: int | None = None,
        timings: dict | None = None,
        knn_backend: str = "auto",
        retrieval: bool = True,
        k_min: int | None = None,
        k_radius: float = 1.8,
    ) -> RenderOutput:
        """Render target cameras from a point set.

        Args:
            points: from :meth:`encode`.
            target_cameras: batch ``(B, T)`` (or ``(B,)`` for T = 1), in the same normalized frame;
                their ``height``/``width`` set the output size.
            K: candidates per ray (default: the preset's, 20); any K ≥ 1 works at render time.
            chunk: target pixels per chunk of the per-pixel stages (default: the preset's; at
                least 16). The result does not depend on it, bit for bit.
            timings: if given, wall seconds per stage ("knn", "attention", "retrieval", "decoder")
                are added to it.
            knn_backend: ``"auto"`` (cKDTree on CPU, torch on GPU), ``"kdtree"`` or ``"torch"``.
            retrieval: False switches context retrieval off (the paper's Table 6b ablation): W is
                all zeros, so the decoder sees only the point features and cues.
            k_min: adaptive K per pixel (issue #7). None: the preset's (``cfg.knn_k_min``); 0, or
                k_min ≥ K: every pixel attends over K candidates. Otherwise a pixel attends over
                the candidates that project within ``k_radius`` context-grid cells of it
                (``k_radius · stride`` pixels, scaled by the target/context focal ratio), rounded
                up to a multiple of ``k_min`` and clamped to [k_min, K]: where the point budget
                thinned the points (flat regions), fewer candidates fall in that radius, and the
                attention, the render's largest cost, shrinks with them. Pixels are grouped by
                their K, so each group runs at its size.
            k_radius: the adaptive-K radius in context lifting-grid cells; 1.8 holds ≈ 20 points
                of two views at the full stride-4 density (2 · π · 1.8² ≈ 20).
        """
        cfg = self.cfg
        K = int(K or cfg.knn_k)
        if chunk is None:
            chunk = cfg.render_chunk_gpu if points.device.type == "cuda" else cfg.render_chunk
        chunk = max(16, int(chunk))  # >= 16 rows keeps BLAS on one code path
        if K < 1:
            raise PointWeaveError(f"K and chunk must be >= 1, got K={K}, chunk={chunk}")
        k_min = cfg.knn_k_min if k_min is None else k_min
        if k_min is not None and not (int(k_min) >= 0 and k_radius > 0):
            raise PointWeaveError(f"adaptive K needs k_min >= 0 and k_radius > 0, got k_min={k_min}, "
                                  f"k_radius={k_radius}")
        if k_min is not None and not 1 <= int(k_min) < K:
            k_min = None  # 0 or >= K: a fixed K
        cams = target_cameras
        if cams.K.ndim == 3:
            cams = cams.reshape(cams.K.shape[0], 1)
        B, T = cams.batch_shape
        if B != points.batch_size:
            raise PointWeaveError(f"{B} target camera batches for a point set of batch {points.batch_size}")
        dev = points.device
        cams = cams.to(device=dev)
        H, W = cams.height, cams.width
        C, R, M = cfg.point_dim, cfg.rank, points.num_points
        timer = _Timer(timings, dev)
        eps = cfg.attention.depth_eps

        # [b_j; A_j^T] per point for the aggregation (see attention.aggregate_values)
        table = torch.cat([points.base.float().unsqueeze(1), points.mats.float().permute(0, 3, 1, 2)], dim=1)
        table = table.transpose(0, 1).reshape(R + 1, B * M, C)
        table = torch.cat([table, table.new_zeros(R + 1, K, C)], dim=1)  # K zero rows for masked slots
        log_depths = torch.log(points.depths.float().clamp_min(1e-12)).unsqueeze(2)
        views = retrieval_views(points.num_views, cfg.context_views_for_retrieval)
        pix = pixel_grid(H, W, device=dev, dtype=torch.float32).reshape(-1, 2)
        N = H * W

        images, depths, masses, ents, gaps, perps, feats, ctxs, counts = ([] for _ in range(9))
        for ti in range(T):
            cam = cams[:, ti]  # batch (B,)
            with timer("knn"), torch.no_grad():
                uv, z = cam.project(points.positions.detach().float())
                in_front = z > eps
                index = [ProjectedPointIndex(uv[b], in_front[b], backend=knn_backend, workers=torch.get_num_threads())
                         for b in range(B)]
            origins, dirs = cam.rays()
            origins = origins.reshape(B, N, 3).float()
            dirs = dirs.reshape(B, N, 3).float()
            ex, ey = ray_frame(dirs, cam.w2c.float())
            if k_min is not None:
                radius2 = _adaptive_radius2(cam, points.cameras, cfg.stride, k_radius)  # (B,)
            parts: dict[str, list[Tensor]] = {k: [] for k in ("z", "cues", "w", "depth", "count", "slots")}
            for s0, s1 in _chunks(N, chunk):
                with timer("knn"):
                    found = [ix.query(pix[s0:s1], K) for ix in index]
                    idx = torch.stack([f[0] for f in found])  # (B, n, K)
                    valid = torch.stack([f[1] for f in found])
                with timer("attention"):
                    rays_ = (origins[:, s0:s1], dirs[:, s0:s1], ex[:, s0:s1], ey[:, s0:s1])
                    if k_min is None:
                        res = self.attention(*rays_, idx, valid, points.positions, points.dirs, table)
                    else:
                        levels = _k_levels(uv, idx, valid, pix[s0:s1], radius2, int(k_min), K)
                        res = self._attend_grouped(rays_, idx, valid, levels, points, table)
                        parts["slots"].append(levels)
                with timer("retrieval"):
                    x = origins[:, s0:s1] + res.depth.unsqueeze(-1) * dirs[:, s0:s1]  # x_i = o_i + d̂_i d_i
                    wmap = retrieve_context(x, points.images, points.cameras, log_depths, views,
                                            clip=cfg.decoder.occlusion_clip)
                    if not retrieval:
                        wmap = torch.zeros_like(wmap)
                parts["z"].append(res.z)
                parts["cues"].append(torch.stack([res.depth, res.mass, res.entropy, res.gap, res.perp], -1))
                parts["w"].append(wmap)
                parts["count"].append(res.count)
            z = torch.cat(parts["z"], 1).reshape(B, H, W, C).permute(0, 3, 1, 2)
            cues = torch.cat(parts["cues"], 1).reshape(B, H, W, NUM_CUES).permute(0, 3, 1, 2)
            wmap = torch.cat(parts["w"], 1).reshape(B, H, W, -1).permute(0, 3, 1, 2)
            count = torch.cat(parts["count"], 1).reshape(B, H, W)
            with timer("decoder"):
                # Z̃ = [Z, cues]; the depth cue enters as log d̂ (bounded, a shift under rescaling)
                # the entropy over K + 1 slots grows like log(K + 1): the decoder sees it rescaled to the
                # preset's K (an identity at that K), so K stays a render-time dial. Measured on fern / fox
                # (3 triplets, 256², shipped weights): raw entropy at K = 10 lost 1.2 / 2.2 dB against
                # K = 20, rescaled 0.0 / 0.2 dB
                entropy = cues[:, 2:3]
                if k_min is not None:  # per pixel: the K each pixel attended over
                    slots = torch.cat(parts["slots"]).reshape(1, 1, H, W)
                    entropy = entropy * torch.where(slots == cfg.knn_k, 1.0,
                                                    math.log(cfg.knn_k + 1) / torch.log(slots.float() + 1))
                elif K != cfg.knn_k:
                    entropy = entropy * (math.log(cfg.knn_k + 1) / math.log(K + 1))
                dec_cues = torch.cat([torch.log(cues[:, :1].clamp_min(1e-6)), cues[:, 1:2], entropy, cues[:, 3:]],
                                     dim=1)
                rgb = self.decoder(torch.cat([z, dec_cues], dim=1), wmap)
            images.append(rgb)
            depths.append(cues[:, 0])
            masses.append(cues[:, 1])
            ents.append(cues[:, 2])
            gaps.append(cues[:, 3])
            perps.append(cues[:, 4])
            feats.append(z)
            ctxs.append(wmap)
            counts.append(count)
        st = lambda xs: torch.stack(xs, dim=1)
        return RenderOutput(image=st(images), depth=st(depths), mass=st(masses), entropy=st(ents), gap=st(gaps),
                            perp=st(perps), features=st(feats), context=st(ctxs), count=st(counts))

    def _attend_grouped(self, rays_: tuple[Tensor, ...], idx: Tensor, valid: Tensor, levels: Tensor,
                        points: PointSet, table: Tensor) -> AttentionResult:
        """The attention with pixel i over its first ``levels[i]`` candidates; one call per distinct level.

        ``idx``/``valid`` ``(B, n, K)`` sorted nearest first, ``levels`` ``(n,)``. Returns the fields
        the renderer uses (z, depth, mass, entropy, gap, perp, count), ``(B, n, ...)``; alpha is not kept.
        """
        B, n, _ = idx.shape
        out: dict[str, Tensor] = {}
        for level in torch.unique(levels).tolist():
            rows = torch.nonzero(levels == level).squeeze(-1)
            res = self.attention(*(r.index_select(1, rows) for r in rays_), idx[:, rows, :level],
                                 valid[:, rows, :level], points.positions, points.dirs, table)
            for name in ("z", "depth", "mass", "entropy", "gap", "perp", "count"):
                value = getattr(res, name)
                if name not in out:
                    out[name] = value.new_zeros(B, n, *value.shape[2:])
                out[name][:, rows] = value
        empty = idx.new_zeros(B, n, 0)
        return AttentionResult(alpha=empty.float(), alpha_bg=out["mass"].new_zeros(B, n), **out)

    def forward(self, context: Views, target_cameras: Cameras, K: int | None = None,
                chunk: int | None = None) -> tuple[PointSet, RenderOutput]:
        """encode + render, for training."""
        points = self.encode(context)
        return points, self.render(points, target_cameras, K=K, chunk=chunk)
