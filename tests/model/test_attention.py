"""Ray-to-point attention (§3.2, eq. 1–2) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pointweave.cameras import Cameras, look_at_w2c
from pointweave.model import PointSet, PointWeave
from pointweave.model.attention import (
    PositionalEncoding,
    aggregate_values,
    aggregate_values_reference,
    ray_frame,
)
from pointweave.model.knn import brute_force_knn
from pointweave.model.synthetic import intrinsics
from pointweave.presets import get_preset


def test_positional_encoding_layout_and_gradient():
    pe = PositionalEncoding(-1, 2)
    x = torch.tensor([[0.3, 2.0], [-1.2, 0.0]], dtype=torch.float64, requires_grad=True)  # (D=2, 2 samples)
    y = pe(x)
    w = math.pi * 2.0 ** torch.arange(-1, 3, dtype=torch.float64)
    a = (x[:, None, :] * w[None, :, None]).reshape(8, 2)  # coordinate-major
    assert y.shape == (2 * (1 + 2 * 4), 2)
    assert torch.allclose(y, torch.cat([x, a.sin(), a.cos()], 0), atol=1e-6)  # ω_k stored in float32
    assert torch.allclose(y[2:6, 0], torch.sin(0.3 * w), atol=1e-6)  # the first coordinate's sines, ω_k ascending
    assert torch.autograd.gradcheck(lambda t: pe(t), (x,))


def test_ray_frame_is_orthonormal_and_orthogonal_to_up():
    g = torch.Generator().manual_seed(0)
    w2c = look_at_w2c(torch.tensor([0.3, -0.2, 0.1]), torch.tensor([1.0, 2.0, 3.0]))
    d = torch.randn(500, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    up = -w2c[1, :3]
    d = torch.cat([d, up[None], -up[None]])  # rays parallel to up: the fallback
    ex, ey = ray_frame(d, w2c)
    assert torch.isfinite(ex).all() and torch.isfinite(ey).all()
    for a, b in ((ex, ex), (ey, ey), (d, d)):
        assert torch.allclose((a * b).sum(-1), torch.ones(len(d), dtype=torch.float64), atol=1e-9)
    for a, b in ((ex, ey), (ex, d), (ey, d)):
        assert torch.allclose((a * b).sum(-1), torch.zeros(len(d), dtype=torch.float64), atol=1e-9)
    assert torch.allclose(ex[:-2] @ up, torch.zeros(500, dtype=torch.float64), atol=1e-9)
    # at the optical axis the frame is the camera's own (x right, y down)
    ex0, ey0 = ray_frame(w2c[2, :3][None], w2c)
    assert torch.allclose(ex0[0], w2c[0, :3], atol=1e-9) and torch.allclose(ey0[0], w2c[1, :3], atol=1e-9)


@pytest.mark.parametrize("grad", [False, True])
def test_sparse_aggregation_equals_eq2(grad):
    """Σ_j α_ij (b_j + A_j u_ij), forward and backward, against the literal formula."""
    g = torch.Generator().manual_seed(1)
    B, n, K, M, C, R = 2, 40, 5, 25, 6, 3
    alpha = torch.rand(B, n, K, generator=g, dtype=torch.float64).requires_grad_(grad)
    u = torch.randn(B, n, K, R, generator=g, dtype=torch.float64).requires_grad_(grad)
    idx = torch.stack([torch.stack([torch.randperm(M, generator=g)[:K] for _ in range(n)]) for _ in range(B)])
    base = torch.randn(B, M, C, generator=g, dtype=torch.float64).requires_grad_(grad)
    mats = torch.randn(B, M, C, R, generator=g, dtype=torch.float64).requires_grad_(grad)
    table = torch.cat([base.unsqueeze(1), mats.permute(0, 3, 1, 2)], 1).transpose(0, 1).reshape(R + 1, B * M, C)
    out = aggregate_values(alpha, u, idx + (torch.arange(B) * M).view(B, 1, 1), table)
    ref = aggregate_values_reference(alpha, u, idx, base, mats)
    assert torch.allclose(out, ref, atol=1e-12)
    if grad:
        go = torch.randn(out.shape, generator=g, dtype=torch.float64)
        got = torch.autograd.grad(out, (alpha, u, base, mats), go)
        want = torch.autograd.grad(ref, (alpha, u, base, mats), go)
        for a, b in zip(got, want, strict=True):
            assert torch.allclose(a, b, atol=1e-12)


# ----------------------------------------------------------------------------- hand-built point set
def _hand_built(seed: int = 0, H: int = 12, W: int = 16, M: int = 60):
    g = torch.Generator().manual_seed(seed)
    cfg = get_preset("cpu")
    C, R = cfg.point_dim, cfg.rank
    K_t = intrinsics(H, W, 60.0).float()
    w2c_t = look_at_w2c(torch.tensor([0.05, -0.1, 0.0]), torch.tensor([0.2, 0.1, 2.0])).float()
    target = Cameras(K_t[None, None], w2c_t[None, None], H, W)
    # points in a slab in front of the camera (some outside the view), a few behind it
    pos = torch.stack([torch.rand(M, generator=g) * 3 - 1.3, torch.rand(M, generator=g) * 2.4 - 1.1,
                       torch.rand(M, generator=g) * 2 + 1.0], -1)
    pos[:5, 2] = -1.0
    dirs = torch.randn(M, 3, generator=g)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    ctx_w2c = torch.stack([look_at_w2c(torch.tensor([x, 0.0, 0.0]), torch.tensor([0.0, 0.0, 2.0]))
                           for x in (-0.3, 0.3)]).float()
    ctx = Cameras(intrinsics(8, 8, 60.0).float().expand(1, 2, 3, 3).contiguous(), ctx_w2c[None], 8, 8)
    points = PointSet(
        positions=pos[None], base=torch.randn(1, M, C, generator=g), mats=torch.randn(1, M, C, R, generator=g),
        dirs=dirs[None], colors=torch.rand(1, M, 3, generator=g), confidence=torch.ones(1, M),
        source_view=torch.zeros(1, M, dtype=torch.long), images=torch.rand(1, 2, 3, 8, 8, generator=g),
        cameras=ctx, depths=torch.full((1, 2, 8, 8), 2.0), near=torch.full((1, 2), 0.1),
        far=torch.full((1, 2), 10.0))
    return cfg, points, target


def _expected(points: PointSet, target: Cameras, K: int, a: float, b: float, c: float, bias: float,
              beta: float, u0: np.ndarray, v_bg: np.ndarray, eps: float):
    """eq. 1–2 and the §3.3 cues in float64 numpy, from first principles."""
    H, W = target.height, target.width
    Kt = target.K[0, 0].double().numpy()
    w2c = target.w2c[0, 0].double().numpy()
    Rw, tw = w2c[:3, :3], w2c[:3, 3]
    o = -Rw.T @ tw
    P = points.positions[0].double().numpy()
    base = points.base[0].double().numpy()
    A = points.mats[0].double().numpy()
    uv, z = target[0, 0].project(points.positions[0])
    front = z > 1e-6
    pix = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).reshape(-1, 2)
    idx, mask = brute_force_knn(uv, front, torch.from_numpy(pix), K)
    idx, mask = idx.numpy(), mask.numpy()
    up = -Rw[1]
    out = {k: np.zeros((H * W,) + s) for k, s in
           (("z", (base.shape[1],)), ("depth", ()), ("mass", ()), ("entropy", ()), ("gap", ()), ("perp", ()))}
    for i, (px, py) in enumerate(pix):
        d = Rw.T @ np.linalg.solve(Kt, [px, py, 1.0])
        d /= np.linalg.norm(d)
        ex = np.cross(d, up)
        ex /= np.linalg.norm(ex)
        ey = np.cross(d, ex)
        js = idx[i][mask[i]]
        rel = P[js] - o
        x, y, t = rel @ ex, rel @ ey, rel @ d
        t0 = t.min() if len(js) else 0.0
        s = a * x + b * y + c * (t - t0) + bias
        logits = np.concatenate([s, [beta]])
        p = np.exp(logits - logits.max())
        p /= p.sum()
        al, abg = p[:-1], p[-1]
        v = base[js] + A[js] @ u0  # v_ij = b_j + A_j u_θ
        out["z"][i] = (al[:, None] * v).sum(0) + abg * v_bg
        out["mass"][i] = al.sum()
        out["depth"][i] = (al * t).sum() / (al.sum() + eps)
        out["entropy"][i] = -(p * np.log(p)).sum()
        srt = np.sort(al)[::-1]
        out["gap"][i] = srt[0] - (srt[1] if len(srt) > 1 else 0.0)
        out["perp"][i] = np.hypot(x, y)[np.argmax(al)] if len(js) else 0.0
    return {k: v.reshape((H, W) + v.shape[1:]) for k, v in out.items()}


@pytest.mark.parametrize("K", [1, 4, 20])
@pytest.mark.parametrize("backend", ["kdtree", "torch"])
def test_hand_built_point_set_renders_the_expected_feature_map(K, backend):
    cfg, points, target = _hand_built()
    model = PointWeave(cfg).eval()
    att = model.attention
    a, b, c, bias, beta = 4.0, -3.0, -6.0, 0.3, 0.7
    u0 = np.linspace(-1.0, 1.0, cfg.rank)
    v_bg = np.linspace(0.5, -0.5, cfg.point_dim)
    with torch.no_grad():
        att.f_theta.weight.zero_()
        att.f_theta.weight[0, :3] = torch.tensor([a, b, c])  # identity part of γ(g) = [x, y, t − t⁰, …]
        att.f_theta.bias.fill_(bias)
        att.bg_score.fill_(beta)
        att.u_theta.weight.zero_()
        att.u_theta.bias.copy_(torch.from_numpy(u0).float())
        att.bg_value.copy_(torch.from_numpy(v_bg).float())
        out = model.render(points, target, K=K, knn_backend=backend)
    want = _expected(points, target, K, a, b, c, bias, beta, u0, v_bg, cfg.attention.weight_eps)
    got_z = out.features[0, 0].permute(1, 2, 0).double().numpy()
    np.testing.assert_allclose(got_z, want["z"], rtol=1e-4, atol=1e-4)
    for key in ("depth", "mass", "entropy", "gap", "perp"):
        np.testing.assert_allclose(getattr(out, key)[0, 0].double().numpy(), want[key], rtol=1e-4, atol=1e-5,
                                   err_msg=key)
    assert int(out.count.max()) == min(K, int((points.positions[0, :, 2] > 0).sum()))


def test_attention_weights_follow_the_scores_exactly():
    """With s_ij = −6 (t_ij − t⁰) the frontmost candidate wins; a huge background score takes all."""
    cfg, points, target = _hand_built(seed=2)
    model = PointWeave(cfg).eval()
    att = model.attention
    with torch.no_grad():
        att.f_theta.weight.zero_()
        att.f_theta.weight[0, 2] = -1e4
        att.bg_score.fill_(-1e4)
        out = model.render(points, target, K=8)
        # all weight on the nearest-in-depth candidate: d̂ = t⁰ and mass = 1
        assert torch.allclose(out.mass, torch.ones_like(out.mass), atol=1e-5)
        att.bg_score.fill_(1e4)
        out = model.render(points, target, K=8)
        assert torch.allclose(out.mass, torch.zeros_like(out.mass), atol=1e-6)
        z = out.features[0, 0]
        assert torch.allclose(z, att.bg_value.view(-1, 1, 1).expand_as(z), atol=1e-6)


def test_inference_fast_path_equals_the_autograd_path(monkeypatch):
    """Without autograd the attention writes γ and the weave weights in place; values must not change.
    The C kernels and the channels-last decoder (CPU inference) compute the same values to rounding."""
    cfg, points, target = _hand_built(seed=3)
    torch.manual_seed(0)
    model = PointWeave(cfg).eval()
    with torch.no_grad():
        for p in model.attention.parameters():
            p.normal_(0, 0.3)  # non-trivial f_θ, u_θ and background so every term matters
        kernels = model.render(points, target, K=6)
        monkeypatch.setenv("POINTWEAVE_NO_KERNELS", "1")
        fast = model.render(points, target, K=6)
    with torch.enable_grad():
        slow = model.render(points, target, K=6)
    for key in ("features", "depth", "mass", "entropy", "gap", "perp", "image"):
        torch.testing.assert_close(getattr(fast, key), getattr(slow, key).detach(), rtol=0, atol=0, msg=key)
        torch.testing.assert_close(getattr(kernels, key), getattr(slow, key).detach(), rtol=1e-5, atol=1e-5, msg=key)
