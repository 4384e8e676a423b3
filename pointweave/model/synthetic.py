"""Small synthetic inputs for the model's tests and benchmarks (not training data).

``toy_views`` makes V context cameras on a short baseline looking at a point ~2 units
ahead, random smooth images, optional target cameras between them, and normalizes the lot as
LagerNVS does (:func:`pointweave.normalize.normalize_poses`), exactly as ``prepare_views``
hands views to the model.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..cameras import Cameras, look_at_w2c
from ..normalize import normalize_poses
from ..views import Views

__all__ = ["intrinsics", "smooth_images", "toy_views", "random_similarity", "apply_similarity"]


def intrinsics(height: int, width: int, fov_x_deg: float = 60.0, aspect: float = 1.0) -> Tensor:
    """Pixel intrinsics ``(3, 3)`` with horizontal FOV ``fov_x_deg`` and pixel aspect fy/fx = ``aspect``."""
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    return torch.tensor([[fx, 0.0, width / 2], [0.0, fx * aspect, height / 2], [0.0, 0.0, 1.0]],
                        dtype=torch.float64)


def smooth_images(n: int, height: int, width: int, generator: torch.Generator) -> Tensor:
    """``(n, 3, H, W)`` random sums of sinusoids in [0, 1] (textured, smooth, deterministic)."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, height, dtype=torch.float64),
                            torch.linspace(0, 1, width, dtype=torch.float64), indexing="ij")
    out = torch.zeros(n, 3, height, width, dtype=torch.float64)
    for _ in range(6):
        f = torch.rand(n, 3, 2, generator=generator, dtype=torch.float64) * 12
        ph = torch.rand(n, 3, 1, 1, generator=generator, dtype=torch.float64) * 6.28
        out += torch.sin(f[..., 0, None, None] * xx * 6.28 + f[..., 1, None, None] * yy * 6.28 + ph)
    return (0.5 + 0.12 * out).clamp(0, 1).float()


def random_similarity(generator: torch.Generator, scale: float) -> tuple[Tensor, Tensor, float]:
    """A random rotation ``(3, 3)``, translation ``(3,)`` and the given scale (float64)."""
    q = torch.randn(4, generator=generator, dtype=torch.float64)
    q = q / q.norm()
    w, x, y, z = q
    R = torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)
    t = torch.randn(3, generator=generator, dtype=torch.float64) * 10 * scale
    return R, t, scale


def apply_similarity(w2c: Tensor, R: Tensor, t: Tensor, scale: float) -> Tensor:
    """Cameras of the world moved by X' = s R X + t: ``w2c' = [R_c Rᵀ | s t_c − R_c Rᵀ t]``."""
    out = w2c.clone().double()
    Rc, tc = w2c[..., :3, :3].double(), w2c[..., :3, 3].double()
    Rn = Rc @ R.T
    out[..., :3, :3] = Rn
    out[..., :3, 3] = scale * tc - (Rn @ t.unsqueeze(-1)).squeeze(-1)
    return out


def toy_views(
    batch: int = 1,
    views: int = 2,
    height: int = 64,
    width: int = 64,
    targets: int = 1,
    seed: int = 0,
    fov_x_deg: float = 60.0,
    aspect: float = 1.0,
    near: float = 0.2,
    far: float = 20.0,
    baseline: float = 0.6,
    similarity: tuple[Tensor, Tensor, float] | None = None,
    target_size: tuple[int, int] | None = None,
) -> tuple[Views, Cameras]:
    """Context Views ``(B, V)`` and target Cameras ``(B, T)``, normalized (LagerNVS).

    ``similarity`` (R, t, s) moves the world (cameras, near and far) before normalization.
    """
    g = torch.Generator().manual_seed(seed)
    th, tw = target_size or (height, width)
    K_ctx = intrinsics(height, width, fov_x_deg, aspect)
    K_tgt = intrinsics(th, tw, fov_x_deg, aspect)
    ctx_w2c, tgt_w2c, nears, fars, imgs = [], [], [], [], []
    for _ in range(batch):
        look = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64) + 0.2 * torch.randn(3, generator=g,
                                                                                          dtype=torch.float64)
        cs = []
        for v in range(views):
            frac = v / max(views - 1, 1) - 0.5
            c = torch.tensor([baseline * frac, 0.0, 0.0], dtype=torch.float64)
            c = c + 0.05 * torch.randn(3, generator=g, dtype=torch.float64)
            cs.append(look_at_w2c(c, look))
        ts = []
        for k in range(targets):
            frac = (k + 0.5) / max(targets, 1) - 0.5
            c = torch.tensor([baseline * frac * 0.8, 0.05, 0.1], dtype=torch.float64)
            c = c + 0.03 * torch.randn(3, generator=g, dtype=torch.float64)
            ts.append(look_at_w2c(c, look))
        w_ctx, w_tgt = torch.stack(cs), torch.stack(ts) if ts else None
        n_s, f_s = near, far
        if similarity is not None:
            R, t, s = similarity
            w_ctx = apply_similarity(w_ctx, R, t, s)
            w_tgt = None if w_tgt is None else apply_similarity(w_tgt, R, t, s)
            n_s, f_s = near * s, far * s
        w_ctx_n, w_tgt_n, sim = normalize_poses(w_ctx, w_tgt)
        ctx_w2c.append(w_ctx_n)
        tgt_w2c.append(w_tgt_n if w_tgt_n is not None else torch.zeros(0, 4, 4, dtype=torch.float64))
        nears.append(torch.full((views,), n_s / sim.scale, dtype=torch.float64))
        fars.append(torch.full((views,), f_s / sim.scale, dtype=torch.float64))
        imgs.append(smooth_images(views, height, width, g))
    ctx_cams = Cameras(K_ctx.expand(batch, views, 3, 3).float().contiguous(), torch.stack(ctx_w2c).float(),
                       height, width)
    tgt_cams = Cameras(K_tgt.expand(batch, targets, 3, 3).float().contiguous(), torch.stack(tgt_w2c).float(),
                       th, tw)
    ctx = Views(torch.stack(imgs), ctx_cams, torch.stack(nears).float(), torch.stack(fars).float())
    return ctx, tgt_cams
