"""§3.1 backbone, steps 4-5: the regressor U-Net on the cost volume and the DPT-style depth upsampler."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ResBlock", "CrossViewSelfAttention", "RegressorUNet", "ResidualConvUnit", "DepthUpsampler", "groups_for"]


class ResBlock(nn.Module):
    """GroupNorm → GELU → conv3x3, twice, plus the identity."""

    def __init__(self, ch: int):
        super().__init__()
        g = groups_for(ch)
        self.block = nn.Sequential(nn.GroupNorm(g, ch), nn.GELU(), nn.Conv2d(ch, ch, 3, padding=1, bias=False),
                                   nn.GroupNorm(g, ch), nn.GELU(), nn.Conv2d(ch, ch, 3, padding=1))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.block(x)


def groups_for(ch: int) -> int:
    """The GroupNorm group count for ``ch`` channels: the largest of 8, 4, 2, 1 that divides it."""
    for g in (8, 4, 2, 1):
        if ch % g == 0:
            return g
    return 1


class CrossViewSelfAttention(nn.Module):
    """Self-attention over the tokens of all V views of a scene (``use_cross_view_self_attn``)."""

    def __init__(self, ch: int, head_channels: int = 32):
        super().__init__()
        self.heads = max(1, ch // head_channels)
        self.norm = nn.GroupNorm(groups_for(ch), ch)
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

