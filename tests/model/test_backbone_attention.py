"""The backbone's attention layers on PyTorch's fused (4-D) attention equal the written-out formula."""

from __future__ import annotations

import math

import torch

from pointweave.model.backbone_transformer import AttentionLayer, MultiViewTransformer


def _manual(layer: AttentionLayer, x: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    q, k, v = layer.q(x), layer.k(kv), layer.v(kv)
    s = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if mask is not None:
        s = s + mask
    msg = layer.norm1(layer.merge(torch.softmax(s, -1) @ v))
    if layer.ffn is not None:
        msg = layer.norm2(layer.ffn(torch.cat([x, msg], dim=-1)))
    return x + msg


def test_attention_layer_3d_and_4d_with_broadcast_masks():
    torch.manual_seed(0)
    layer = AttentionLayer(16, ffn=True, expansion=2).eval()
    x = torch.randn(3, 4, 20, 16)  # (N, windows, T, F)
    kv = torch.randn(3, 4, 40, 16)
    mask = torch.where(torch.rand(4, 20, 40) > 0.5, 0.0, -100.0)  # per window, shared by the batch
    with torch.no_grad():
        assert torch.allclose(layer(x, kv, mask), _manual(layer, x, kv, mask), atol=1e-5)
        assert torch.allclose(layer(x, kv, None), _manual(layer, x, kv, None), atol=1e-5)
        flat = x.reshape(12, 20, 16)
        flat_mask = mask.repeat(3, 1, 1)  # the 3-D call: (N·W, T, S)
        assert torch.allclose(layer(flat, kv.reshape(12, 40, 16), flat_mask).reshape(3, 4, 20, 16),
                              _manual(layer, x, kv, mask), atol=1e-5)


def test_shift_mask_is_cached_only_when_small():
    mvt = MultiViewTransformer(8, 1, 2, 2)
    a = mvt._shift_mask(16, 16, 2, "cpu")
    assert mvt._shift_mask(16, 16, 2, "cpu") is a
    assert torch.equal(a, mvt._build_shift_mask(16, 16, 2, "cpu"))
    assert set(a.unique().tolist()) == {0.0, -100.0}
