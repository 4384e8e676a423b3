"""The project's own multi-view scene generator: training data and the demo's photos.

A sample is a handful of posed views of one random scene, rendered by analytic ray casting
(:mod:`synth.raycast`) with GT z-depth. Scenes and capture regimes are chosen to cover what
real posed photos look like:

- ``walk``: RealEstate10K-like walks through a furnished room (forward/sideways motion, small
  rotations, context views with a gap and targets between them);
- ``orbit``: object-centric rings around an object (on a dark or plain backdrop, on a table,
  or in a room), from neighbours of a dense ring to wide pairs (Middlebury, DTU);
- ``turntable``: the object turns in front of a fixed camera and lights: the camera rings it
  while the lights move with the camera, on a plain or dark backdrop;
- ``forward``: forward-facing captures across a room, small baselines (LLFF).

Fields of view span ``fov_range_deg`` log-uniformly; each sample gets its own world scale;
views get exposure / white-balance drift, noise, blur, vignetting and JPEG. Everything is a
pure function of the seed. Reading a pre-generated pool (``pipelines.training.data.build_pool``)
is much faster than generating, so training should read a pool.

The parts: :mod:`synth.sample` (the configuration and the sample), :mod:`synth.layout` (what is in
the scene), :mod:`synth.rigs` (where the cameras stand), :mod:`synth.rendering` (ray casting a rig),
:mod:`synth.writers` (Scene and photo folders on disk). This module holds the entry points.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from pointweave.scene import Scene

from .cameras import intrinsics_from_fov, view_parameters
from .photometric import PhotometricConfig
from .rendering import render_rig, single_thread
from .rigs import choose_regime, make_rig, photo_rig
from .sample import REGIMES, ProceduralConfig, Regime, Sample
from .writers import write_photos, write_sample_scene

__all__ = ["ProceduralConfig", "Sample", "REGIMES", "Regime", "generate_sample", "write_photo_folder", "write_scene",
           "photo_folder_cameras", "near_far_from_depth", "PhotometricConfig"]


def near_far_from_depth(depth: np.ndarray, margin: float = 1.25, low_q: float = 1.0,
                        high_q: float = 99.0) -> tuple[float, float] | None:
    """Per-view bounds from a GT depth map ``(H, W)`` (0 = invalid): robust percentiles widened by
    ``margin``, and never inside the depth range (GT depth has no outliers, so every valid depth
    is kept within). ``None`` when the view sees no surface."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return None
    lo, hi = np.percentile(valid, [low_q, high_q])
    near = min(lo / margin, valid.min() * 0.98)
    far = max(hi * margin, valid.max() * 1.02, near * 1.5)
    return float(near), float(far)


def generate_sample(seed: int, cfg: ProceduralConfig | None = None) -> Sample:
    """Render one multi-view sample; a pure function of ``seed`` and ``cfg``.

    Returns a :class:`Sample` with ``num_context + num_target`` views in capture order.
    """
    with single_thread():
        return _generate_sample(seed, cfg)


def _generate_sample(seed: int, cfg: ProceduralConfig | None) -> Sample:
    cfg = cfg or ProceduralConfig()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    H, W = cfg.size
    regime = choose_regime(rng, cfg)
    params, context_idx, target_idx = view_parameters(rng, cfg.num_context, cfg.num_target,
                                                      cfg.target_extrapolation)
    rig = make_rig(rng, cfg, regime, params)
    offset = rng.uniform(-cfg.principal_jitter, cfg.principal_jitter, 2)
    K = intrinsics_from_fov(rig.fov, H, W, (offset[0], offset[1]))
    Ks = np.repeat(K[None], len(params), 0)
    images, depth = render_rig(rng, rig, cfg.size, cfg.supersample, Ks, cfg.photometric)
    scale = math.exp(rng.uniform(*np.log(cfg.world_scale)))
    depth = depth * scale
    w2c = rig.w2c.copy()
    w2c[:, :3, 3] *= scale
    bounds = [near_far_from_depth(d) for d in depth]
    known = [b for b in bounds if b is not None]
    fallback = (min(b[0] for b in known), max(b[1] for b in known)) if known else (0.1 * scale, 100.0 * scale)
    bounds = [b if b is not None else fallback for b in bounds]
    return Sample(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(depth.astype(np.float32)),
        K=torch.from_numpy(Ks.astype(np.float32)),
        w2c=torch.from_numpy(w2c),
        near=torch.tensor([b[0] for b in bounds], dtype=torch.float32),
        far=torch.tensor([b[1] for b in bounds], dtype=torch.float32),
        context_idx=context_idx, target_idx=target_idx, regime=regime, seed=int(seed))


def photo_folder_cameras(seed: int, num_photos: int = 24, size: tuple[int, int] = (480, 640)
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The GT cameras of :func:`write_photo_folder`'s photos: ``K`` ``(N, 3, 3)``, ``w2c`` ``(N, 4, 4)``
    (for checking SfM poses; nothing is rendered)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD340]))
    rig, Ks = photo_rig(rng, num_photos, size)
    return Ks, rig.w2c


def write_photo_folder(seed: int, out_dir: str | os.PathLike, num_photos: int = 24,
                       size: tuple[int, int] = (480, 640), overwrite: bool = True) -> list[Path]:
    """Write ``num_photos`` JPEGs of one textured room along a smooth capture arc (for SfM demos).

    Returns the photo paths. The folder holds the photos only, as a user's photo folder would.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD340]))
    rig, Ks = photo_rig(rng, num_photos, size)
    mild = PhotometricConfig(exposure_sigma=0.05, white_balance_sigma=0.01, vignette_max=0.15,
                             blur_sigma_max=0.0, noise_max=0.005, jpeg_quality=None)
    with single_thread():  # photo-sized renders, one ray per pixel: aliasing is mild, a quarter of the rays
        images, _ = render_rig(rng, rig, size, 1, Ks, mild)
    return write_photos(images, out_dir, overwrite)


def write_scene(seed: int, out_dir: str | os.PathLike, cfg: ProceduralConfig | None = None,
                num_views: int | None = None, overwrite: bool = True) -> Scene:
    """Write one generated sample as a pointweave Scene folder (PNG images, ``.npy`` z-depth,
    GT cameras, per-view near/far). ``num_views`` overrides the context/target count (all views
    are written in capture order; the provenance records which were context)."""
    cfg = cfg or ProceduralConfig()
    if num_views is not None:
        cfg = ProceduralConfig(**{**cfg.__dict__, "num_context": 2, "num_target": max(num_views - 2, 0)})
    sample = generate_sample(seed, cfg)
    return write_sample_scene(sample, seed, out_dir, overwrite)
