"""§3.3 image decoding: F₀ = φ_Z(Z̃) + φ_W(W) (eq. 3) and a NAFNet-style U-Net (NAFNet blocks: LayerNorm,
SimpleGate, simplified channel attention).

NAFNet (Chen et al., 2022): NAFBlocks with SimpleGate, simplified channel attention and
LayerNorm2d, zero-initialized residual scalers β and γ (every block starts as the identity),
a U-Net with stride-2 2x2 conv downsampling, 1x1 conv + PixelShuffle upsampling and
**additive** skips. The input is padded (replicate) to a multiple of 2^levels and cropped back.
NAFNet's global image residual has no counterpart (the input is not an image), so the
ending conv writes RGB directly; it is linear, unclamped (clamp for display and metrics).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..presets import DecoderConfig

__all__ = ["LayerNorm2d", "SimpleGate", "NAFBlock", "NAFDecoder"]


class LayerNorm2d(nn.Module):
    """Per-pixel normalization over channels, then a per-channel affine (weight 1, bias 0)."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        dtype = x.dtype
        x = x.float()
        mu = x.mean(1, keepdim=True)
        centred = x - mu  # once, not twice: full-resolution elementwise passes dominate the CPU decoder
        var = (centred * centred).mean(1, keepdim=True)
        y = centred * torch.rsqrt(var + self.eps)
        y = torch.addcmul(self.bias.float().view(1, -1, 1, 1), self.weight.float().view(1, -1, 1, 1), y)
        return y.to(dtype)


class SimpleGate(nn.Module):
    """x1 · x2 over the two halves of the channels."""

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = x.chunk(2, dim=1)
        return x1 * x2


class NAFBlock(nn.Module):
    """NAFBlock(c, DW_Expand=2, FFN_Expand=2): 7c² + 33c parameters."""

    def __init__(self, c: int, dw_expand: int = 2, ffn_expand: int = 2):
        super().__init__()
        dw = c * dw_expand
        self.conv1 = nn.Conv2d(c, dw, 1)
        self.conv2 = nn.Conv2d(dw, dw, 3, padding=1, groups=dw)
        self.conv3 = nn.Conv2d(dw // 2, c, 1)
        # simplified channel attention: global average pool + 1x1 conv, no activation
        self.sca = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(dw // 2, dw // 2, 1))
        self.sg = SimpleGate()
        ffn = c * ffn_expand
        self.conv4 = nn.Conv2d(c, ffn, 1)
        self.conv5 = nn.Conv2d(ffn // 2, c, 1)
        self.norm1 = LayerNorm2d(c)
        self.norm2 = LayerNorm2d(c)
        self.beta = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.gamma = nn.Parameter(torch.zeros(1, c, 1, 1))

    def forward(self, inp: Tensor) -> Tensor:
        x = self.conv2(self.conv1(self.norm1(inp)))
        x = self.sg(x)
        x = x * self.sca(x)
        x = self.conv3(x)
        y = inp + x * self.beta
        x = self.conv5(self.sg(self.conv4(self.norm2(y))))
        return y + x * self.gamma


class NAFDecoder(nn.Module):
    """Z̃ ``(N, C+5, H, W)`` and W ``(N, 10, H, W)`` -> RGB ``(N, 3, H, W)``."""

    def __init__(self, cfg: DecoderConfig, z_channels: int, w_channels: int):
        super().__init__()
        width = cfg.width
        self.phi_z = nn.Conv2d(z_channels, width, 3, padding=1)  # φ_Z
        self.phi_w = nn.Conv2d(w_channels, width, 3, padding=1)  # φ_W
        self.encoders = nn.ModuleList()
        self.downs = nn.ModuleList()
        self.ups = nn.ModuleList()
        self.decoders = nn.ModuleList()
        ch = width
        for n in cfg.enc_blocks:
            self.encoders.append(nn.Sequential(*[NAFBlock(ch) for _ in range(n)]))
            self.downs.append(nn.Conv2d(ch, 2 * ch, 2, stride=2))
            ch *= 2
        self.middle = nn.Sequential(*[NAFBlock(ch) for _ in range(cfg.middle_blocks)])
        if len(cfg.dec_blocks) != len(cfg.enc_blocks):
            raise ValueError("decoder needs as many dec_blocks as enc_blocks")
        for n in cfg.dec_blocks:
            self.ups.append(nn.Sequential(nn.Conv2d(ch, 2 * ch, 1, bias=False), nn.PixelShuffle(2)))
            ch //= 2
            self.decoders.append(nn.Sequential(*[NAFBlock(ch) for _ in range(n)]))
        self.ending = nn.Conv2d(width, 3, 3, padding=1)
        self.multiple = 2 ** len(cfg.enc_blocks)

    def forward(self, z: Tensor, w: Tensor) -> Tensor:
        H, W = z.shape[-2:]
        ph, pw = (-H) % self.multiple, (-W) % self.multiple
        if ph or pw:
            z = F.pad(z, (0, pw, 0, ph), mode="replicate")
            w = F.pad(w, (0, pw, 0, ph), mode="replicate")
        x = self.phi_z(z) + self.phi_w(w)  # eq. 3: F₀ = φ_Z(Z̃) + φ_W(W)
        skips = []
        for enc, down in zip(self.encoders, self.downs, strict=True):
            x = enc(x)
            skips.append(x)
            x = down(x)
        x = self.middle(x)
        for up, dec in zip(self.ups, self.decoders, strict=True):
            x = up(x) + skips.pop()  # additive skip
            x = dec(x)
        return self.ending(x)[..., :H, :W]
