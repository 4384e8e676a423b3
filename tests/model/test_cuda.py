"""The model on a CUDA device equals the CPU (run by scripts/device_check.sh; skipped without CUDA)."""

from __future__ import annotations

import pytest
import torch

from pointweave.cameras import pixel_grid
from pointweave.model import PointWeave
from pointweave.model.knn import ProjectedPointIndex, brute_force_knn
from pointweave.model.synthetic import toy_views

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]


def test_knn_torch_backend_on_cuda_equals_brute_force():
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(3000, 2, generator=g) * 64 - 4
    valid = torch.rand(3000, generator=g) > 0.2
    q = pixel_grid(56, 64).reshape(-1, 2)
    ref = brute_force_knn(uv, valid, q, 20)
    idx, mask = ProjectedPointIndex(uv.cuda(), valid.cuda(), backend="torch").query(q.cuda(), 20)
    assert torch.equal(mask.cpu(), ref[1])
    assert torch.equal(torch.where(mask, idx, 0).cpu(), torch.where(ref[1], ref[0], 0))


@pytest.mark.parametrize("K", [5, 20])
def test_render_on_cuda_equals_cpu(K):
    torch.manual_seed(0)
    model = PointWeave("cpu").eval()
    ctx, tgt = toy_views(height=64, width=64, targets=2, seed=0)
    with torch.no_grad():
        pts = model.encode(ctx)
        ref = model.render(pts, tgt, K=K)
        gpu = model.cuda()
        out = gpu.render(gpu.encode(ctx.to("cuda")), tgt.to("cuda"), K=K)
    for key in ("image", "depth", "mass", "features", "context"):
        assert torch.allclose(getattr(out, key).cpu(), getattr(ref, key), atol=1e-3, rtol=1e-3), key


def test_training_step_on_cuda_runs_and_is_finite():
    torch.manual_seed(0)
    model = PointWeave("cpu").cuda().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ctx, tgt = toy_views(batch=2, height=32, width=32, targets=1, seed=1)
    _, out = model(ctx.to("cuda"), tgt.to("cuda"))
    loss = (out.image - ctx.images[:, :1].cuda()).abs().mean()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p).all() for p in model.parameters())
