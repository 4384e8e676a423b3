"""Evaluation as the reference implementations do it, with the baselines in the same run on the same targets.

Protocol (pixelSplat / MVSplat / LagerNVS evaluation): PSNR on images clipped to [0, 1], SSIM with an 11x11 Gaussian
window (equal to scikit-image's), LPIPS-VGG only when its weights are on disk. Each metric
is averaged over the targets of an index entry ("scene" in RealEstate10K's index), then
over entries.

Methods, all on the same context/targets:
- ``model``: PointWeave, feed-forward.
- ``no_retrieval``: the same model with context retrieval switched off (paper Table 6b).
- ``nearest``: the nearest context view shown as is.
- ``splat``: the context pixels forward-splatted with the model's predicted depth (z-buffer).
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pipelines.evaluation.baselines import forward_splat, nearest_view
from pipelines.evaluation.metrics import edge_scores, psnr, sharpness_ratio, ssim
from pointweave.atomic import atomic_file
from pointweave.errors import PointWeaveError
from pointweave.images import save_image
from pointweave.model.refine import support_count
from pointweave.options import RenderOptions
from pointweave.scene import Scene
from pointweave.views import prepare_with_support

__all__ = ["EvalConfig", "photo_set_index", "spread_index", "load_index", "evaluate_scene", "summarize",
           "write_outputs", "error_map", "METHODS", "METRICS"]

#: What is scored on each target: the model, the model without retrieval, the nearest photo, the forward splat.
Method = Literal["model", "no_retrieval", "nearest", "splat"]
METHODS: tuple[str, ...] = get_args(Method)
# per-target metrics; "sharpness" is the Laplacian-variance ratio render / photo (1 = as sharp);
# "edge_p" / "edge_r" the edge precision / recall within 2 px (doubles lower the first, blur the second)
METRICS = ("psnr", "ssim", "lpips", "sharpness", "edge_p", "edge_r")


@dataclass
class EvalConfig:
    """One evaluation run of :func:`evaluate_scene`."""

    size: tuple[int, int] = (256, 256)
    """``(H, W)`` the context views and targets are evaluated at"""
    options: RenderOptions = field(default_factory=RenderOptions)
    """how to encode and render (K, point budget, refinement, ...)"""
    methods: tuple[Method, ...] = METHODS
    """the methods scored, in :data:`METHODS`"""
    normalize: bool = True
    """normalize the context cameras as LagerNVS does (False: the ablation without it)"""
    grids: int = 4
    """PNG grids (target | render | error) written per scene"""
    sparse_points: bool = True
    """give a sparse-depth backbone the Scene's SfM points"""

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise PointWeaveError(f"unknown eval method {unknown[0]!r}; valid: {', '.join(METHODS)}")


def spread_index(scene: Scene, gap: int = 2, count: int = 10) -> dict[str, dict[str, list[int]]]:
    """``count`` entries of :func:`photo_set_index` spread evenly over the Scene (``pointweave eval``'s
    built-in index, the bench's and the sweeps' triplets)."""
    step = max(1, max(1, len(scene.views) - gap) // max(1, count))
    return photo_set_index(scene, gap=gap, step=step, max_entries=count)


def photo_set_index(scene: Scene, gap: int = 2, step: int = 1, max_entries: int | None = None,
                    wrap: bool = False) -> dict[str, dict[str, list[int]]]:
    """Neighbour-view triplets for a photo set in capture order.

    Each entry uses views ``i`` and ``i + gap`` as context and the views between them as
    targets (gap 2: the two neighbours of the target). ``wrap`` closes a ring capture.
    Keys are ``"<i>"`` so entries stay in capture order.
    """
    if gap < 2:
        raise PointWeaveError(f"gap must be >= 2 so a target lies between the context views, got {gap}")
    n = len(scene.views)
    last = n if wrap else n - gap
    index: dict[str, dict[str, list[int]]] = {}
    for i in range(0, max(0, last), step):
        context = [i, (i + gap) % n]
        targets = [(i + k) % n for k in range(1, gap)]
        index[f"{i:04d}"] = {"context": context, "target": targets}
        if max_entries is not None and len(index) >= max_entries:
            break
    if not index:
        raise PointWeaveError(f"{scene.path}: {n} views are too few for context gap {gap}")
    return index


def load_index(path: str | Path, scene: Scene) -> dict[str, dict[str, list[int]]]:
    """A RealEstate10K-style index ``{key: {"context": [...], "target": [...]} | null}``.

    Entries may name views by index or by name; null entries are skipped (as the anchors do).
    """
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise PointWeaveError(f"{path}: cannot read evaluation index ({err})") from None
    if not isinstance(raw, dict):
        raise PointWeaveError(f"{path}: evaluation index must be an object {{key: {{context, target}}}}")
    index = {}
    for key, entry in raw.items():
        if entry is None:
            continue
        if not isinstance(entry, dict) or "context" not in entry or "target" not in entry:
            raise PointWeaveError(f"{path}: entry {key!r} needs 'context' and 'target' lists")
        resolved = {}
        for part in ("context", "target"):
            ids = []
            for item in entry[part]:
                if isinstance(item, str):
                    ids.append(scene.index_of(item))
                elif isinstance(item, int) and 0 <= item < len(scene.views):
                    ids.append(item)
                else:
                    raise PointWeaveError(f"{path}: entry {key!r} has an invalid view {item!r}")
            resolved[part] = ids
        if len(resolved["context"]) < 2 or not resolved["target"]:
            raise PointWeaveError(f"{path}: entry {key!r} needs >= 2 context views and >= 1 target")
        index[str(key)] = resolved
    return index


def error_map(render: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A colour map ``(H, W, 3)`` of ``|render - target|`` (``(H, W, 3)`` in [0, 1]), scaled to its 99th
    percentile: dark where the render is right, bright where it is wrong (the eval grids)."""
    err = np.abs(render - target).mean(-1)
    err = np.clip(err / max(1e-6, np.percentile(err, 99)), 0, 1)
    return np.stack([err, err ** 2, 1 - err], axis=-1) * err[..., None] ** 0.5  # dark = good, bright = bad


@torch.no_grad()
def evaluate_scene(model: nn.Module, scene: Scene, index: dict[str, dict[str, list[int]]], cfg: EvalConfig,
                   scene_name: str, out_dir: Path | None = None, lpips: nn.Module | None = None,
                   device: str | torch.device = "cpu") -> list[dict[str, Any]]:
    """Score every method on every target of ``index``; one row per (entry, target, method)."""
    model.eval()
    rows: list[dict[str, Any]] = []
    grids_written = 0
    for key, entry in tqdm(index.items(), desc=f"eval {scene_name}", unit="entry", leave=False):
        context, targets = entry["context"], entry["target"]
        ctx, tgt, support, _ = prepare_with_support(
            scene, context, targets, support_count=support_count(cfg.options), size=cfg.size,
            exclude=entry.get("exclude", ()),
            normalize=cfg.normalize, sparse_points=cfg.sparse_points and getattr(model, "reads_sparse_depth", True))
        ctx, tgt = ctx.to(device), tgt.to(device)
        gt = tgt.images[0]  # (T, 3, H, W)
        renders: dict[str, torch.Tensor] = {}
        need_points = {"model", "no_retrieval", "splat"} & set(cfg.methods)
        points = model.encode(ctx, cfg.options, support) if need_points else None
        if "model" in cfg.methods:
            renders["model"] = model.render(points, tgt.cameras, cfg.options).image[0]
        if "no_retrieval" in cfg.methods:
            renders["no_retrieval"] = model.render(points, tgt.cameras, replace(cfg.options, retrieval=False)).image[0]
        if "nearest" in cfg.methods:
            renders["nearest"] = nearest_view(ctx.cameras, ctx.images, tgt.cameras)[0][0]
        if "splat" in cfg.methods:
            renders["splat"] = forward_splat(ctx.cameras, ctx.images, points.depths, tgt.cameras)[0][0]
        for method, image in renders.items():
            image = image.clamp(0, 1).float()
            p = psnr(image, gt)
            s = ssim(image, gt)
            sharp = sharpness_ratio(image, gt)
            edge_p, edge_r = edge_scores(image, gt)
            lp = lpips(image * 2 - 1, gt * 2 - 1).flatten() if lpips is not None else None
            for t, view in enumerate(targets):
                rows.append({"scene": scene_name, "entry": key, "target": scene.views[view].name,
                             "method": method, "psnr": float(p[t]), "ssim": float(s[t]),
                             "lpips": float(lp[t]) if lp is not None else None, "sharpness": float(sharp[t]),
                             "edge_p": float(edge_p[t]), "edge_r": float(edge_r[t])})
        if out_dir is not None and grids_written < cfg.grids:
            tiles = []
            for t in range(gt.shape[0]):
                target_np = gt[t].permute(1, 2, 0).cpu().numpy()
                row = [target_np]
                for method in cfg.methods:
                    if method in renders:
                        r = renders[method][t].clamp(0, 1).permute(1, 2, 0).cpu().numpy()
                        row += [r, error_map(r, target_np)]
                tiles.append(np.concatenate(row, axis=1))
            path = out_dir / "grids" / f"{scene_name}_{key}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path, overwrite=True) as tmp:
                save_image(tmp, np.concatenate(tiles, axis=0))
            grids_written += 1
    return rows


def _finite_mean(values: list[float]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per method: mean over targets within an entry, then over entries (per scene and overall)."""
    per_entry: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        k = (row["method"], row["scene"], row["entry"])
        for metric in METRICS:
            per_entry[k][metric].append(row.get(metric))
    out: dict[str, Any] = {}
    for (method, scene, _), metrics in per_entry.items():
        m = out.setdefault(method, {"scenes": defaultdict(lambda: defaultdict(list))})
        for metric, values in metrics.items():
            m["scenes"][scene][metric].append(_finite_mean(values))
    for m in out.values():
        scenes = {}
        for scene, metrics in m["scenes"].items():
            scenes[scene] = {metric: _finite_mean(v) for metric, v in metrics.items()}
            scenes[scene]["entries"] = len(metrics["psnr"])
        m["scenes"] = scenes
        for metric in METRICS:
            per_scene = [s.get(metric) for s in scenes.values()]
            m[metric] = _finite_mean(per_scene)
    return out


def write_outputs(out_dir: Path, rows: list[dict[str, Any]], summary: dict[str, Any], meta: dict[str, Any]) -> None:
    """``summary.json`` (with ``meta``), ``per_target.csv`` and ``per_scene.csv``, atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_file(out_dir / "summary.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps({"meta": meta, "methods": summary}, indent=1))
    with atomic_file(out_dir / "per_target.csv", overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["scene", "entry", "target", "method", *METRICS])
        writer.writeheader()
        writer.writerows(rows)
    with atomic_file(out_dir / "per_scene.csv", overwrite=True) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["scene", "method", *METRICS, "entries"])
        for method, m in summary.items():
            for scene, s in m["scenes"].items():
                writer.writerow([scene, method, *(s.get(k) for k in METRICS), s["entries"]])


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table: one row per (scene, method)."""
    lines = [f"{'scene':<28} {'method':<14} {'PSNR':>7} {'SSIM':>6} {'LPIPS':>6} {'sharp':>6} {'edgeP':>6} "
             f"{'edgeR':>6}"]
    scenes = sorted({s for m in summary.values() for s in m["scenes"]})
    for scene in scenes + ["(mean)"]:
        for method, m in summary.items():
            s = m if scene == "(mean)" else m["scenes"].get(scene)
            if s is None:
                continue
            lp = "n/a" if s["lpips"] is None else f"{s['lpips']:.3f}"
            ps = "n/a" if s["psnr"] is None else f"{s['psnr']:.2f}"
            ss = "n/a" if s["ssim"] is None else f"{s['ssim']:.3f}"
            sh = "n/a" if s.get("sharpness") is None else f"{s['sharpness']:.2f}"
            ep = "n/a" if s.get("edge_p") is None else f"{s['edge_p']:.3f}"
            er = "n/a" if s.get("edge_r") is None else f"{s['edge_r']:.3f}"
            lines.append(f"{scene:<28} {method:<14} {ps:>7} {ss:>6} {lp:>6} {sh:>6} {ep:>6} {er:>6}")
    return "\n".join(lines)
