"""The render's stages (§3.2–3.3), in the paper's order: project → knn → attention → retrieval → cues → decode.

Per target camera :func:`project` builds the rays and the projected-point index once; then per chunk of
pixels :func:`find_neighbours` (N_i), :func:`attend` (eq. 1–2: z_i and the per-ray cue values) and
:func:`retrieve` (x_i = o_i + d̂_i d_i and the context colours W); the chunks are joined into frame
maps (:class:`RayFeatures` → :class:`Cues`) and :func:`decode` turns [Z, cues] and W into RGB.
``PointWeave.render`` is the loop around them. Each stage is a plain function of typed values, so a
faster kernel can replace one stage and be checked against it.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor

from ..cameras import Cameras
from ..options import RenderPlan
from . import fused, kernels
from .attention import AttentionResult, RayPointAttention, ray_frame
from .decoder import NAFDecoder
from .knn import ProjectedPointIndex
from .points import PointSet
from .retrieval import retrieve_context
from .tiled_decode import decode_fast, decode_tiled

__all__ = ["TargetRays", "Neighbours", "RayFeatures", "Cues", "StageTimer", "point_table", "project",
           "find_neighbours", "attend", "retrieve", "entropy_scale", "decode", "pixel_chunks", "k_levels",
           "adaptive_radius2", "NUM_CUES", "TILED_DECODE_PIXELS"]

NUM_CUES = 5  # depth, point-attention mass, entropy, top-2 gap, perpendicular distance


class StageTimer:
    """Adds the seconds of each stage to ``sink[name]`` (synchronizing CUDA around each stage); no-op without a sink."""

    def __init__(self, sink: dict | None, device: torch.device, clock=time.perf_counter):
        self.sink = sink
        self.cuda = device.type == "cuda"
        self.clock = clock

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.sink is None:
            yield
            return
        if self.cuda:
            torch.cuda.synchronize()
        t0 = self.clock()
        yield
        if self.cuda:
            torch.cuda.synchronize()
        self.sink[name] = self.sink.get(name, 0.0) + self.clock() - t0


def pixel_chunks(n: int, chunk: int, min_tail: int = 16) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` covering ``range(n)``; a tail shorter than ``min_tail`` joins the previous
    chunk (BLAS takes other code paths for a handful of rows, and the result must not depend on
    the chunking)."""
    bounds = [(s, min(n, s + chunk)) for s in range(0, n, chunk)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < min_tail:
        (a, _), (_, b) = bounds[-2], bounds[-1]
        bounds[-2:] = [(a, b)]
    return bounds


_table_cache: tuple | None = None


def point_table(points: PointSet, K: int) -> Tensor:
    """``(R + 1, B·M + K, C)``: [b_j; A_jᵀ] per point for the aggregation (see ``attention.weave``), then K zero
    rows for the masked slots.

    Without autograd the last point set's table is kept (by a weak reference to the point set, never by an
    address) and served again while its features are unchanged: a fly-through renders every frame from one
    point set, and the fused kernel's point-major copy of the table (:func:`.fused._point_major`) is then
    made once, not per frame (both together were ~9 ms of a 256² frame). Inference tensors carry no version
    counter: a point set changed in place under ``torch.inference_mode`` needs a new PointSet (``replace``)."""
    global _table_cache
    grad = torch.is_grad_enabled() and (points.base.requires_grad or points.mats.requires_grad)
    key = None
    if not grad:
        key = (K, *(None if t.is_inference() else t._version for t in (points.base, points.mats)))
        if _table_cache is not None and _table_cache[0]() is points and _table_cache[1] == key:
            return _table_cache[2]
    table = _build_table(points, K)
    if key is not None:
        _table_cache = (weakref.ref(points), key, table)
    return table


def _build_table(points: PointSet, K: int) -> Tensor:
    B, M, C = points.base.shape
    R = points.mats.shape[-1]
    table = torch.cat([points.base.float().unsqueeze(1), points.mats.float().permute(0, 3, 1, 2)], dim=1)
    table = table.transpose(0, 1).reshape(R + 1, B * M, C)
    return torch.cat([table, table.new_zeros(R + 1, K, C)], dim=1)


def adaptive_radius2(target: Cameras, context: Cameras, stride: int, k_radius: float) -> Tensor:
    """``(B,)`` squared adaptive-K radius in target pixels: ``k_radius`` lifting cells of the context views,
    scaled by the focal ratio (a target camera that zooms in sees the context grid's cells larger)."""
    def focal(K: Tensor) -> Tensor:
        return torch.sqrt((K[..., 0, 0] * K[..., 1, 1]).abs().float())

    ratio = focal(target.K) / focal(context.K).mean(-1)
    return (k_radius * stride * ratio) ** 2


def k_levels(uv: Tensor, idx: Tensor, valid: Tensor, queries: Tensor, radius2: Tensor, k_min: int, K: int) -> Tensor:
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


# ---------------------------------------------------------------------------------------------- project
@dataclass
class TargetRays:
    """One target camera's rays and the point set projected into it (stage ``project``); N = H·W pixels, row-major.

    Attributes:
        origins, dirs: ``(B, N, 3)`` o_i and the unit d_i. ex, ey: ``(B, N, 3)`` the ray frame's axes.
        uv: ``(B, M, 2)`` every point's pixel position in the target. index: per batch element, the
            projected-point index over ``uv`` of the points in front of the camera.
        radius2: ``(B,)`` squared adaptive-K radius in target pixels, or None for a fixed K.
    """

    origins: Tensor
    dirs: Tensor
    ex: Tensor
    ey: Tensor
    uv: Tensor
    index: list[ProjectedPointIndex]
    radius2: Tensor | None

    def rays(self, s0: int, s1: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(origins, dirs, ex, ey)`` of pixels ``s0:s1``, each ``(B, n, 3)``."""
        return self.origins[:, s0:s1], self.dirs[:, s0:s1], self.ex[:, s0:s1], self.ey[:, s0:s1]


def project(points: PointSet, cam: Cameras, plan: RenderPlan, stride: int, depth_eps: float,
            timer: StageTimer) -> TargetRays:
    """Project the points into target ``cam`` (batch ``(B,)``) and index them; the rays and their frames."""
    B = points.batch_size
    N = cam.height * cam.width
    with timer("knn"), torch.no_grad():
        uv, z = cam.project(points.positions.detach().float())
        in_front = z > depth_eps
        index = [ProjectedPointIndex(uv[b], in_front[b], backend=plan.knn_backend, workers=torch.get_num_threads(),
                                     extent=(0.0, 0.0, float(cam.width), float(cam.height)))
                 for b in range(B)]
    origins, dirs = cam.rays()
    origins = origins.reshape(B, N, 3).float()
    dirs = dirs.reshape(B, N, 3).float()
    ex, ey = ray_frame(dirs, cam.w2c.float())
    radius2 = adaptive_radius2(cam, points.cameras, stride, plan.k_radius) if plan.adaptive else None
    return TargetRays(origins=origins, dirs=dirs, ex=ex, ey=ey, uv=uv, index=index, radius2=radius2)


# ---------------------------------------------------------------------------------------------- knn
@dataclass
class Neighbours:
    """N_i for a chunk of n pixels: ``idx`` ``(B, n, K)`` long point indices, nearest first; ``valid`` ``(B, n, K)``
    bool (False: fewer than K points in front of the camera); ``queries`` ``(n, 2)`` the pixel centres."""

    idx: Tensor
    valid: Tensor
    queries: Tensor


def find_neighbours(target: TargetRays, queries: Tensor, K: int) -> Neighbours:
    """The K nearest projected points of each pixel centre ``queries`` ``(n, 2)``, per batch element."""
    found = [ix.query(queries, K) for ix in target.index]
    return Neighbours(idx=torch.stack([f[0] for f in found]), valid=torch.stack([f[1] for f in found]),
                      queries=queries)


# ---------------------------------------------------------------------------------------------- attention
@dataclass
class RayFeatures:
    """The attention's per-ray outputs, ``(B, n, ...)`` for n rays (a chunk, or a whole frame once joined).

    Attributes:
        z: ``(B, n, C)`` z_i (eq. 2). depth: ``(B, n)`` d̂_i. mass: ``(B, n)`` Σ_j α_ij. entropy: ``(B, n)``
            over the candidates and the background. gap: ``(B, n)`` α_(1) − α_(2). perp: ``(B, n)`` the
            heaviest point's distance to the ray. count: ``(B, n)`` valid candidates.
        slots: ``(n,)`` long, the K each pixel attended over (adaptive K), or None (all K).
        context: ``(B, n, 5·V_c)`` W when the fused CPU kernel computed it with the attention (see
            :func:`attend`), else None (:func:`retrieve` computes it).
    """

    z: Tensor
    depth: Tensor
    mass: Tensor
    entropy: Tensor
    gap: Tensor
    perp: Tensor
    count: Tensor
    slots: Tensor | None = None
    context: Tensor | None = None

    @classmethod
    def from_attention(cls, res: AttentionResult, slots: Tensor | None = None,
                       context: Tensor | None = None) -> RayFeatures:
        return cls(z=res.z, depth=res.depth, mass=res.mass, entropy=res.entropy, gap=res.gap, perp=res.perp,
                   count=res.count, slots=slots, context=context)


class FrameRays:
    """A frame's :class:`RayFeatures` and W written chunk by chunk into whole-frame tensors.

    Joining a list of chunks at the end (as the render did) holds every field twice (the chunks and their
    concatenation): at 1920×1080 that transient was z 265 MB + W 83 MB on top of the decoder's own
    buffers. Here each chunk is copied into its slice as it comes and then dropped (the same values, bit
    for bit). ``slots`` (adaptive K) runs along the pixels only and is concatenated.
    """

    def __init__(self, n: int):
        self.n = n
        self.fields: dict[str, Tensor] = {}
        self.slots: list[Tensor] = []
        self.wmap: Tensor | None = None

    def _slot(self, like: Tensor) -> Tensor:
        return torch.empty((like.shape[0], self.n, *like.shape[2:]), dtype=like.dtype, device=like.device)

    def put(self, part: RayFeatures, wmap: Tensor, s0: int, s1: int) -> None:
        """Chunk ``s0:s1``'s features and its W ``(B, s1 - s0, 5·V_c)``."""
        for f in fields(RayFeatures):
            if f.name in ("slots", "context"):
                continue
            value = getattr(part, f.name)
            if f.name not in self.fields:
                self.fields[f.name] = self._slot(value)
            self.fields[f.name][:, s0:s1] = value
        if part.slots is not None:
            self.slots.append(part.slots)
        if self.wmap is None:
            self.wmap = self._slot(wmap)
        self.wmap[:, s0:s1] = wmap

    def result(self) -> tuple[RayFeatures, Tensor]:
        """The whole frame's features and W ``(B, n, 5·V_c)``."""
        slots = torch.cat(self.slots) if self.slots else None
        return RayFeatures(**self.fields, slots=slots), self.wmap


def attend(attention: RayPointAttention, points: PointSet, table: Tensor, target: TargetRays, near: Neighbours,
           s0: int, s1: int, plan: RenderPlan, retrieval: dict | None = None) -> RayFeatures:
    """Ray-to-point attention for pixels ``s0:s1``; under adaptive K, each pixel over its first ``k_levels``.

    On the CPU without autograd the fused kernel (:mod:`.fused`) replaces ``attention``; given ``retrieval``
    (the keyword arguments of ``retrieve_context`` but x) it also returns W in ``context`` (fixed K only).
    """
    rays = target.rays(s0, s1)
    if not plan.adaptive:
        if fused.usable(attention, points.positions, table, *rays, K=near.idx.shape[-1]):
            res, wmap = fused.fused_attention(attention, *rays, near.idx, near.valid, points.positions, points.dirs,
                                              table, retrieval=retrieval)
            return RayFeatures.from_attention(res, context=wmap)
        res = attention(*rays, near.idx, near.valid, points.positions, points.dirs, table)
        return RayFeatures.from_attention(res)
    levels = k_levels(target.uv, near.idx, near.valid, near.queries, target.radius2, plan.k_min, plan.K)
    return _attend_grouped(attention, rays, near, levels, points, table)


def _attention(attention: RayPointAttention, rays: tuple[Tensor, ...], idx: Tensor, valid: Tensor, points: PointSet,
               table: Tensor) -> AttentionResult:
    """``attention(...)``, or the fused CPU kernel where it applies (the same values to 1e-5)."""
    if fused.usable(attention, points.positions, table, *rays, K=idx.shape[-1]):
        return fused.fused_attention(attention, *rays, idx, valid, points.positions, points.dirs, table)[0]
    return attention(*rays, idx, valid, points.positions, points.dirs, table)


def _attend_grouped(attention: RayPointAttention, rays: tuple[Tensor, ...], near: Neighbours, levels: Tensor,
                    points: PointSet, table: Tensor) -> RayFeatures:
    """The attention with pixel i over its first ``levels[i]`` candidates; one call per distinct level.

    ``near`` ``(B, n, K)`` sorted nearest first, ``levels`` ``(n,)``.
    """
    B, n, _ = near.idx.shape
    out: dict[str, Tensor] = {}
    for level in torch.unique(levels).tolist():
        rows = torch.nonzero(levels == level).squeeze(-1)
        res = _attention(attention, tuple(r.index_select(1, rows) for r in rays), near.idx[:, rows, :level],
                         near.valid[:, rows, :level], points, table)
        for name in ("z", "depth", "mass", "entropy", "gap", "perp", "count"):
            value = getattr(res, name)
            if name not in out:
                out[name] = value.new_zeros(B, n, *value.shape[2:])
            out[name][:, rows] = value
    return RayFeatures(**out, slots=levels)


# ---------------------------------------------------------------------------------------------- retrieval
def retrieve(points: PointSet, target: TargetRays, feats: RayFeatures, s0: int, s1: int, log_depths: Tensor,
             views: list[int], clip: float, enabled: bool, ramp: float = 0.0) -> Tensor:
    """W for pixels ``s0:s1``: ``(B, n, 5·V_c)`` colours, validity and occlusion of x_i = o_i + d̂_i d_i in the
    retrieval views (§3.3); all zeros when retrieval is off (``log_depths`` ``(B, V, 1, H, W)``). W that the
    fused kernel already computed with the attention (``feats.context``) is returned as it is."""
    if feats.context is not None:
        return feats.context if enabled else torch.zeros_like(feats.context)
    x = target.origins[:, s0:s1] + feats.depth.unsqueeze(-1) * target.dirs[:, s0:s1]  # x_i = o_i + d̂_i d_i
    wmap = retrieve_context(x, points.images, points.cameras, log_depths, views, clip=clip, ramp=ramp)
    return wmap if enabled else torch.zeros_like(wmap)


# ---------------------------------------------------------------------------------------------- cues
@dataclass
class Cues:
    """The five reliability cues of §3.3 as ``(B, H, W)`` maps, raw (as ``render`` returns them).

    depth: d̂. mass: Σ_j α_ij. entropy: of the attention over K + 1 slots. gap: top-2 point weight gap.
    perp: the heaviest point's perpendicular distance to the ray.
    """

    depth: Tensor
    mass: Tensor
    entropy: Tensor
    gap: Tensor
    perp: Tensor

    @classmethod
    def from_rays(cls, feats: RayFeatures, height: int, width: int) -> Cues:
        B = feats.depth.shape[0]
        return cls(**{name: getattr(feats, name).reshape(B, height, width)
                      for name in ("depth", "mass", "entropy", "gap", "perp")})

    def decoder_input(self, entropy_scale: Tensor | float | None) -> Tensor:
        """``(B, 5, H, W)``: [log d̂, mass, entropy · scale, gap, perp], the cue channels of Z̃ = [Z, cues].

        The depth enters as log d̂ (bounded, a shift under rescaling); ``entropy_scale`` from
        :func:`entropy_scale` (None: unscaled).
        """
        entropy = self.entropy.unsqueeze(1)
        if entropy_scale is not None:
            entropy = entropy * entropy_scale
        return torch.cat([torch.log(self.depth.unsqueeze(1).clamp_min(1e-6)), self.mass.unsqueeze(1), entropy,
                          self.gap.unsqueeze(1), self.perp.unsqueeze(1)], dim=1)


def entropy_scale(plan: RenderPlan, slots: Tensor | None, height: int, width: int) -> Tensor | float | None:
    """The factor that brings the entropy cue to the trained K: ``(1, 1, H, W)`` per pixel under adaptive K, a
    number for another fixed K, None (no change) at the trained K.

    The entropy over K + 1 slots grows like log(K + 1): the decoder sees it rescaled to the trained K (an
    identity at that K), so K stays a render-time dial (docs/results.md, "Why the defaults").
    """
    k0 = plan.trained_k
    if slots is not None:  # per pixel: the K each pixel attended over
        slots = slots.reshape(1, 1, height, width)
        return torch.where(slots == k0, 1.0, math.log(k0 + 1) / torch.log(slots.float() + 1))
    if plan.K != k0:
        return math.log(k0 + 1) / math.log(plan.K + 1)
    return None


# ---------------------------------------------------------------------------------------------- decode
TILED_DECODE_PIXELS = 1 << 19  # frames above this decode in tiles (bounded memory: 1080p within 1.5 GB)



def decode(decoder: NAFDecoder, z: Tensor, cues: Tensor, wmap: Tensor, precision: str = "float32",
           border: int = 0) -> Tensor:
    """φ_Z([Z, cues]) + φ_W(W) → NAFNet → RGB ``(B, 3, H, W)`` float32; z ``(B, C, H, W)``, cues ``(B, 5, H, W)``
    from :meth:`Cues.decoder_input`, wmap ``(B, 5·V_c, H, W)``; ``precision`` ``"bfloat16"``: under autocast;
    ``border``: pixels of edge-replicated input round the frame, cropped off the output
    (:attr:`RenderOptions.decoder_border <pointweave.options.RenderOptions>`; not for tiled frames).

    Without autograd on the CPU: :mod:`.tiled_decode`'s channels-last path, in tiles above
    ``TILED_DECODE_PIXELS`` (the same function to 1e-5; the module forward stays the training path)."""
    H, W = z.shape[-2:]
    fast = not torch.is_grad_enabled() and z.device.type == "cpu" and kernels.enabled()
    tiled = fast and H * W > TILED_DECODE_PIXELS
    if tiled:
        border = 0  # the tiles bound memory; a padded copy of the inputs would not
    if border and not fast:
        z, cues, wmap = (F.pad(t, (border,) * 4, mode="replicate") for t in (z, cues, wmap))
    with torch.autocast(z.device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16"):
        if tiled:
            rgb = decode_tiled(decoder, z, wmap, cues=cues)
        elif fast:  # pads and joins the maps itself, in one channels-last copy
            rgb = decode_fast(decoder, z, wmap, cues=cues, border=border)
        else:
            rgb = decoder(torch.cat([z, cues], dim=1), wmap)
    rgb = rgb.float()
    return rgb[..., border:border + H, border:border + W].contiguous() if border else rgb
