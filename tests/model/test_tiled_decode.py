"""The decoder's inference paths (channels-last whole frame, tiles with whole-frame SCA) equal the reference."""

from __future__ import annotations

import pytest
import torch

from pointweave.model.decoder import NAFDecoder
from pointweave.model.tiled_decode import decode_fast, decode_tiled, tiles
from pointweave.presets import get_preset


def _decoder(preset: str, seed: int = 0) -> NAFDecoder:
    torch.manual_seed(seed)
    dec = NAFDecoder(get_preset(preset).decoder, 37, 10).eval()
    with torch.no_grad():  # β, γ start at zero (every block the identity): make every block count
        for name, p in dec.named_parameters():
            if name.endswith(("beta", "gamma")):
                p.normal_(0, 0.5)
            elif name.endswith("norm1.weight") or name.endswith("norm2.weight"):
                p.uniform_(0.5, 1.5)
    return dec


@pytest.mark.parametrize("preset,size,tile", [("cpu", (64, 64), 16), ("cpu", (45, 70), 24), ("paper", (40, 56), 16),
                                              ("cpu", (32, 48), 1000)])
def test_tiled_and_fast_equal_the_whole_frame_decoder(preset, size, tile):
    dec = _decoder(preset)
    g = torch.Generator().manual_seed(1)
    H, W = size
    z = torch.randn(2, 37, H, W, generator=g)
    w = torch.randn(2, 10, H, W, generator=g)
    # a bright corner: the SCA's whole-frame mean differs from any tile's own mean
    z[..., : H // 3, : W // 3] += 3.0
    with torch.no_grad():
        ref = dec(z, w)
        fast = decode_fast(dec, z, w)
        tiled = decode_tiled(dec, z, w, tile=tile)
        split = decode_tiled(dec, z[:, :32], w, tile=tile, cues=z[:, 32:])
    scale = float(ref.abs().max())
    for out in (fast, tiled, split):
        assert out.shape == ref.shape
        assert float((out - ref).abs().max()) <= 1e-5 * max(1.0, scale)


def test_tiles_cover_the_frame_once_on_aligned_corners():
    for h, w, size, align in ((37, 50, 16, 4), (8, 8, 100, 8), (64, 20, 7, 4)):
        seen = torch.zeros(h, w, dtype=torch.int64)
        for y0, y1, x0, x1 in tiles(h, w, size, align):
            assert y0 % align == 0 and x0 % align == 0
            seen[y0:y1, x0:x1] += 1
        assert seen.eq(1).all()
