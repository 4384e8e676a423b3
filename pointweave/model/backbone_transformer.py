"""§3.1 backbone, step 2: the multi-view transformer refining the 1/4-resolution features.

Swin-style windows: self-attention within each view's windows, then cross-attention to the same
windows of the other views, shifted windows on odd layers (DepthSplat / GMFlow).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["sine_position_embedding", "AttentionLayer", "MultiViewTransformer"]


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
            # materializes T x S scores and, with a mask, checks it element by element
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
    """Swin-style window attention over the 1/4 features, across views (DepthSplat's multi-view transformer)."""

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
        give 16 MB): a fly-through encodes many context sets at one size, and building it is a T x T
        comparison per window. A larger mask (512² views: 268 MB) is rebuilt each time rather than held.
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

