"""Rendering a rig: ray-cast colour and z-depth of every view, then one capture's photometric look."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor

from .layout import ATLAS_GRID
from .photometric import PhotometricConfig, apply_photometric, capture_vignette
from .raycast import Lights, Materials, Primitives, cast, sample_albedo, shade
from .rigs import Rig

__all__ = ["render_view", "render_rig", "single_thread"]

_RAY_CHUNK = 16384


def render_view(rig: Rig, prims: Primitives, mats: Materials, atlas: Tensor, lights: Lights, K: np.ndarray,
                 w2c: np.ndarray, height: int, width: int, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one view: colour ``(H, W, 3)``, z-depth at pixel centres ``(H, W)`` (0 = no surface) and
    the hit mask ``(H, W)``."""
    Kt = torch.tensor(K, dtype=torch.float32)
    R = torch.tensor(w2c[:3, :3], dtype=torch.float32)
    eye = torch.tensor(-w2c[:3, :3].T @ w2c[:3, 3], dtype=torch.float32)
    offsets = (torch.arange(ss, dtype=torch.float32) + 0.5) / ss
    v = torch.arange(height, dtype=torch.float32)[:, None] + offsets[None, :]   # (H, ss)
    u = torch.arange(width, dtype=torch.float32)[:, None] + offsets[None, :]    # (W, ss)
    vv = v.reshape(-1)[:, None].expand(height * ss, width * ss)
    uu = u.reshape(-1)[None, :].expand(height * ss, width * ss)
    centre_v = (torch.arange(height, dtype=torch.float32) + 0.5)[:, None].expand(height, width)
    centre_u = (torch.arange(width, dtype=torch.float32) + 0.5)[None, :].expand(height, width)
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    if ss % 2 == 0:  # no subsample sits on the pixel centre: cast the centres for the GT depth too
        pix = torch.cat([pix, torch.stack([centre_u.reshape(-1), centre_v.reshape(-1)], -1)])
    # Camera-frame directions with z = 1, so the hit parameter is z-depth.
    cam = torch.cat([(pix - Kt[:2, 2]) / torch.stack([Kt[0, 0], Kt[1, 1]]), torch.ones(len(pix), 1)], -1)
    cam[:, 0] -= cam[:, 1] * Kt[0, 1] / Kt[0, 0]
    dirs_all = cam @ R
    n_sub = height * ss * width * ss
    bottom, top = (torch.tensor(c, dtype=torch.float32) for c in rig.background)
    colours, t_all = [], []
    # Chunks keep the rays x primitives tensors in cache, rather than one pass over every ray.
    for start in range(0, len(dirs_all), _RAY_CHUNK):
        dirs = dirs_all[start:start + _RAY_CHUNK]
        origins = eye.expand_as(dirs)
        hits = cast(eye, dirs, prims)  # one shared origin: a pinhole camera
        t_all.append(hits.t)
        if start < n_sub:
            albedo = sample_albedo(atlas, ATLAS_GRID, hits, mats)
            up = dirs[:, 1] / dirs.norm(dim=-1)
            background = bottom + (top - bottom) * (0.5 + 0.5 * up[:, None])
            colours.append(shade(origins, dirs, hits, albedo, mats, lights, background))
    colour = torch.cat(colours)[:n_sub]
    hits_t = torch.cat(t_all)
    image = colour.reshape(height, ss, width, ss, 3).mean(dim=(1, 3))
    if ss % 2 == 0:
        t_centre = hits_t[n_sub:].reshape(height, width)
    else:
        t_centre = hits_t.reshape(height, ss, width, ss)[:, ss // 2, :, ss // 2]
    mask = torch.isfinite(t_centre)
    depth = torch.where(mask, t_centre, torch.zeros_like(t_centre))
    return image.numpy(), depth.numpy(), mask.numpy()


def render_rig(rng: np.random.Generator, rig: Rig, size: tuple[int, int], supersample: int, Ks: np.ndarray,
               photometric: PhotometricConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every view of ``rig`` at ``size`` ``(H, W)`` with ``supersample`` rays per pixel side and intrinsics
    ``Ks`` ``(N, 3, 3)``: 8-bit-valued images ``(N, H, W, 3)`` float32 after one auto-exposure and the
    photometric effects, and z-depths ``(N, H, W)`` (0 = no surface)."""
    H, W = size
    prims, mats, atlas = rig.sb.build()
    renders, depths, masks = [], [], []
    for K, w2c, lights in zip(Ks, rig.w2c, rig.lights, strict=True):
        img, depth, mask = render_view(rig, prims, mats, atlas, lights, K, w2c, H, W, supersample)
        renders.append(img)
        depths.append(depth)
        masks.append(mask)
    # One auto-exposure for the capture, from the first view's lit surfaces.
    lum = renders[0].mean(-1)
    ref = np.median(lum[masks[0]]) if masks[0].any() else np.median(lum)
    gain = rng.uniform(0.3, 0.55) / max(float(ref), 1e-3)
    vignette = capture_vignette(rng, photometric, H, W)
    images = [apply_photometric(np.clip(r * gain, 0, 4), rng, photometric, vignette) for r in renders]
    images = np.round(np.stack(images) * 255) / 255  # 8-bit values, as photos and the pool hold
    return images.astype(np.float32), np.stack(depths)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch single-threaded: the ray caster issues many small ops, and two OpenMP threads
    make each of them slower as soon as another process competes for the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
