"""§3.1 backbone: a DepthSplat-style multi-view depth network, learned from scratch.

anchors.md §3 (DepthSplat ``MultiViewUniMatch``) without the pretrained monocular ViT:

1. a UniMatch CNN gives features at 1/2 and 1/4 resolution;
2. a multi-view transformer (Swin-style windows, self-attention then cross-attention to the
   other views, shifted windows on odd layers) refines the 1/4 features;
3. a plane-sweep cost volume over D candidates uniform in log depth (ReSplat) or inverse
   depth (DepthSplat) between each view's own near and far: the correlation of a view's
   features with each other view's features warped at every candidate depth, averaged over
   the other views (for V > 3 only the ``local_mv_match`` = 2 nearest cameras);
4. a 2D U-Net regressor (attention across the views at its lowest level) and a head give a
   softmax over D (``match_prob``) and the soft-argmax depth;
5. a DPT-style upsampler predicts a residual to full-resolution depth;
6. a small head gives each stride-4 cell its point feature q_j ∈ R^C.

Depths are handled through τ ∈ [0, 1], the candidate coordinate: τ = 0 at ``near`` and 1 at
``far``, affine in log depth (or inverse depth). Soft-argmax in τ equals soft-argmax in that
domain, and every network input/output in τ is independent of the scene's scale.

Shapes: B batch, V views, F feature channels, D candidates, (h, w) = (H/4, W/4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..cameras import Cameras, camera_centers, pixel_grid
from ..presets import BackboneConfig

__all__ = ["DepthBackbone", "BackboneOutput", "depth_from_tau", "tau_from_depth", "neighbor_views"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- depth coordinates
def depth_from_tau(tau: Tensor, near: Tensor, far: Tensor, mode: str) -> Tensor:
    """Candidate coordinate τ ∈ [0, 1] -> z-depth; ``near``/``far`` broadcast against ``tau``."""
    tau = tau.float()
    near = near.float()
    far = far.float()
    if mode == "log":
        # log z = log near + τ (log far − log near)   (ReSplat's log-depth sampling)
        ln, lf = torch.log(near), torch.log(far)
        return torch.exp(ln + tau * (lf - ln))
    if mode == "inverse":
        # 1/z = 1/near + τ (1/far − 1/near)           (DepthSplat's inverse-depth sampling)
        inv = 1.0 / near + tau * (1.0 / far - 1.0 / near)
        return 1.0 / inv
    raise ValueError(f"unknown depth sampling {mode!r}")


def tau_from_depth(depth: Tensor, near: Tensor, far: Tensor, mode: str) -> Tensor:
    """Inverse of :func:`depth_from_tau` (not clamped)."""
    depth = depth.float().clamp_min(1e-30)
    if mode == "log":
        ln, lf = torch.log(near.float()), torch.log(far.float())
        return (torch.log(depth) - ln) / (lf - ln)
    if mode == "inverse":
        inv_n, inv_f = 1.0 / near.float(), 1.0 / far.float()
        return (1.0 / depth - inv_n) / (inv_f - inv_n)
    raise ValueError(f"unknown depth sampling {mode!r}")


def neighbor_views(cameras: Cameras, local_mv_match: int) -> Tensor:
    """For each view, the other views it matches against: ``(B, V, N)`` long.

    All the others when V ≤ local_mv_match + 1; otherwise the ``local_mv_match`` nearest
    camera centres (DepthSplat ``nn_matrix``), ties broken by view index.
    """
    centers = camera_centers(cameras.w2c.double())  # (B, V, 3)
    B, V = centers.shape[:2]
    n = min(V - 1, max(1, local_mv_match))
    dist = torch.cdist(centers, centers)  # (B, V, V)
    eye = torch.eye(V, dtype=torch.bool, device=dist.device)
    dist = dist.masked_fill(eye, float("inf"))
    order = torch.sort(dist, dim=-1, stable=True).indices
    return order[..., :n]


# ----------------------------------------------------------------------------- CNN (UniMatch)
class ResidualBlock(nn.Module):
    """UniMatch residual block: 2 × (conv3x3 → InstanceNorm → ReLU) with a 1x1 shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm1 = nn.InstanceNorm2d(cout)
        self.norm2 = nn.InstanceNorm2d(cout)
        self.shortcut = None
        if stride != 1 or cin != cout:
            # no bias before a norm: it would be cancelled (a parameter with a zero gradient)
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.InstanceNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.shortcut is not None:
            x = self.shortcut(x)
        return F.relu(x + y)


class CNNEncoder(nn.Module):
    """conv7x7/2 → layer1 (1/2) → layer2 (1/2) → layer3 (1/4) → conv1x1 to F (anchors.md §3.3)."""

    def __init__(self, channels: tuple[int, int, int], out_channels: int):
        super().__init__()
        c0, c1, c2 = channels
        self.conv1 = nn.Conv2d(3, c0, 7, stride=2, padding=3, bias=False)
        self.norm1 = nn.InstanceNorm2d(c0)
        self.layer1 = nn.Sequential(ResidualBlock(c0, c0), ResidualBlock(c0, c0))
        self.layer2 = nn.Sequential(ResidualBlock(c0, c1), ResidualBlock(c1, c1))
        self.layer3 = nn.Sequential(ResidualBlock(c1, c2, stride=2), ResidualBlock(c2, c2))
        self.conv2 = nn.Conv2d(c2, out_channels, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(N, 3, H, W)`` -> (1/2-res features ``(N, c1, H/2, W/2)``, 1/4-res ``(N, F, H/4, W/4)``)."""
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer1(x)
        half = self.layer2(x)
        quarter = self.conv2(self.layer3(half))
        return half, quarter


# ----------------------------------------------------------------------------- multi-view transformer
def sine_position_embedding(h: int, w: int, channels: int, device, dtype) -> Tensor:
    """DETR/GMFlow ``PositionEmbeddingSine`` (normalize=True, scale 2π, T = 10000): ``(channels, h, w)``.

    The first half of the channels encodes y, the second x; within each half even channels
    are sines and odd channels cosines of ``pos / T^(2⌊i/2⌋/n)``.
    """
    npf = channels // 2
    y = (torch.arange(h, device=device, dtype=torch.float32) + 1) / (h + 1e-6) * 2 * math.pi
    x = (torch.arange(w, device=device, dtype=torch.float32) + 1) / (w + 1e-6) * 2 * math.pi
    i = torch.arange(npf, device=device, dtype=torch.float32)
    dim_t = 10000.0 ** (2 * torch.div(i, 2, rounding_mode="floor") / max(npf, 1))
    even = (i.long() % 2 == 0)

    def enc(pos: Tensor) -> Tensor:  # (n,) -> (n, npf)
        a = pos[:, None] / dim_t
        return torch.where(even, a.sin(), a.cos())

    ey = enc(y)[:, None, :].expand(h, w, npf)
    ex = enc(x)[None, :, :].expand(h, w, npf)
    pe = torch.cat([ey, ex], dim=-1)
    if pe.shape[-1] < channels:
        pe = F.pad(pe, (0, channels - pe.shape[-1]))
    return pe.permute(2, 0, 1).to(dtype)


class AttentionLayer(nn.Module):
    """DepthSplat transformer layer: bias-free q/k/v/merge, single head, post-norm message.

    ``message = LN(merge(attn(x, kv)))``; with ``ffn``: ``message = LN(FFN([x, message]))``.
    Returns ``x + message``.
    """

    def __init__(self, dim: int, ffn: bool, expansion: int):
        super().__init__()
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = None
        if ffn:
            self.ffn = nn.Sequential(nn.Linear(2 * dim, 2 * dim * expansion, bias=False), nn.GELU(),
                                     nn.Linear(2 * dim * expansion, dim, bias=False))
            self.norm2 = nn.LayerNorm(dim)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, x: Tensor, kv: Tensor, mask: Tensor | None) -> Tensor:
        """x ``(N, T, F)`` or ``(N, W, T, F)``, kv ``(N, [W,] S, F)``, mask additive, broadcastable to
        ``(N, [W,] T, S)``, or None. A 4-D call treats W (e.g. the windows) like attention heads."""
        q, k, v = self.q(x), self.k(kv), self.v(kv)
        three_d = q.ndim == 3
        if three_d:  # 4-D inputs take PyTorch's fused CPU attention; 3-D ones its unfused "math" path, which
            # materializes T x S scores, and with a mask also spent ~40 % of the encode in isneginf/where/all
            # (measured at 512², 2 views: transformer 9.4 s -> see scripts/bench_speed.py)
            q, k, v = q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)
            mask = None if mask is None else mask.unsqueeze(-3)
        if mask is not None:  # a 4-D mask too: with a 3-D one SDPA falls back to the math path
            mask = mask.to(q.dtype)
            mask = mask.reshape((1,) * (4 - mask.ndim) + tuple(mask.shape))
        msg = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        if three_d:
            msg = msg.squeeze(1)
        msg = self.norm1(self.merge(msg))
        if self.ffn is not None:
            msg = self.norm2(self.ffn(torch.cat([x, msg], dim=-1)))
        return x + msg


class MultiViewTransformer(nn.Module):
    """Swin-style window attention over the 1/4 features, across views (anchors.md §3.4)."""

    def __init__(self, dim: int, layers: int, splits: int, expansion: int):
        super().__init__()
        self.dim = dim
        self.splits = splits
        self.self_layers = nn.ModuleList([AttentionLayer(dim, ffn=False, expansion=expansion)
                                          for _ in range(layers)])
        self.cross_layers = nn.ModuleList([AttentionLayer(dim, ffn=True, expansion=expansion)
                                           for _ in range(layers)])

    @staticmethod
    def _partition(x: Tensor, s: int) -> Tensor:
        """``(N, h, w, F)`` -> ``(N, s*s, h/s * w/s, F)``."""
        N, h, w, C = x.shape
        x = x.reshape(N, s, h // s, s, w // s, C).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(N, s * s, (h // s) * (w // s), C)

    @staticmethod
    def _merge(x: Tensor, s: int, h: int, w: int) -> Tensor:
        N, _, _, C = x.shape
        x = x.reshape(N, s, s, h // s, w // s, C).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(N, h, w, C)

    def _shift_mask(self, h: int, w: int, s: int, device) -> Tensor:
        """Swin's mask for cyclically shifted windows: ``(s*s, T, T)``, −100 across regions.

        A function of the sizes only, so the last one is kept when small (≤ 64 MB: 256² context views
        give 16 MB): a fly-through encodes many context sets at one size. Building it (a T x T
        comparison per window) took 0.6 s of a 2-view 512² encode on the CPU, whose mask (268 MB)
        is rebuilt each time rather than held.
        """
        key = (h, w, s, str(device))
        cached = getattr(self, "_mask_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        mask = self._build_shift_mask(h, w, s, device)
        self._mask_cache = (key, mask) if mask.numel() * mask.element_size() <= 64 << 20 else None
        return mask

    def _build_shift_mask(self, h: int, w: int, s: int, device) -> Tensor:
        wh, ww = h // s, w // s
        sh, sw = wh // 2, ww // 2
        img = torch.zeros(h, w, device=device)
        cnt = 0
        for hs in (slice(0, h - wh), slice(h - wh, h - sh), slice(h - sh, h)):
            for ws in (slice(0, w - ww), slice(w - ww, w - sw), slice(w - sw, w)):
                img[hs, ws] = cnt
                cnt += 1
        win = self._partition(img[None, :, :, None], s)[0, :, :, 0]  # (s*s, T)
        diff = win[:, :, None] != win[:, None, :]
        return torch.where(diff, torch.tensor(-100.0, device=device), torch.tensor(0.0, device=device))

    def forward(self, feats: Tensor, neighbors: Tensor) -> Tensor:
        """feats ``(B, V, F, h, w)``, neighbors ``(B, V, N)`` -> ``(B, V, F, h, w)``."""
        B, V, C, h, w = feats.shape
        N = neighbors.shape[-1]
        s = self.splits if (h % self.splits == 0 and w % self.splits == 0) else 1
        x = feats.permute(0, 1, 3, 4, 2)  # (B, V, h, w, F)
        # sine position embedding, added per window (GMFlow mv_feature_add_position)
        pe = sine_position_embedding(h // s, w // s, C, feats.device, x.dtype).repeat(1, s, s)
        x = x + pe.permute(1, 2, 0)
        bidx = torch.arange(B, device=feats.device)[:, None, None]
        shift_mask = self._shift_mask(h, w, s, feats.device) if s > 1 else None
        for i, (sa, ca) in enumerate(zip(self.self_layers, self.cross_layers, strict=True)):
            shifted = s > 1 and i % 2 == 1
            if shifted:
                sh, sw = (h // s) // 2, (w // s) // 2
                x = torch.roll(x, shifts=(-sh, -sw), dims=(2, 3))
            win = self._partition(x.reshape(B * V, h, w, C), s)  # (BV, nW, T, F)
            nW, T = win.shape[1], win.shape[2]
            mask = shift_mask if shifted else None  # (nW, T, T): broadcast over the BV windows' batch
            q = sa(win, win, mask)  # windows as heads of one 4-D attention
            win = q.reshape(B, V, nW, T, C)
            # cross-attention: each view attends to its neighbour views' same windows, one softmax
            kv = win[bidx, neighbors]  # (B, V, N, nW, T, F)
            kv = kv.permute(0, 1, 3, 2, 4, 5).reshape(B * V, nW, N * T, C)
            m_cross = None if mask is None else mask.repeat(1, 1, N)
            out = ca(win.reshape(B * V, nW, T, C), kv, m_cross)
            x = self._merge(out.reshape(B * V, nW, T, C), s, h, w).reshape(B, V, h, w, C)
            if shifted:
                x = torch.roll(x, shifts=(sh, sw), dims=(2, 3))
        return x.permute(0, 1, 4, 2, 3)


# ----------------------------------------------------------------------------- cost volume
def plane_sweep_correlation(
    feats: Tensor,
    cams: Cameras,
    neighbors: Tensor,
    depths: Tensor,
) -> Tensor:
    """Plane-sweep correlation averaged over the neighbour views (anchors.md §3.6).

    Args:
        feats: ``(B, V, F, h, w)`` features at the resolution of ``cams``.
        cams: cameras at feature resolution, batch ``(B, V)`` (pixel intrinsics).
        neighbors: ``(B, V, N)`` views to match against.
        depths: ``(B, V, D)`` candidate z-depths per view.
    Returns:
        ``(B, V, D, h, w)``: ``mean_n <f_i, warp_n(f_n, z_k)> / sqrt(F)``.
    """
    B, V, C, h, w = feats.shape
    N = neighbors.shape[-1]
    D = depths.shape[-1]
    dev = feats.device
    feats32 = feats.float()
    bidx = torch.arange(B, device=dev)[:, None, None]
    with torch.no_grad():
        K = cams.K.double()
        w2c = cams.w2c.double()
        grid = pixel_grid(h, w, device=dev, dtype=torch.float64).reshape(-1, 2)  # (hw, 2)
        homog = torch.cat([grid, torch.ones_like(grid[:, :1])], dim=-1)  # (hw, 3)
        rays_cam = homog @ torch.linalg.inv(K).transpose(-1, -2)  # (B, V, hw, 3), z = 1
        # relative pose ref -> neighbour: w2c_n @ c2w_i
        c2w = torch.linalg.inv(w2c)
        rel = w2c[bidx, neighbors] @ c2w[:, :, None]  # (B, V, N, 4, 4)
        Rr, tr = rel[..., :3, :3], rel[..., :3, 3]
        Kn = K[bidx, neighbors]  # (B, V, N, 3, 3)
        # X_n = R (ray · z) + t  for every candidate z
        rot = rays_cam[:, :, None] @ Rr.transpose(-1, -2)  # (B, V, N, hw, 3)
        pts = rot[:, :, :, None] * depths.double()[:, :, None, :, None, None] + tr[:, :, :, None, None, :]
        uvw = pts @ Kn[:, :, :, None].transpose(-1, -2)  # (B, V, N, D, hw, 3)
        z = uvw[..., 2]
        ok = z > 1e-6
        uv = uvw[..., :2] / torch.where(ok, z, torch.ones_like(z)).unsqueeze(-1)
        gx = 2 * uv[..., 0] / w - 1
        gy = 2 * uv[..., 1] / h - 1
        norm_grid = torch.stack([gx, gy], dim=-1)
        norm_grid = torch.where(ok.unsqueeze(-1) & norm_grid.isfinite(), norm_grid,
                                torch.full_like(norm_grid, -2.0)).clamp(-2.0, 2.0)
        norm_grid = norm_grid.float().reshape(B * V * N, D * h, w, 2)
    src = feats32[bidx, neighbors].reshape(B * V * N, C, h, w)
    warped = F.grid_sample(src, norm_grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.reshape(B, V, N, C, D, h, w)
    corr = (feats32[:, :, None, :, None] * warped).sum(3) / math.sqrt(C)  # (B, V, N, D, h, w)
    return corr.mean(2)


# ----------------------------------------------------------------------------- regressor U-Net
class ResBlock(nn.Module):
    """GroupNorm → GELU → conv3x3, twice, plus the identity."""

    def __init__(self, ch: int):
        super().__init__()
        g = _groups(ch)
        self.block = nn.Sequential(nn.GroupNorm(g, ch), nn.GELU(), nn.Conv2d(ch, ch, 3, padding=1, bias=False),
                                   nn.GroupNorm(g, ch), nn.GELU(), nn.Conv2d(ch, ch, 3, padding=1))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.block(x)


def _groups(ch: int) -> int:
    for g in (8, 4, 2, 1):
        if ch % g == 0:
            return g
    return 1


class CrossViewSelfAttention(nn.Module):
    """Self-attention over the tokens of all V views of a scene (``use_cross_view_self_attn``)."""

    def __init__(self, ch: int, head_channels: int = 32):
        super().__init__()
        self.heads = max(1, ch // head_channels)
        self.norm = nn.GroupNorm(_groups(ch), ch)
        self.qkv = nn.Linear(ch, 3 * ch)
        self.proj = nn.Linear(ch, ch)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: Tensor, views: int) -> Tensor:
        BV, C, h, w = x.shape
        B = BV // views
        t = self.norm(x).reshape(B, views, C, h * w).permute(0, 1, 3, 2).reshape(B, views * h * w, C)
        q, k, v = self.qkv(t).chunk(3, dim=-1)
        split = lambda a: a.reshape(B, -1, self.heads, C // self.heads).transpose(1, 2)
        o = F.scaled_dot_product_attention(split(q), split(k), split(v))
        o = self.proj(o.transpose(1, 2).reshape(B, -1, C))
        o = o.reshape(B, views, h * w, C).permute(0, 1, 3, 2).reshape(BV, C, h, w)
        return x + o


class RegressorUNet(nn.Module):
    """2D U-Net on the cost volume (ldm UNet in DepthSplat), cross-view attention at the bottom."""

    def __init__(self, ch: int, levels: int):
        super().__init__()
        self.levels = levels
        self.down_blocks = nn.ModuleList([ResBlock(ch) for _ in range(levels)])
        self.downs = nn.ModuleList([nn.Conv2d(ch, ch, 3, stride=2, padding=1) for _ in range(levels - 1)])
        self.mid1 = ResBlock(ch)
        self.attn = CrossViewSelfAttention(ch)
        self.mid2 = ResBlock(ch)
        self.ups = nn.ModuleList([nn.Conv2d(ch, ch, 3, padding=1) for _ in range(levels - 1)])
        self.fuse = nn.ModuleList([nn.Conv2d(2 * ch, ch, 1) for _ in range(levels - 1)])
        self.up_blocks = nn.ModuleList([ResBlock(ch) for _ in range(levels - 1)])

    def forward(self, x: Tensor, views: int) -> Tensor:
        h, w = x.shape[-2:]
        mult = 2 ** (self.levels - 1)
        ph, pw = (-h) % mult, (-w) % mult
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        skips = []
        for i, blk in enumerate(self.down_blocks):
            x = blk(x)
            if i < self.levels - 1:
                skips.append(x)
                x = self.downs[i](x)
        x = self.mid2(self.attn(self.mid1(x), views))
        for i in range(self.levels - 1):
            skip = skips.pop()
            x = self.ups[i](F.interpolate(x, size=skip.shape[-2:], mode="nearest"))
            x = self.up_blocks[i](self.fuse[i](torch.cat([x, skip], dim=1)))
        return x[..., :h, :w]


# ----------------------------------------------------------------------------- upsampler (DPT-style)
class ResidualConvUnit(nn.Module):
    """DPT/RefineNet unit: x + conv(relu(conv(relu(x))))."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class DepthUpsampler(nn.Module):
    """1/4-resolution τ → full resolution through 1/2 and 1/1 fusion stages; predicts a residual.

    ``τ_full = clamp(bilinear_up(τ̂) + Δτ, 0, 1)`` with the last conv zero-initialized, so at
    initialization the full-resolution depth is the bilinearly upsampled soft-argmax depth.
    """

    def __init__(self, quarter_in: int, half_in: int, ch: int):
        super().__init__()
        self.proj4 = nn.Conv2d(quarter_in + 1, ch, 1)
        self.rcu4 = ResidualConvUnit(ch)
        self.proj2 = nn.Conv2d(half_in, ch, 1)
        self.rcu2 = ResidualConvUnit(ch)
        self.proj1 = nn.Conv2d(3, ch, 3, padding=1)
        self.rcu1 = ResidualConvUnit(ch)
        self.head = nn.Sequential(nn.Conv2d(ch, max(ch // 2, 8), 3, padding=1), nn.GELU(),
                                  nn.Conv2d(max(ch // 2, 8), 1, 1))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, tau4: Tensor, quarter: Tensor, half: Tensor, image: Tensor) -> Tensor:
        """tau4 ``(N,1,h,w)``, quarter ``(N,*,h,w)``, half ``(N,*,2h,2w)``, image ``(N,3,H,W)`` -> ``(N,1,H,W)``."""
        H, W = image.shape[-2:]
        x = self.rcu4(self.proj4(torch.cat([quarter, tau4.to(quarter.dtype)], dim=1)))
        x = F.interpolate(x, size=half.shape[-2:], mode="bilinear", align_corners=False)
        x = self.rcu2(x + self.proj2(half))
        x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
        x = self.rcu1(x + self.proj1(image))
        delta = self.head(x).float()
        base = F.interpolate(tau4.float(), size=(H, W), mode="bilinear", align_corners=False)
        return (base + delta).clamp(0.0, 1.0)


# ----------------------------------------------------------------------------- the backbone
@dataclass
class BackboneOutput:
    """What the backbone gives the point lifting.

    Attributes:
        depth: ``(B, V, H, W)`` full-resolution z-depth.
        tau: ``(B, V, H, W)`` the same as candidate coordinate τ ∈ [0, 1].
        coarse_depth: ``(B, V, h, w)`` soft-argmax depth at 1/4 resolution.
        match_prob: ``(B, V, D, h, w)`` softmax over the D candidates.
        confidence: ``(B, V, h, w)`` ``max_D match_prob``.
        point_features: ``(B, V, C, h, w)`` q_j for every stride-4 cell.
        tau_points: ``(B, V, h, w)`` τ of the full-resolution depth at the stride-4 cell centres.
    """

    depth: Tensor
    tau: Tensor
    coarse_depth: Tensor
    match_prob: Tensor
    confidence: Tensor
    point_features: Tensor
    tau_points: Tensor


class DepthBackbone(nn.Module):
    """Multi-view depth + per-point features q_j (§3.1)."""

    def __init__(self, cfg: BackboneConfig, point_dim: int, stride: int):
        super().__init__()
        if stride != 4:
            raise ValueError(f"the backbone works at 1/4 resolution; stride must be 4, got {stride}")
        self.cfg = cfg
        self.stride = stride
        Fc = cfg.feature_channels
        c0, c1, c2 = cfg.cnn_channels
        self.cnn = CNNEncoder(cfg.cnn_channels, Fc)
        self.transformer = MultiViewTransformer(Fc, cfg.transformer_layers, cfg.attn_splits, cfg.ffn_expansion)
        D, ch = cfg.num_depth_candidates, cfg.regressor_channels
        reg_in = D + 2 * Fc
        self.regressor_in = nn.Sequential(nn.Conv2d(reg_in, ch, 3, padding=1, bias=False),
                                          nn.GroupNorm(_groups(ch), ch), nn.GELU())
        self.regressor_residual = nn.Conv2d(reg_in, ch, 1)
        self.unet = RegressorUNet(ch, cfg.regressor_levels)
        self.regressor_out = nn.Conv2d(ch, ch, 3, padding=1)
        self.depth_head = nn.Sequential(nn.Conv2d(ch, 2 * ch, 3, padding=1, padding_mode="replicate"), nn.GELU(),
                                        nn.Conv2d(2 * ch, D, 3, padding=1, padding_mode="replicate"))
        self.upsampler = DepthUpsampler(Fc + ch, c1, cfg.upsampler_channels)
        # q_j head: [mv features, regressor features, 4x4 pixels, τ, confidence] -> C
        hid = cfg.point_feature_hidden
        q_in = Fc + ch + 3 * stride * stride + 2
        self.point_head = nn.Sequential(nn.Conv2d(q_in, hid, 3, padding=1), nn.GELU(),
                                        nn.Conv2d(hid, point_dim, 3, padding=1))
        if cfg.sparse_depth_input:
            self.sparse_features = nn.Conv2d(D + 1, ch, 3, padding=1)
            self.sparse_logits = nn.Conv2d(D + 1, D, 3, padding=1)
            for conv in (self.sparse_features, self.sparse_logits):
                nn.init.zeros_(conv.weight)
                nn.init.zeros_(conv.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def sparse_prior(self, sparse_depth: Tensor | None, near: Tensor, far: Tensor, shape: tuple[int, ...]) -> Tensor:
        """``(B·V, D + 1, h, w)``: per stride-4 cell a Gaussian over the D candidates (σ = one
        candidate) at the τ of the nearest sparse point in the cell, and the cell's presence mask;
        all zero without points. ``sparse_depth`` ``(B, V, H, W)`` (0 = none) or None."""
        B, V, H, W = shape
        s, D = self.stride, self.cfg.num_depth_candidates
        h, w = H // s, W // s
        if sparse_depth is None:
            return torch.zeros(B * V, D + 1, h, w, device=near.device)
        z = sparse_depth.reshape(B * V, 1, H, W).float()
        present = torch.isfinite(z) & (z > 0)
        inverse = torch.where(present, 1.0 / z.clamp_min(1e-30), torch.zeros_like(z))
        nearest = F.max_pool2d(inverse, s)  # the cell's largest inverse depth is its nearest point
        mask = (nearest > 0).float()
        tau = tau_from_depth(1.0 / nearest.clamp_min(1e-30), near.reshape(B * V, 1, 1, 1),
                             far.reshape(B * V, 1, 1, 1), self.cfg.depth_sampling).clamp(0.0, 1.0)
        k = torch.arange(D, device=z.device, dtype=torch.float32).view(1, D, 1, 1)
        prior = torch.exp(-0.5 * (tau * (D - 1) - k) ** 2) * mask
        return torch.cat([prior, mask], dim=1)

    def forward(self, images: Tensor, cameras: Cameras, near: Tensor, far: Tensor,
                sparse_depth: Tensor | None = None) -> BackboneOutput:
        """images ``(B, V, 3, H, W)`` in [0, 1], cameras ``(B, V)``, near/far ``(B, V)``;
        ``sparse_depth`` ``(B, V, H, W)`` (0 = no point), used when the config takes it."""
        B, V, _, H, W = images.shape
        s = self.stride
        h, w = H // s, W // s
        cfg = self.cfg
        x = ((images.reshape(B * V, 3, H, W) - self.mean) / self.std)
        half, quarter = self.cnn(x)  # (BV, c1, H/2, W/2), (BV, F, h, w)
        Fc = quarter.shape[1]
        neighbors = neighbor_views(cameras, cfg.local_mv_match)
        mv = self.transformer(quarter.reshape(B, V, Fc, h, w), neighbors)  # (B, V, F, h, w)

        # plane sweep over D candidates between each view's own near and far
        D = cfg.num_depth_candidates
        tau_k = torch.linspace(0.0, 1.0, D, device=images.device, dtype=torch.float32)  # (D,)
        cand = depth_from_tau(tau_k.view(1, 1, D), near[..., None], far[..., None], cfg.depth_sampling)
        cams4 = cameras.resized(h, w)
        cost = plane_sweep_correlation(mv, cams4, neighbors, cand)  # (B, V, D, h, w)

        reg_in = torch.cat([cost.reshape(B * V, D, h, w).to(mv.dtype), quarter, mv.reshape(B * V, Fc, h, w)], 1)
        feat = self.regressor_in(reg_in)
        prior = self.sparse_prior(sparse_depth, near, far, (B, V, H, W)) if cfg.sparse_depth_input else None
        if prior is not None:
            feat = feat + self.sparse_features(prior.to(feat.dtype))
        feat = self.regressor_out(self.unet(feat, V)) + self.regressor_residual(reg_in)
        logits = self.depth_head(feat).float()
        if prior is not None:
            logits = logits + self.sparse_logits(prior.to(feat.dtype)).float()
        match_prob = torch.softmax(logits, dim=1)  # (BV, D, h, w)
        tau4 = (match_prob * tau_k.view(1, D, 1, 1)).sum(1, keepdim=True)  # soft-argmax in τ
        conf = match_prob.max(dim=1, keepdim=True).values

        tau_full = self.upsampler(tau4, torch.cat([mv.reshape(B * V, Fc, h, w), feat], 1), half,
                                  x)  # (BV, 1, H, W)
        # τ of the full-resolution depth at the stride-4 cell centres (bilinear)
        centres = pixel_grid(H, W, stride=s, device=images.device, dtype=torch.float32)
        g = torch.stack([2 * centres[..., 0] / W - 1, 2 * centres[..., 1] / H - 1], dim=-1)
        tau_pts = F.grid_sample(tau_full, g.expand(B * V, h, w, 2), mode="bilinear", align_corners=False)

        patches = F.pixel_unshuffle(x, s)  # (BV, 3 s², h, w)
        q_in = torch.cat([mv.reshape(B * V, Fc, h, w), feat, patches.to(feat.dtype), tau_pts.to(feat.dtype),
                          conf.to(feat.dtype)], dim=1)
        q = self.point_head(q_in)  # (BV, C, h, w)

        nf = (near.reshape(B, V, 1, 1), far.reshape(B, V, 1, 1))
        depth = depth_from_tau(tau_full.reshape(B, V, H, W), *nf, cfg.depth_sampling)
        coarse = depth_from_tau(tau4.reshape(B, V, h, w), *nf, cfg.depth_sampling)
        return BackboneOutput(
            depth=depth,
            tau=tau_full.reshape(B, V, H, W),
            coarse_depth=coarse,
            match_prob=match_prob.reshape(B, V, D, h, w),
            confidence=conf.reshape(B, V, h, w),
            point_features=q.reshape(B, V, -1, h, w),
            tau_points=tau_pts.reshape(B, V, h, w),
        )
