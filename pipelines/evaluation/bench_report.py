"""``pointweave bench`` results: the per-scene rows, the settings table, the Pareto front, the pick
within a time budget, and the plots."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pointweave.errors import PointWeaveError

__all__ = ["per_scene", "summarize_settings", "pareto_front", "k_ratios", "pick_within_budget", "format_pick",
           "format_table", "write_pareto_png", "write_growth_png"]


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def per_scene(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (scene, preset, size, budget, K, precision): times from the timed triplet, metrics over all
    triplets."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["preset"], r["size"], r["budget"], r["K"], _precision(r)), []).append(r)
    out = []
    for (scene, preset, size, budget, K, precision), rs in groups.items():
        timed = next(r for r in rs if r["timed"])
        out.append({
            "scene": scene, "preset": preset, "size": size, "budget": budget, "K": K, "precision": precision,
            "points": timed["points"], "points_full": timed["points_full"],
            "points_kept": timed["points"] / max(1, timed["points_full"]),
            "encode_ms": timed["encode_ms"], "budget_ms": timed["budget_ms"], "render_ms": timed["render_ms"],
            "stage_ms": timed["stage_ms"], "peak_mem_mb": timed["peak_mem_mb"],
            "psnr": _mean([r["psnr"] for r in rs]), "ssim": _mean([r["ssim"] for r in rs]),
            "triplets": len(rs), "untrained": timed["untrained"],
        })
    return out


def summarize_settings(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (preset, size, budget, K, precision): means over scenes, ``render_ms_max`` the slowest scene, and
    ``pareto``."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["preset"], r["size"], r["budget"], r["K"], _precision(r)), []).append(r)
    out = []
    for (preset, size, budget, K, precision), rs in groups.items():
        out.append({
            "preset": preset, "size": size, "budget": budget, "K": K, "precision": precision,
            "points": _mean([r["points"] for r in rs]), "points_kept": _mean([r["points_kept"] for r in rs]),
            "encode_ms": _mean([r["encode_ms"] for r in rs]), "render_ms": _mean([r["render_ms"] for r in rs]),
            "render_ms_max": max(r["render_ms"] for r in rs),
            "peak_mem_mb": _mean([r["peak_mem_mb"] for r in rs]),
            "psnr": _mean([r["psnr"] for r in rs]), "ssim": _mean([r["ssim"] for r in rs]),
            "scenes": len(rs), "untrained": any(r["untrained"] for r in rs),
        })
    front = set(map(id, pareto_front(out)))
    for s in out:
        s["pareto"] = id(s) in front
    return out


def pareto_front(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The settings with a PSNR that no faster-or-equal setting beats (trained settings only), fastest first."""
    scored = sorted((s for s in settings if s.get("psnr") is not None and s.get("render_ms") is not None),
                    key=lambda s: (s["render_ms"], -s["psnr"]))
    front, best = [], -math.inf
    for s in scored:
        if s["psnr"] > best:
            front.append(s)
            best = s["psnr"]
    return front


def k_ratios(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """render_ms(K = 20) / render_ms(K = 5) per (preset, size, budget) (the paper's is 1.54x)."""
    by = {(s["preset"], s["size"], s["budget"], _precision(s), s["K"]): s for s in settings}
    out = []
    for (preset, size, budget, precision, K), s in sorted(by.items()):
        other = by.get((preset, size, budget, precision, 5))
        if K == 20 and other and other["render_ms"]:
            out.append({"preset": preset, "size": size, "budget": budget, "precision": precision,
                        "render_ms_k5": other["render_ms"],
                        "render_ms_k20": s["render_ms"], "ratio": s["render_ms"] / other["render_ms"]})
    return out


def _precision(s: dict[str, Any]) -> str:
    return s.get("precision") or "float32"  # results from before the precision axis were all float32


def _describe(s: dict[str, Any]) -> str:
    text = f"{s['preset']} {s['size']}x{s['size']} K={s['K']} budget={s['budget']}"
    return text if _precision(s) == "float32" else f"{text} decoder={_precision(s)}"


def pick_within_budget(result: dict[str, Any], budget_ms: float) -> dict[str, Any]:
    """The most accurate trained setting whose slowest-scene render time is ≤ ``budget_ms``.

    Ties in PSNR go to the faster setting. Raises :class:`PointWeaveError` (one line) when none fits.
    """
    settings = result.get("settings")
    if not isinstance(settings, list) or not settings:
        raise PointWeaveError("the bench results hold no settings")
    scored = [s for s in settings if s.get("psnr") is not None and s.get("render_ms_max") is not None]
    if not scored:
        raise PointWeaveError("no setting in the bench results has a PSNR (only untrained presets were measured)")
    fits = [s for s in scored if s["render_ms_max"] <= budget_ms]
    if not fits:
        fastest = min(scored, key=lambda s: s["render_ms_max"])
        raise PointWeaveError(f"no measured setting renders within {budget_ms:g} ms per frame; the fastest is "
                              f"{_describe(fastest)} at {fastest['render_ms_max']:.1f} ms")
    return max(fits, key=lambda s: (s["psnr"], -s["render_ms_max"]))


def format_pick(s: dict[str, Any], budget_ms: float) -> str:
    return (f"within {budget_ms:g} ms: {_describe(s)}: PSNR {s['psnr']:.2f} dB, SSIM {s['ssim']:.3f}, "
            f"render {s['render_ms_max']:.1f} ms/frame (slowest scene), encode {s['encode_ms']:.0f} ms, "
            f"{s['points']:.0f} points")


def format_table(result: dict[str, Any]) -> str:
    """The settings table (means over scenes), the K = 20 / K = 5 ratios and the cost growth fits."""
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    lines = [f"{'preset':<6} {'size':>4} {'budget':<10} {'K':>3} {'dec':<4} {'points':>7} {'kept':>5} {'enc ms':>8} "
             f"{'rend ms':>8} {'peak MB':>8} {'PSNR':>6} {'SSIM':>6}  pareto"]
    for s in sorted(result["settings"], key=lambda s: (s["preset"], s["size"], s["budget"], s["K"], _precision(s))):
        dec = "bf16" if _precision(s) == "bfloat16" else "fp32"
        lines.append(f"{s['preset']:<6} {s['size']:>4} {s['budget']:<10} {s['K']:>3} {dec:<4} {s['points']:>7.0f} "
                     f"{s['points_kept']:>5.2f} {f(s['encode_ms'], '8.1f')} {s['render_ms']:>8.1f} "
                     f"{f(s['peak_mem_mb'], '8.1f')} {f(s['psnr'], '6.2f')} {f(s['ssim'], '6.3f')}  "
                     f"{'*' if s['pareto'] else ''}{'  (untrained: timing only)' if s['untrained'] else ''}")
    for r in result.get("k20_over_k5") or []:
        lines.append(f"K=20 / K=5 render time: {r['preset']} {r['size']}x{r['size']} {r['budget']} "
                     f"{_precision(r)}: "
                     f"{r['ratio']:.2f}x ({r['render_ms_k20']:.1f} / {r['render_ms_k5']:.1f} ms; paper: 1.54x)")
    g = result.get("growth")
    if g:
        for name, unit in (("render_vs_points", "ms per 1k points"), ("render_vs_pixels", "ms per megapixel"),
                           ("encode_vs_views", "ms per view")):
            fit = g[f"{name}_fit"]
            if fit["slope"] is None:
                continue
            scale = {"render_vs_points": 1e3, "render_vs_pixels": 1e6, "encode_vs_views": 1.0}[name]
            lines.append(f"growth {name} ({g['preset']}, {g['size']}², K={g['K']}): {fit['intercept']:.1f} ms + "
                         f"{fit['slope'] * scale:.2f} {unit}, R² {fit['r2']:.3f}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- plots
def write_pareto_png(path: Path, result: dict[str, Any]) -> None:
    """Render ms (log) vs PSNR of every trained setting, one colour per (preset, size); the Pareto front
    drawn over them in its own colour, each of its points labelled with its setting."""
    from pipelines.evaluation.plots import PlotStyle, save_png, scatter_plot_image

    scored = [s for s in result["settings"] if s["psnr"] is not None]
    series: dict[str, tuple[list[float], list[float]]] = {}
    for key in sorted({(s["preset"], s["size"], _precision(s)) for s in scored}):
        group = [s for s in scored if (s["preset"], s["size"], _precision(s)) == key]
        name = f"{key[0]} {key[1]}px" + ("" if key[2] == "float32" else " bf16")
        series[name] = ([s["render_ms"] for s in group], [s["psnr"] for s in group])
    front = pareto_front(result["settings"])
    series["Pareto front"] = ([s["render_ms"] for s in front], [s["psnr"] for s in front])
    labels = {"Pareto front": [f"{s['size']} K{s['K']} {s['budget']}" + ("" if _precision(s) == "float32" else " bf16")
                               for s in front]}
    title = "speed vs accuracy (mean over scenes)" + ("" if scored else ": no trained preset measured")
    save_png(path, scatter_plot_image(series, title, "render ms per frame", "PSNR (dB)", log_x=True, labels=labels,
                                      style=PlotStyle(width=900, height=560)))


def write_growth_png(path: Path, growth: dict[str, Any]) -> None:
    """Three panels: render ms vs points M, render ms vs pixels, encode ms vs context views."""
    from pipelines.evaluation.plots import line_plot_image, panel_grid, save_png

    where = f"{growth['preset']}, {growth['size']}px, K={growth['K']}"
    panels = []
    for name, x, y, title, xlabel in (
            ("render_vs_points", "points", "render_ms", f"render vs points ({where})", "points M"),
            ("render_vs_pixels", "pixels", "render_ms", f"render vs pixels ({growth['preset']}, K={growth['K']})",
             "pixels"),
            ("encode_vs_views", "views", "encode_ms", f"encode vs views ({growth['preset']}, {growth['size']}px)",
             "context views")):
        rows = growth[name]
        series = {"measured": ([r[x] for r in rows], [r[y] for r in rows])}
        if name == "render_vs_points" and rows:
            series["of which KNN"] = ([r[x] for r in rows], [r["knn_ms"] for r in rows])
        panels.append(line_plot_image(series, title, xlabel, y.replace("_", " "),
                                      y_range=(0.0, 1.1 * max([r[y] for r in rows], default=1.0))))
    save_png(path, panel_grid(panels, cols=3))
