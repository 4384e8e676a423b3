"""Consistency sweeps (paper §4.3, after PVSM): score methods on transformed target cameras.

PVSM's exact grid is not public (``../shared/research/anchors.md`` §6), so this module defines one.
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

import csv
import dataclasses
import json
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.transform import warp_perspective
from torch import Tensor, nn

from pipelines.evaluation.baselines import forward_splat, nearest_view
from pipelines.evaluation.metrics import psnr, ssim
from pipelines.evaluation.plots import line_plot_image, panel_grid, save_png
from pointweave.atomic import atomic_file
from pointweave.cameras import Cameras
from pointweave.images import save_image
from pointweave.model import PointSet
from pointweave.options import RenderOptions
from pointweave.scene import Scene
from pointweave.views import Views, prepare_views

__all__ = ["AXES", "CAMERA_AXES", "METHODS", "SweepGrid", "Setting", "SweepConfig", "roll_matrix",
           "transform_camera", "transform_cameras", "warp_to_camera", "scale_w2c", "scale_scene",
           "masked_scores", "render_methods", "sweep_entry", "sweep_sets", "summarize_sweep",
           "format_sweep_table", "write_sweep_outputs"]

AXES = ("roll", "fov", "anisotropy", "scale", "scale_unnormalized")
CAMERA_AXES = ("roll", "fov", "anisotropy")
METHODS = ("model", "nearest", "splat")
VALID_THRESHOLD = 0.999
AXIS_LABELS = {"roll": "roll (degrees)", "fov": "focal scale", "anisotropy": "fx/fy factor",
               "scale": "world scale (normalized)", "scale_unnormalized": "world scale (no normalization)"}
_LOG_AXES = {"fov", "anisotropy", "scale", "scale_unnormalized"}


@dataclass(frozen=True)
class Setting:
    """One point of a sweep: ``axis`` in :data:`AXES` and its value (degrees, or a factor)."""

    axis: str
    value: float

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ValueError(f"unknown sweep axis {self.axis!r}; expected one of {AXES}")
        if self.axis != "roll" and not self.value > 0:
            raise ValueError(f"{self.axis} needs a positive factor, got {self.value!r}")

    @property
    def normalize(self) -> bool:
        """Whether the views are normalized (LagerNVS) before the methods see them."""
        return self.axis != "scale_unnormalized"

    @property
    def is_camera(self) -> bool:
        """True for roll/FOV/anisotropy (a target-camera change with a warped GT)."""
        return self.axis in CAMERA_AXES

    @property
    def key(self) -> str:
        return f"{self.value:g}"


@dataclass
class SweepGrid:
    """The settings of each axis; an empty tuple leaves that axis out.

    ``normalize`` lists the world-scale variants: True gives axis ``scale``, False
    ``scale_unnormalized`` (the same factors with normalization switched off).
    """

    roll_deg: tuple[float, ...] = (0.0, 15.0, 45.0, 90.0, 180.0)
    focal_scale: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    anisotropy: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    world_scale: tuple[float, ...] = (0.1, 0.32, 1.0, 3.2, 10.0)
    normalize: tuple[bool, ...] = (True, False)

    def settings(self) -> list[Setting]:
        """Every setting, axis by axis in :data:`AXES` order."""
        out = [Setting("roll", float(v)) for v in self.roll_deg]
        out += [Setting("fov", float(v)) for v in self.focal_scale]
        out += [Setting("anisotropy", float(v)) for v in self.anisotropy]
        for norm in (True, False):
            if norm in self.normalize:
                axis = "scale" if norm else "scale_unnormalized"
                out += [Setting(axis, float(v)) for v in self.world_scale]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}


@dataclass
class SweepConfig:
    """How each entry is evaluated. ``size`` is ``(H, W)``."""

    size: tuple[int, int] = (256, 256)
    methods: tuple[str, ...] = METHODS
    options: RenderOptions = field(default_factory=RenderOptions)  # how to encode and render (K, budget, ...)
    examples: int = 1              # entries per set whose renders are saved as example PNGs
    grid: SweepGrid = field(default_factory=SweepGrid)

    def __post_init__(self) -> None:
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown methods {sorted(unknown)}; expected a subset of {METHODS}")


# ------------------------------------------------------------------------------------- geometry
def roll_matrix(theta_deg: float, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """``R_z(θ)`` ``(3, 3)``: rotation about the camera's optical axis (+x turns towards +y)."""
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def transform_camera(K: Tensor, w2c: Tensor, setting: Setting) -> tuple[Tensor, Tensor, Tensor]:
    """The transformed camera and the homography taking GT pixels to its pixels.

    Args:
        K: ``(..., 3, 3)`` pixel intrinsics; w2c: ``(..., 4, 4)`` OpenCV world-to-camera.
        setting: a camera axis (roll, fov, anisotropy); world scale is not a camera change here
            (see :func:`scale_scene`) and returns the camera unchanged with ``H = I``.
    Returns:
        ``K'`` ``(..., 3, 3)`` and ``w2c'`` ``(..., 4, 4)`` in the input dtypes, and
        ``H = K' R K⁻¹`` ``(..., 3, 3)`` float64 in this project's continuous pixel coordinates
        (pixel (row i, column j) has its centre at ``(j + 0.5, i + 0.5)``).
    """
    K64, w2c64 = K.to(torch.float64), w2c.to(torch.float64)
    R = torch.eye(3, dtype=torch.float64, device=K.device)
    K_new, w2c_new = K64.clone(), w2c64.clone()
    if setting.axis == "roll":
        R = roll_matrix(setting.value, device=K.device)
        R4 = torch.eye(4, dtype=torch.float64, device=K.device)
        R4[:3, :3] = R
        w2c_new = R4 @ w2c64
    elif setting.axis == "fov":
        K_new[..., 0, 0] *= setting.value
        K_new[..., 1, 1] *= setting.value
        K_new[..., 0, 1] *= setting.value  # a skew term scales with the focal lengths
    elif setting.axis == "anisotropy":
        root = math.sqrt(setting.value)
        K_new[..., 0, 0] *= root
        K_new[..., 0, 1] *= root
        K_new[..., 1, 1] /= root
    H = K_new @ R @ torch.linalg.inv(K64)
    return K_new.to(K.dtype), w2c_new.to(w2c.dtype), H


def transform_cameras(cameras: Cameras, setting: Setting) -> tuple[Cameras, Tensor]:
    """:func:`transform_camera` on a :class:`Cameras` batch; returns the cameras and ``H`` ``(..., 3, 3)``."""
    K, w2c, H = transform_camera(cameras.K, cameras.w2c, setting)
    return Cameras(K, w2c, cameras.height, cameras.width), H


def _index_homography(H: Tensor) -> Tensor:
    """Continuous-pixel homography -> kornia's integer-centre pixel coordinates (``p_idx = p - 0.5``)."""
    S = torch.eye(3, dtype=H.dtype, device=H.device)
    S[0, 2] = S[1, 2] = 0.5
    S_inv = torch.eye(3, dtype=H.dtype, device=H.device)
    S_inv[0, 2] = S_inv[1, 2] = -0.5
    return S_inv @ H @ S


def warp_to_camera(images: Tensor, homography: Tensor) -> tuple[Tensor, Tensor]:
    """Warp GT images into transformed cameras of the same size, with the valid-pixel mask.

    Args:
        images: ``(..., C, H, W)`` float.
        homography: ``(..., 3, 3)`` GT pixels -> new pixels (continuous coordinates, as
            :func:`transform_camera` returns it).
    Returns:
        warped ``(..., C, H, W)`` (bilinear, zeros outside the GT) and mask ``(..., H, W)`` bool,
        True where the warped GT is fully covered (see the module docstring).
    """
    *lead, C, Hh, Ww = images.shape
    flat = images.reshape(-1, C, Hh, Ww)
    M = _index_homography(homography.to(torch.float64)).reshape(-1, 3, 3)
    if M.shape[0] != flat.shape[0]:
        raise ValueError(f"{flat.shape[0]} images but {M.shape[0]} homographies")
    # kornia refuses a float64 M with a float32 image; the matrix is built in float64 for accuracy
    M = M.to(flat.dtype)
    warped = warp_perspective(flat, M, (Hh, Ww), mode="bilinear", padding_mode="zeros", align_corners=True)
    cover = warp_perspective(torch.ones_like(flat[:, :1]), M, (Hh, Ww), mode="bilinear", padding_mode="zeros",
                             align_corners=True)
    invalid = (cover < VALID_THRESHOLD).to(flat.dtype)
    # erode the valid region by one pixel; max_pool pads with -inf, so the image border stays valid
    invalid = F.max_pool2d(invalid, kernel_size=3, stride=1, padding=1)
    mask = invalid[:, 0] < 0.5
    return warped.reshape(*lead, C, Hh, Ww), mask.reshape(*lead, Hh, Ww)


def scale_w2c(w2c, scale: float):
    """World-to-camera ``(..., 4, 4)`` (numpy or torch) of the world scaled by ``scale`` about its
    origin: ``t' = s t`` (the camera centre ``-Rᵀ t`` scales by s, the rotation is unchanged)."""
    out = w2c.copy() if isinstance(w2c, np.ndarray) else w2c.clone()
    out[..., :3, 3] = out[..., :3, 3] * scale
    return out


def scale_scene(scene: Scene, scale: float) -> Scene:
    """The same Scene in a world scaled by ``scale``: camera centres, near and far × scale.

    Images are unchanged (a scaled world photographs the same); depth files are not rewritten
    (the sweeps do not read them).
    """
    views = [dataclasses.replace(v, w2c=scale_w2c(v.w2c, scale),
                                 near=None if v.near is None else v.near * scale,
                                 far=None if v.far is None else v.far * scale) for v in scene.views]
    return Scene(scene.root, views, dict(scene.provenance))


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


# ------------------------------------------------------------------------------------- summaries
def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def _axis_block(per_setting: dict[tuple[str, float, str], dict[str, float | None]]) -> dict[str, Any]:
    """``{(axis, value, method): {psnr, ssim, valid_fraction}}`` -> the summary layout of one set."""
    block: dict[str, Any] = {}
    for (axis, value, method), m in per_setting.items():
        a = block.setdefault(axis, {"values": [], "settings": {}, "mean": {}})
        key = f"{value:g}"
        if value not in a["values"]:
            a["values"].append(value)
        a["settings"].setdefault(key, {})[method] = m
    for a in block.values():
        methods = {meth for s in a["settings"].values() for meth in s}
        for method in sorted(methods, key=lambda x: METHODS.index(x) if x in METHODS else len(METHODS)):
            a["mean"][method] = {metric: _mean([s[method][metric] for s in a["settings"].values() if method in s])
                                 for metric in ("psnr", "ssim")}
    return {axis: block[axis] for axis in AXES if axis in block}


def summarize_sweep(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Means per set and over sets; see the module docstring for the order of averaging.

    Returns ``{"sets": {set: AXES_BLOCK}, "mean": AXES_BLOCK}`` with ``AXES_BLOCK`` =
    ``{axis: {"values": [...], "settings": {"<value>": {method: {psnr, ssim, valid_fraction}}},
    "mean": {method: {psnr, ssim}}}}``.
    """
    per_entry: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        k = (r["set"], r["axis"], r["value"], r["method"], r["entry"])
        for metric in ("psnr", "ssim", "valid_fraction"):
            per_entry[k][metric].append(r[metric])
    per_set: dict[str, dict[tuple, dict[str, list]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for (set_name, axis, value, method, _), metrics in per_entry.items():
        for metric, vals in metrics.items():
            per_set[set_name][(axis, value, method)][metric].append(_mean(vals))
    sets_out: dict[str, Any] = {}
    over_sets: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for set_name, settings in per_set.items():
        flat = {k: {metric: _mean(v) for metric, v in m.items()} for k, m in settings.items()}
        sets_out[set_name] = _axis_block(flat)
        for k, m in flat.items():
            for metric, v in m.items():
                over_sets[k][metric].append(v)
    mean_block = _axis_block({k: {metric: _mean(v) for metric, v in m.items()} for k, m in over_sets.items()})
    return {"sets": sets_out, "mean": mean_block}


def _ps(m: dict[str, float | None] | None) -> str:
    if not m:
        return f"{'n/a':>13}"
    p = "n/a" if m.get("psnr") is None else f"{m['psnr']:.2f}"
    s = "n/a" if m.get("ssim") is None else f"{m['ssim']:.3f}"
    return f"{p:>7} {s:>5}"


def format_sweep_table(summary: dict[str, Any], per_setting: bool = True) -> str:
    """Plain text: per (set, method) the per-axis means (Table 5 layout), then per setting (mean over sets)."""
    blocks = dict(summary["sets"])
    if len(blocks) > 1:
        blocks["(mean)"] = summary["mean"]
    axes = [a for a in AXES if any(a in b for b in blocks.values())]
    methods = [m for m in METHODS if any(m in b[a]["mean"] for b in blocks.values() for a in b)]
    short = {"scale_unnormalized": "scale (no norm)"}
    lines = ["Consistency: mean over settings per axis; PSNR (dB) and SSIM over valid pixels",
             f"{'set':<24} {'method':<8} " + " ".join(f"{short.get(a, a):>13}" for a in axes)]
    for name, block in blocks.items():
        for method in methods:
            cells = [_ps(block.get(a, {}).get("mean", {}).get(method)) for a in axes]
            lines.append(f"{name:<24} {method:<8} " + " ".join(cells))
    if per_setting:
        lines += ["", "Per setting (mean over sets): PSNR SSIM per method; valid = mean fraction of valid pixels",
                  f"{'axis':<19} {'setting':>7} {'valid':>6} " + " ".join(f"{m:>13}" for m in methods)]
        for axis in axes:
            a = summary["mean"].get(axis)
            if a is None:
                continue
            for key, per_method in a["settings"].items():
                valid = _mean([m.get("valid_fraction") for m in per_method.values()])
                vs = "n/a" if valid is None else f"{valid:.3f}"
                lines.append(f"{axis:<19} {key:>7} {vs:>6} " + " ".join(_ps(per_method.get(m)) for m in methods))
    return "\n".join(lines)


def _plot_block(block: dict[str, Any], metric: str, title: str) -> np.ndarray:
    panels = []
    for axis, a in block.items():
        series = {}
        methods = list(a["mean"])
        for method in methods:
            xs = a["values"]
            ys = [a["settings"][f"{v:g}"].get(method, {}).get(metric) for v in xs]
            series[method] = (xs, [float("nan") if y is None else y for y in ys])
        panels.append(line_plot_image(series, f"{title}: {axis}", AXIS_LABELS.get(axis, axis),
                                      "PSNR (dB)" if metric == "psnr" else "SSIM", log_x=axis in _LOG_AXES))
    return panel_grid(panels, cols=min(3, len(panels)))


def write_sweep_outputs(out_dir: str | Path, rows: Sequence[dict[str, Any]], summary: dict[str, Any],
                        meta: dict[str, Any]) -> dict[str, Path]:
    """Write, each atomically: ``consistency.json`` (meta + summary), ``consistency.csv`` (per set
    and ``mean``: per setting and per-axis ``mean`` rows), ``per_target.csv`` (every row),
    ``table.txt`` and PNG plots ``psnr_<set>.png``, ``psnr_mean.png``, ``ssim_mean.png``
    (one panel per axis, a line per method). Returns ``{name: path}``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    paths["json"] = out_dir / "consistency.json"
    with atomic_file(paths["json"], overwrite=True) as tmp:
        tmp.write_text(json.dumps({"meta": meta, **summary}, indent=1, allow_nan=False, default=str))
    paths["csv"] = out_dir / "consistency.csv"
    with atomic_file(paths["csv"], overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["set", "axis", "setting", "method", "psnr", "ssim", "valid_fraction"])
        for name, block in [*summary["sets"].items(), ("mean", summary["mean"])]:
            for axis, a in block.items():
                for key, per_method in a["settings"].items():
                    for method, m in per_method.items():
                        writer.writerow([name, axis, key, method, m["psnr"], m["ssim"], m["valid_fraction"]])
                for method, m in a["mean"].items():
                    writer.writerow([name, axis, "mean", method, m["psnr"], m["ssim"], ""])
    paths["per_target"] = out_dir / "per_target.csv"
    with atomic_file(paths["per_target"], overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        fields = ["set", "entry", "target", "axis", "value", "method", "psnr", "ssim", "valid_fraction"]
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    paths["table"] = out_dir / "table.txt"
    with atomic_file(paths["table"], overwrite=True) as tmp:
        tmp.write_text(format_sweep_table(summary) + "\n")
    for name, block in summary["sets"].items():
        if block:
            paths[f"psnr_{name}"] = save_png(out_dir / f"psnr_{name}.png", _plot_block(block, "psnr", name))
    if summary["mean"]:
        paths["psnr_mean"] = save_png(out_dir / "psnr_mean.png", _plot_block(summary["mean"], "psnr", "mean"))
        paths["ssim_mean"] = save_png(out_dir / "ssim_mean.png", _plot_block(summary["mean"], "ssim", "mean"))
    return paths
