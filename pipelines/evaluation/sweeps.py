"""Consistency sweeps (paper §4.3, after PVSM): score methods on transformed target cameras.

PVSM's exact grid is not public, so this module defines one (config: :mod:`.sweep_config`,
geometry: :mod:`.sweep_geometry`, results: :mod:`.sweep_report`).
Each sweep changes the *target* camera of an ordinary evaluation triplet (two context views, the
view between them as target; :func:`pipelines.evaluation.evaluate.photo_set_index`) along one axis and asks
every method to render the changed camera:

=====================  =====================================  ================================
axis                   setting (``SweepGrid`` default)        target image
=====================  =====================================  ================================
``roll``               θ = 0, 15, 45, 90, 180 degrees         GT warped by ``H = K R_z(θ) K⁻¹``
``fov``                focal scale s = 0.5, 0.71, 1, 1.41, 2  GT warped by ``H = K' K⁻¹``
``anisotropy``         a = fx/fy factor 0.5, 0.71, 1, 1.41, 2  GT warped by ``H = K' K⁻¹``
``scale``              world scale 0.1, 0.32, 1, 3.2, 10      GT as is (no warp)
``scale_unnormalized`` the same, normalization switched off   GT as is (no warp)
=====================  =====================================  ================================

Definitions (OpenCV axes: x right, y down, z forward; ``w2c`` world-to-camera, ``K`` pixels):

- **roll**: the camera turns about its optical axis, ``w2c' = R_z(θ) @ w2c`` with
  ``R_z(θ) = [[cos θ, -sin θ, 0], [sin θ, cos θ, 0], [0, 0, 1]]``; image content turns by θ from +x
  towards +y, i.e. clockwise on screen. ``K`` is kept.
- **fov**: ``fx, fy`` are multiplied by s about the principal point (``cx, cy`` kept): s < 1 widens
  the field of view (the GT then covers only the middle of the new image), s > 1 zooms in.
- **anisotropy**: the pixel aspect ``fx/fy`` is multiplied by a while the geometric mean focal
  ``sqrt(fx fy)`` is kept: ``fx' = fx sqrt(a)``, ``fy' = fy / sqrt(a)``. a = 1 is the identity
  (cameras whose ``fx/fy`` is not exactly 1 keep their own ratio there).
- **world scale**: every camera centre is multiplied by s (``w2c``'s translation × s, near/far × s),
  which is the same as scaling the scene, and this happens on the Scene *before*
  :func:`pointweave.views.prepare_views`. With normalization (``scale``) the normalized cameras do not
  change at all, so the scores must not either; ``scale_unnormalized`` feeds the scaled world to
  the methods as is and shows what normalization buys.

The camera axes are applied in the normalized frame (a roll or an intrinsics change does not
depend on the world frame). Since the camera centre does not move, the new image of the same
scene is *exactly* the GT warped by the induced homography ``H = K' R K⁻¹`` (``R = R_z(θ)`` or the
identity), for any scene geometry. The warp is kornia's ``warp_perspective`` (bilinear, zero
padding). **Valid pixels** are those the warped GT covers: an all-ones image warped the same way is
≥ 0.999 there, and that mask is eroded by one pixel (3x3, the image border counts as valid) so
bilinear edge pixels that mix in padding are excluded. PSNR and SSIM (:mod:`pipelines.evaluation.metrics`)
are computed over valid pixels only (PVSM's "PSNR(M)"); outside the mask the prediction is set
to the warped GT before SSIM, so an 11x11 window that straddles the mask edge compares the
method's valid pixels only. World-scale settings have every pixel valid.

Methods: ``model`` (PointWeave: encode the context once, render each transformed camera),
``nearest`` (the nearest context photo as is) and ``splat`` (context pixels forward-splatted with
the model's depth), called exactly as :func:`pipelines.evaluation.evaluate.evaluate_scene` calls them.
On evenly spaced rings (Middlebury) the middle target is equally far from both context views,
so ``nearest``'s choice is a float tie-break that can flip between the normalized and the raw
frame: a ``scale`` vs ``scale_unnormalized`` gap of ``nearest`` there is that tie, not scale.

Averages: per setting, the mean over the targets of an entry, then over entries (per set), then
over sets; per axis, the mean over that axis's settings (the paper's Table 5 numbers).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pipelines.evaluation.baselines import forward_splat, nearest_view
from pipelines.evaluation.metrics import psnr, ssim
from pipelines.evaluation.sweep_config import AXES, CAMERA_AXES, METHODS, Setting, SweepConfig, SweepGrid
from pipelines.evaluation.sweep_geometry import (
    roll_matrix,
    scale_scene,
    scale_w2c,
    transform_camera,
    transform_cameras,
    warp_to_camera,
)
from pipelines.evaluation.sweep_report import format_sweep_table, summarize_sweep, write_sweep_outputs
from pointweave.atomic import atomic_file
from pointweave.cameras import Cameras
from pointweave.images import save_image
from pointweave.model import PointSet
from pointweave.options import RenderOptions
from pointweave.scene import Scene
from pointweave.views import Views, prepare_views

# the config, geometry and report are re-exported: callers import the whole sweep from here
__all__ = ["AXES", "CAMERA_AXES", "METHODS", "SweepGrid", "Setting", "SweepConfig", "roll_matrix",
           "transform_camera", "transform_cameras", "warp_to_camera", "scale_w2c", "scale_scene",
           "masked_scores", "render_methods", "sweep_entry", "sweep_sets", "summarize_sweep",
           "format_sweep_table", "write_sweep_outputs"]


# ------------------------------------------------------------------------------------- scoring
def masked_scores(pred: Tensor, gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """PSNR and SSIM over valid pixels: ``(..., 3, H, W) x2, (..., H, W) -> (...), (...)``.

    ``pred`` is clipped to [0, 1] (as the evaluation does) and set to ``gt`` outside the mask,
    so SSIM windows that straddle the mask edge see only the method's valid pixels.
    """
    pred = pred.clamp(0, 1).float()
    gt = gt.float()
    pred = torch.where(mask.unsqueeze(-3), pred, gt)
    return psnr(pred, gt, mask), ssim(pred, gt, mask)


def render_methods(model: nn.Module, points: PointSet | None, context: Views, cameras: Cameras,
                   methods: Sequence[str], options: RenderOptions | None = None) -> dict[str, Tensor]:
    """Renders ``{method: (T, 3, H, W)}`` of target ``cameras`` (batch ``(1, T)``), as in evaluate_scene."""
    out: dict[str, Tensor] = {}
    if "model" in methods:
        out["model"] = model.render(points, cameras, options).image[0]
    if "nearest" in methods:
        out["nearest"] = nearest_view(context.cameras, context.images, cameras)[0][0]
    if "splat" in methods:
        out["splat"] = forward_splat(context.cameras, context.images, points.depths, cameras)[0][0]
    return out


def _example_tile(gt: Tensor, mask: Tensor, renders: dict[str, Tensor]) -> np.ndarray:
    """One row per target: warped GT | each method; pixels outside the mask are dimmed."""
    rows = []
    dim = (0.35 + 0.65 * mask.float()).unsqueeze(-3)
    for t in range(gt.shape[0]):
        row = [gt[t] * dim[t]] + [r[t].clamp(0, 1).float() * dim[t] for r in renders.values()]
        rows.append(torch.cat(row, dim=-1))
    return torch.cat(rows, dim=-2).permute(1, 2, 0).cpu().numpy()


@torch.no_grad()
def sweep_entry(model: nn.Module, scene: Scene, context: list[int], targets: list[int], cfg: SweepConfig,
                set_name: str = "scene", entry: str = "0", device: str | torch.device = "cpu",
                on_setting: Callable[[Setting], None] | None = None,
                examples: dict[str, list[np.ndarray]] | None = None) -> list[dict[str, Any]]:
    """Every setting of ``cfg.grid`` on one triplet; one row per (setting, method, target).

    ``examples``, if given, collects ``{axis: [tile per setting]}`` (``(H', W', 3)`` float) for
    example PNGs. ``on_setting`` is called after each setting (progress bars).
    """
    model.eval()
    methods = cfg.methods
    need_points = {"model", "splat"} & set(methods)
    ctx, tgt, _ = prepare_views(scene, context, targets, size=cfg.size, normalize=True)
    ctx, tgt = ctx.to(device), tgt.to(device)
    points = model.encode(ctx, cfg.options) if need_points else None
    gt = tgt.images[0]  # (T, 3, H, W)
    T, _, Hh, Ww = gt.shape
    rows: list[dict[str, Any]] = []

    def score(setting: Setting, target_gt: Tensor, mask: Tensor, renders: dict[str, Tensor]) -> None:
        valid = mask.flatten(-2).float().mean(-1)
        for method, image in renders.items():
            p, s = masked_scores(image, target_gt, mask)
            for t, view in enumerate(targets):
                rows.append({"set": set_name, "entry": entry, "target": scene.views[view].name, "axis": setting.axis,
                             "value": setting.value, "method": method, "psnr": float(p[t]), "ssim": float(s[t]),
                             "valid_fraction": float(valid[t])})
        if examples is not None:
            examples.setdefault(setting.axis, []).append(_example_tile(target_gt, mask, renders))

    for setting in cfg.grid.settings():
        if setting.is_camera:
            cams, H = transform_cameras(tgt.cameras, setting)
            target_gt, mask = warp_to_camera(gt, H[0])
            renders = render_methods(model, points, ctx, cams, methods, cfg.options)
        else:
            ctx_s, tgt_s, _ = prepare_views(scale_scene(scene, setting.value), context, targets, size=cfg.size,
                                            normalize=setting.normalize)
            ctx_s, tgt_s = ctx_s.to(device), tgt_s.to(device)
            points_s = model.encode(ctx_s, cfg.options) if need_points else None
            target_gt = tgt_s.images[0]
            mask = torch.ones(T, Hh, Ww, dtype=torch.bool, device=gt.device)
            renders = render_methods(model, points_s, ctx_s, tgt_s.cameras, methods, cfg.options)
        score(setting, target_gt, mask, renders)
        if on_setting is not None:
            on_setting(setting)
    return rows


def sweep_sets(model: nn.Module, sets: Sequence[tuple[str, Scene, dict[str, dict[str, list[int]]]]],
               cfg: SweepConfig, device: str | torch.device = "cpu", progress: bool = True,
               example_dir: Path | None = None) -> list[dict[str, Any]]:
    """:func:`sweep_entry` over ``[(set name, Scene, index {entry: {context, target}})]``.

    With ``example_dir``, the first ``cfg.examples`` entries of each set are saved as
    ``<set>_<entry>_<axis>.png``: one row per setting, columns warped GT | methods (in
    ``cfg.methods`` order), pixels outside the valid mask dimmed.
    """
    from tqdm import tqdm

    n_settings = len(cfg.grid.settings())
    total = sum(len(index) for _, _, index in sets) * n_settings
    rows: list[dict[str, Any]] = []
    with tqdm(total=total, desc="consistency sweep", unit="setting", disable=not progress) as bar:
        for name, scene, index in sets:
            for n, (key, entry) in enumerate(index.items()):
                bar.set_postfix_str(f"{name} {key}")
                tiles: dict[str, list[np.ndarray]] | None = {} if example_dir is not None and n < cfg.examples \
                    else None
                rows += sweep_entry(model, scene, entry["context"], entry["target"], cfg, name, key, device,
                                    on_setting=lambda _s: bar.update(1), examples=tiles)
                for axis, axis_tiles in (tiles or {}).items():
                    path = Path(example_dir) / f"{name}_{key}_{axis}.png"
                    with atomic_file(path, overwrite=True) as tmp:
                        save_image(tmp, np.concatenate(axis_tiles, axis=0))
    return rows
