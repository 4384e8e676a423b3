"""Consistency sweeps' results: the means per setting, set and axis, the table, and the files."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.evaluation.plots import line_plot_image, panel_grid, save_png
from pipelines.evaluation.sweep_config import AXES, AXIS_LABELS, LOG_AXES, METHODS
from pointweave.atomic import atomic_file

__all__ = ["summarize_sweep", "format_sweep_table", "write_sweep_outputs"]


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
                                      "PSNR (dB)" if metric == "psnr" else "SSIM", log_x=axis in LOG_AXES))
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
