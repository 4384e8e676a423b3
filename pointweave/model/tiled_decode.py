"""Inference paths of the NAFNet decoder: channels-last with fused layer norms, whole-frame or in tiles.

:meth:`NAFDecoder.forward <.decoder.NAFDecoder.forward>` stays the reference (and the training path);
these compute the same function (tested ≤ 1e-5) faster and, tiled, in bounded memory:

* :func:`decode_fast`: the whole frame at once in channels-last memory, LayerNorm2d as one
  ``F.layer_norm`` over the channel axis (instead of six elementwise passes) and the residual
  scalings β, γ as ``addcmul``. Measured at 256², 1 thread, shipped cpu weights: 0.33 → 0.28 s
  from channels-last alone; see ``benchmarks/bench_speed.py`` for the whole.
* :func:`decode_tiled`: every level processed tile by tile with a one-pixel halo where a 3×3
  convolution needs it (zero where the halo falls outside the frame, as the whole-frame
  convolution's padding); the down/up-sampling convolutions are tile-local. The simplified
  channel attention (SCA) of each NAFBlock pools the whole frame: a first pass over bands of
  rows accumulates the pool of the gated features (float64 sums), a second pass recomputes them
  and finishes the block in place. Only one full-size buffer per level exists, so a 1920×1080
  frame fits where the whole-frame decoder needed ~2.5 GB for its intermediates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .decoder import NAFBlock, NAFDecoder

__all__ = ["decode_fast", "decode_tiled", "tiles"]


def _ln(norm, x: Tensor) -> Tensor:
    """LayerNorm2d over channels as one fused kernel on the channels-last view."""
    y = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), norm.weight, norm.bias, norm.eps)
    return y.permute(0, 3, 1, 2)


def _pw(conv, x: Tensor) -> Tensor:
    """A 1×1 ``conv`` as one matrix product over the channels-last pixels, then the bias in place.

    ``conv2d`` on a channels-last input takes a slower path (32→64 at 256²: 13.2 → 7.2 ms as ``F.linear``), and
    ``F.linear``'s bias costs a broadcast copy into the output before the product: ``mm`` + ``add_`` is the
    same sum in the same order (bit-identical here) and took the 256² decode from 162 to 148 ms (1 thread)."""
    N, C, H, W = x.shape
    y = torch.mm(x.permute(0, 2, 3, 1).reshape(-1, C), conv.weight.flatten(1).t())
    if conv.bias is not None:
        y.add_(conv.bias)
    return y.view(N, H, W, -1).permute(0, 3, 1, 2)


def _rows(x: Tensor) -> Tensor:
    """Channels-last ``(N, C, H, W)`` as its pixel rows ``(N, H·W, C)`` (a view)."""
    N, C, H, W = x.shape
    return x.permute(0, 2, 3, 1).reshape(N, H * W, C)


def _image(rows: Tensor, H: int, W: int) -> Tensor:
    """Pixel rows ``(N, H·W, C)`` as a channels-last ``(N, C, H, W)`` view."""
    return rows.view(rows.shape[0], H, W, -1).permute(0, 3, 1, 2)


def _gate_ones(x: Tensor) -> Tensor:
    """SimpleGate of channels-last ``x`` ``(N, 2C, H, W)`` as pixel rows ``(N, H·W, C + 1)`` whose last column is
    ones: the next 1×1 convolution's bias then rides in its matrix product instead of a pass of its own."""
    N, C2, H, W = x.shape
    out = torch.empty(N, H, W, C2 // 2 + 1, dtype=x.dtype)
    out[..., -1] = 1
    a, b = x.permute(0, 2, 3, 1).chunk(2, dim=-1)
    torch.mul(a, b, out=out[..., :-1])
    return out.view(N, H * W, -1)


def _ffn_tail(blk: NAFBlock, x: Tensor, g: Tensor, sca: Tensor) -> Tensor:
    """After the gate (``g`` from :func:`_gate_ones`) with the SCA scale ``sca`` ``(N, C')``: y = x + β·conv3(sca·g),
    then y + γ·conv5(gate(conv4(LN(y)))).

    The SCA scale, β, γ and the biases of conv3 and conv5 are folded into those matrix products, each then
    added to the residual: two passes over the frame where the module takes five (a scale, two bias adds,
    two addcmul). Same sums in another order, ≤ 1e-5 (tests)."""
    N, C, H, W = x.shape
    beta, gamma = blk.beta.view(-1), blk.gamma.view(-1)
    w3 = blk.conv3.weight.flatten(1)  # (C, C')
    W3 = torch.empty(N, w3.shape[1] + 1, C, dtype=x.dtype)
    W3[:, :-1] = (beta[:, None] * w3).t().unsqueeze(0) * sca.unsqueeze(-1)  # [n, k, c] = β_c w3[c, k] sca[n, k]
    W3[:, -1] = beta * blk.conv3.bias
    y = torch.bmm(g, W3).add_(_rows(x))  # (N, H·W, C); mm + add_ beats addmm's copy of the residual
    h = _gate_ones(_pw(blk.conv4, _ln(blk.norm2, _image(y, H, W))))
    w5 = blk.conv5.weight.flatten(1)
    W5 = torch.cat([(gamma[:, None] * w5).t(), (gamma * blk.conv5.bias)[None]], 0)  # (C' + 1, C)
    out = torch.mm(h.view(N * H * W, -1), W5).add_(y.view(N * H * W, C))
    return _image(out.view(N, H * W, C), H, W)


def _sca(blk: NAFBlock, pooled: Tensor) -> Tensor:
    """The SCA's 1×1 convolution of the pooled gate ``(N, C')`` -> its scale ``(N, C')``."""
    return blk.sca[1](pooled[..., None, None]).flatten(1)


def _block(blk: NAFBlock, x: Tensor) -> Tensor:
    g = _gate_ones(blk.conv2(_pw(blk.conv1, _ln(blk.norm1, x))))
    return _ffn_tail(blk, x, g, _sca(blk, g[..., :-1].mean(1)))


def _cl(x: Tensor) -> Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def _pad_to_multiple(dec: NAFDecoder, *maps: Tensor) -> list[Tensor]:
    H, W = maps[0].shape[-2:]
    ph, pw = (-H) % dec.multiple, (-W) % dec.multiple
    return [F.pad(m, (0, pw, 0, ph), mode="replicate") if ph or pw else m for m in maps]


def _phi(dec: NAFDecoder, zw: Tensor, padding: int) -> Tensor:
    """Eq. 3's φ_Z(Z̃) + φ_W(W) as one 3×3 convolution over [Z̃, W]: one output pass and no sum (``padding`` 1:
    the modules' zero padding; 0: a tile already grown by its halo)."""
    weight = torch.cat([dec.phi_z.weight, dec.phi_w.weight], dim=1)
    return F.conv2d(zw, weight, dec.phi_z.bias + dec.phi_w.bias, padding=padding)


def _input(dec: NAFDecoder, maps: list[Tensor], border: int) -> Tensor:
    """``maps`` ``(N, C_i, H, W)`` (any memory layout) side by side in one channels-last tensor, edge-replicated by
    ``border`` round the frame and then to the decoder's multiple at the right and bottom (one copy per map
    into the pixel-major buffer: the render's Z and W are pixel-major already, so this is a plain copy)."""
    N, _, H, W = maps[0].shape
    buf = torch.empty(N, H, W, sum(m.shape[1] for m in maps), dtype=maps[0].dtype)
    c = 0
    for m in maps:
        buf[..., c:c + m.shape[1]] = m.permute(0, 2, 3, 1)
        c += m.shape[1]
    x = buf.permute(0, 3, 1, 2)
    ph, pw = (-(H + 2 * border)) % dec.multiple, (-(W + 2 * border)) % dec.multiple
    if border or ph or pw:  # replicate of replicate: one pad
        x = F.pad(x, (border, border + pw, border, border + ph), mode="replicate")
    return x


@torch.no_grad()
def decode_fast(dec: NAFDecoder, z: Tensor, w: Tensor, cues: Tensor | None = None, border: int = 0) -> Tensor:
    """``dec(cat[z, cues], w)`` for inference: z ``(N, C(+5), H, W)``, w ``(N, 10, H, W)``, ``cues`` (optional)
    ``(N, 5, H, W)`` the last channels of Z̃ given apart -> RGB ``(N, 3, H + 2·border, W + 2·border)``; ``border``
    pixels of edge-replicated input round the frame (:func:`~.stages.decode` crops them off)."""
    H, W = z.shape[-2] + 2 * border, z.shape[-1] + 2 * border
    zw = _input(dec, [z, *([cues] if cues is not None else []), w], border)
    x = _phi(dec, zw, padding=1)
    del zw
    skips = []
    for enc, down in zip(dec.encoders, dec.downs, strict=True):
        for blk in enc:
            x = _block(blk, x)
        skips.append(x)
        x = down(x)
    for blk in dec.middle:
        x = _block(blk, x)
    for up, de in zip(dec.ups, dec.decoders, strict=True):
        x = up[1](_pw(up[0], x)) + skips.pop()
        for blk in de:
            x = _block(blk, x)
    return dec.ending(x)[..., :H, :W].contiguous()


# ---------------------------------------------------------------------------------------------- tiles
def tiles(h: int, w: int, size: int, align: int = 1) -> list[tuple[int, int, int, int]]:
    """``(y0, y1, x0, x1)`` tiles of at most ``size`` pixels a side covering ``h × w``, corners on multiples of
    ``align`` (so a tile maps onto whole tiles of the coarser levels)."""
    step = max(align, size // align * align)
    return [(y, min(h, y + step), x, min(w, x + step)) for y in range(0, h, step) for x in range(0, w, step)]


def _halo(x: Tensor, t: tuple[int, int, int, int]) -> Tensor:
    """``x`` over tile ``t`` grown by one pixel, zeros where that pixel is outside the frame."""
    y0, y1, x0, x1 = t
    h, w = x.shape[-2:]
    ya, yb, xa, xb = max(y0 - 1, 0), min(y1 + 1, h), max(x0 - 1, 0), min(x1 + 1, w)
    part = x[..., ya:yb, xa:xb]
    return F.pad(part, (xa - (x0 - 1), (x1 + 1) - xb, ya - (y0 - 1), (y1 + 1) - yb))


def _conv3_valid(conv, x: Tensor) -> Tensor:
    """A padding-1 3×3 ``conv`` applied to an already padded (haloed) tile."""
    return F.conv2d(x, conv.weight, conv.bias, stride=1, padding=0, groups=conv.groups)


def _block_tiled(blk: NAFBlock, x: Tensor, size: int) -> Tensor:
    """``blk(x)`` in place, in bands of full rows (about ``size``² pixels each), in two passes.

    Pass 1 accumulates the SCA's whole-frame pool of the gated features; pass 2 recomputes them band by
    band and overwrites the band with the block's output. A band's 3×3 convolution reads one row above
    and below: the row below is not yet overwritten, the row above is kept from before its band was.
    One full-size buffer per block (the input): a 1920×1080 frame's decoder fits in 1.5 GB.
    """
    h, w = x.shape[-2:]
    rows = max(1, min(h, size * size // max(w, 1)))
    bands = [(y0, min(h, y0 + rows)) for y0 in range(0, h, rows)]

    def gated(y0: int, y1: int, top: Tensor | None) -> Tensor:
        ya, yb = max(y0 - 1, 0), min(y1 + 1, h)
        part = x[..., ya:yb, :] if top is None or y0 == 0 else torch.cat([top, x[..., y0:yb, :]], dim=-2)
        a = _pw(blk.conv1, _ln(blk.norm1, part))
        # conv2 pads conv1's *output* with zeros: the halo outside the frame is zero, not conv1 of anything
        a = F.pad(a, (1, 1, ya - (y0 - 1), (y1 + 1) - yb))
        return _gate_ones(_conv3_valid(blk.conv2, a))

    total = torch.zeros(x.shape[0], blk.conv3.in_channels, dtype=torch.float64)
    for y0, y1 in bands:  # pass 1: the SCA's global average pool over the whole frame
        total += gated(y0, y1, None)[..., :-1].sum(1, dtype=torch.float64)
    sca = _sca(blk, (total / (h * w)).to(x.dtype))
    top = None
    for y0, y1 in bands:  # pass 2: the block, band by band, in place
        g = gated(y0, y1, top)
        top = x[..., y1 - 1:y1, :].clone()  # this band's last input row: the next band's upper halo
        x[..., y0:y1, :] = _ffn_tail(blk, x[..., y0:y1, :], g, sca)
    return x


@torch.no_grad()
def decode_tiled(dec: NAFDecoder, z: Tensor, w: Tensor, tile: int = 128, cues: Tensor | None = None) -> Tensor:
    """``dec(cat[z, cues], w)`` in tiles of ``tile`` pixels (at full resolution; coarser levels use the same
    pixel count). ``cues`` (optional): the last input channels given apart, so the caller need not
    concatenate a full-frame copy. Equal to the whole-frame decoder to float32 rounding."""
    H, W = z.shape[-2:]
    maps = _pad_to_multiple(dec, z, w, *([cues] if cues is not None else []))
    z, w = maps[0], maps[1]
    c = maps[2] if cues is not None else None
    Hp, Wp = z.shape[-2:]
    levels = len(dec.encoders)
    align = 2 ** levels
    x = torch.empty(z.shape[0], dec.phi_z.out_channels, Hp, Wp, dtype=torch.float32,
                    memory_format=torch.channels_last)
    for t in tiles(Hp, Wp, tile, align):
        y0, y1, x0, x1 = t
        zw = torch.cat([_halo(z, t), *([_halo(c, t)] if c is not None else []), _halo(w, t)], dim=1)
        x[..., y0:y1, x0:x1] = _phi(dec, _cl(zw), padding=0)
    del z, w, c, maps
    skips = []
    for enc, down in zip(dec.encoders, dec.downs, strict=True):
        for blk in enc:
            x = _block_tiled(blk, x, tile)
        skips.append(x)
        h, w_ = x.shape[-2:]
        low = torch.empty(x.shape[0], down.out_channels, h // 2, w_ // 2, dtype=x.dtype,
                          memory_format=torch.channels_last)
        for y0, y1, x0, x1 in tiles(h, w_, tile, 2):  # 2×2 stride 2 on even corners: tile-local
            low[..., y0 // 2:y1 // 2, x0 // 2:x1 // 2] = down(x[..., y0:y1, x0:x1])
        x = low
    for blk in dec.middle:
        x = _block_tiled(blk, x, tile)
    for up, de in zip(dec.ups, dec.decoders, strict=True):
        skip = skips.pop()  # the skip is not needed after this sum: it takes the sum in place
        h, w_ = x.shape[-2:]
        for y0, y1, x0, x1 in tiles(h, w_, max(1, tile // 2)):  # 1×1 conv + pixel shuffle: tile-local
            skip[..., 2 * y0:2 * y1, 2 * x0:2 * x1] += up[1](_pw(up[0], x[..., y0:y1, x0:x1]))
        x = skip
        del skip
        for blk in de:
            x = _block_tiled(blk, x, tile)
    rgb = torch.empty(x.shape[0], dec.ending.out_channels, Hp, Wp, dtype=torch.float32)
    del skips
    for t in tiles(Hp, Wp, tile):
        y0, y1, x0, x1 = t
        rgb[..., y0:y1, x0:x1] = _conv3_valid(dec.ending, _halo(x, t))
    return rgb[..., :H, :W].contiguous()
