#!/usr/bin/env python3
"""Quality against the angle between the two context views (issue #28): the curve behind
``pointweave.capture_gaps.WELL_RENDERED_GAP_DEG``.

For each dense Scene (a Scene folder, or a dataset folder `pointweave eval` imports, cached in
``out/.pointweave_scenes``), triplets are formed at each context gap ``g`` (views ``i`` and ``i + g`` as
context, only the middle view ``i + g / 2`` as target, so every gap scores the same kind of target;
``--entries`` of them spread over the capture, among those whose target lies between its context views
without a jump in capture order: :func:`middle_triplets`). Each triplet's context angle is measured with
:func:`pointweave.capture_gaps.angle_matrix`; the triplets
are scored with :func:`pipelines.evaluation.evaluate.evaluate_scene` (methods ``model`` and ``nearest``).
Eval rows carrying ``edge_p`` / ``edge_r`` (edge precision / recall) are averaged too when present.

Writes into ``-o``: ``angle_curve.json`` (per gap and per triplet, with ``--label``), ``angle_curve.md``
(a table per run) and ``angle_curve.png`` (PSNR and edge precision, or SSIM where the rows carry no
edge figures, against the mean context angle; the runs of ``--compare``'s earlier JSONs overlaid, the
threshold as a vertical line). ``--eval-option KEY=VALUE`` sets a field of ``EvalConfig`` (dotted for a
nested one: ``options.K=12``); values are read as JSON (``true``, ``3``, ``[128, 128]``), else as text.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/angle_curve.py -o out/angle_curve/before --label shipped
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/angle_curve.py -o out/angle_curve/after --label refined \\
        --eval-option refine=true --compare out/angle_curve/before/angle_curve.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = [str(REPO.parent / "shared" / "data" / "middlebury_templeRing")]
DEFAULT_GAPS = [2, 4, 6, 8, 10, 12, 16]
METHODS = ("model", "nearest")
METRICS = ("psnr", "ssim", "edge_p", "edge_r")
# Which triplets count (middle_triplets): the target no closer than this share of the context angle to
# either context view, no more detour through it than this, and no capture-order step wider than JUMP x
# the median one inside (Middlebury's ring is captured in stretches, with 46-165 degree jumps between them).
BALANCE, DETOUR, JUMP = 0.3, 1.3, 3.0


class CurveError(Exception):
    """A bad argument or input file: printed as one line (exit status 1)."""


# ------------------------------------------------------------------------------------------ pure parts

def scene_angles(scene) -> np.ndarray:
    """``(V, V)`` degrees between every two views of ``scene`` (:func:`pointweave.capture_gaps.angle_matrix`,
    look-at depths from :func:`pointweave.capture_gaps.scene_depths`)."""
    from pointweave.capture_gaps import angle_matrix, scene_depths

    depths, _ = scene_depths(scene)
    return angle_matrix(scene.w2c_array(), depths)


def middle_triplets(scene, gap: int, count: int, angles: np.ndarray | None = None) -> dict[str, dict[str, list[int]]]:
    """Up to ``count`` entries ``{"context": [i, i + gap], "target": [i + gap // 2], "exclude": [...]}`` (``exclude``:
    the views off the capture's every (gap / 2)-th photo, never support photos; capture order, an
    even ``gap >= 2``), spread evenly over those whose target sits between its context views: each side
    at least ``BALANCE`` of the context angle, the two sides at most ``DETOUR`` times it, and no
    capture-order step inside the entry wider than ``JUMP`` times the Scene's median step. ``angles``:
    :func:`scene_angles` of ``scene`` (computed when None)."""
    if gap < 2 or gap % 2:
        raise CurveError(f"gap {gap}: must be even and >= 2 so one target sits halfway between the context views; "
                         "pass --gaps 2 4 6 ...")
    n = len(scene)
    if n < gap + 1:
        raise CurveError(f"{scene.path}: {n} views are too few for gap {gap} (needs {gap + 1}); "
                         "drop that gap from --gaps")
    A = scene_angles(scene) if angles is None else angles
    steps = A[np.arange(n - 1), np.arange(1, n)]
    jump = JUMP * float(np.median(steps))
    ok = []
    for i in range(n - gap):
        a, b, c = A[i, i + gap // 2], A[i + gap // 2, i + gap], A[i, i + gap]
        if min(a, b) >= BALANCE * c and a + b <= DETOUR * c and steps[i:i + gap].max() <= jump:
            ok.append(i)
    if not ok:
        raise CurveError(f"{scene.path}: no {gap + 1} views in capture order have their middle view between the "
                         f"outer two without a jump; drop {gap} from --gaps")
    picks = sorted({ok[round(k)] for k in np.linspace(0, len(ok) - 1, min(count, len(ok)))})
    # a capture this sparse: only every (gap / 2)-th photo may serve as a refinement's support photo
    step = gap // 2
    return {f"{i:04d}": {"context": [i, i + gap], "target": [i + gap // 2],
                         "exclude": [j for j in range(n) if (j - i) % step]} for i in picks}


def triplet_angles(scene, index: dict[str, dict[str, list[int]]], angles: np.ndarray | None = None
                   ) -> dict[str, float]:
    """Degrees between the two context views of each entry of ``index`` (``angles``: :func:`scene_angles`)."""
    A = scene_angles(scene) if angles is None else angles
    return {key: float(A[entry["context"][0], entry["context"][1]]) for key, entry in index.items()}


def _value(text: str) -> Any:
    for candidate in (text, text.lower()):  # "True" / "None" as Python spells them
        try:
            return json.loads(candidate)
        except json.JSONDecodeError:
            continue
    return text


def _set_field(obj: Any, path: list[str], value: Any, spelled: str) -> Any:
    names = [f.name for f in dataclasses.fields(obj)]
    if path[0] not in names:
        raise CurveError(f"--eval-option {spelled}: {type(obj).__name__} has no field {path[0]!r} "
                         f"(fields: {', '.join(names)}); check the spelling or update the checkout")
    current = getattr(obj, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise CurveError(f"--eval-option {spelled}: {type(obj).__name__}.{path[0]} has no fields; "
                             f"set it as {path[0]}=VALUE")
        value = _set_field(current, path[1:], value, spelled)
    elif isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    try:
        return dataclasses.replace(obj, **{path[0]: value})
    except (TypeError, ValueError) as err:  # a validating dataclass refusing the value
        raise CurveError(f"--eval-option {spelled}: {str(err).splitlines()[0]}") from None


def apply_eval_options(cfg: Any, pairs: list[str]) -> Any:
    """``cfg`` (a dataclass, ``EvalConfig``) with each ``KEY=VALUE`` of ``pairs`` set through
    :func:`dataclasses.replace`; a dotted key sets a field of a nested dataclass. Unknown keys raise."""
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise CurveError(f"--eval-option {pair!r}: expected KEY=VALUE, e.g. grids=0 or options.K=12")
        cfg = _set_field(cfg, key.strip().split("."), _value(text.strip()), pair)
    return cfg


def _mean(values: list[Any]) -> float | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return sum(finite) / len(finite) if finite else None


def gap_summary(gap: int, triplets: list[dict[str, Any]]) -> dict[str, Any]:
    """One row of the curve: the mean, min and max context angle of ``triplets`` and the mean of each
    metric per method (keys ``psnr_model``, ``edge_p_nearest``, ...; None where no row carries it)."""
    angles = [t["angle_deg"] for t in triplets]
    row: dict[str, Any] = {"gap": gap, "entries": len(triplets), "angle_mean": _mean(angles),
                           "angle_min": min(angles) if angles else None, "angle_max": max(angles) if angles else None}
    for method in METHODS:
        for metric in METRICS:
            row[f"{metric}_{method}"] = _mean([t.get("metrics", {}).get(method, {}).get(metric) for t in triplets])
    return row


# ------------------------------------------------------------------------------------------ evaluation

def evaluate_gaps(model, scene, name: str, gaps: list[int], entries: int, cfg, device: str) -> list[dict[str, Any]]:
    """Per triplet of every gap: its views, context angle and per-method metrics (eval rows' keys)."""
    from pipelines.evaluation.evaluate import evaluate_scene

    triplets = []
    A = scene_angles(scene)
    for gap in gaps:
        index = middle_triplets(scene, gap, entries, A)
        angles = triplet_angles(scene, index, A)
        t0 = time.perf_counter()
        rows = evaluate_scene(model, scene, index, cfg, name, device=device)
        by_entry: dict[str, dict[str, dict[str, Any]]] = {}
        for row in rows:
            by_entry.setdefault(row["entry"], {})[row["method"]] = {m: row.get(m) for m in METRICS}
        for key, entry in index.items():
            triplets.append({"scene": name, "gap": gap, "entry": key, "angle_deg": angles[key],
                             "context": [scene.views[i].name for i in entry["context"]],
                             "target": scene.views[entry["target"][0]].name, "metrics": by_entry.get(key, {})})
        mean = gap_summary(gap, [t for t in triplets if t["gap"] == gap and t["scene"] == name])
        print(f"{name} gap {gap:>2}: {mean['angle_mean']:5.1f} deg, PSNR model {mean['psnr_model'] or math.nan:.2f}, "
              f"nearest {mean['psnr_nearest'] or math.nan:.2f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return triplets


def curves(run: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """``{scene: [gap_summary rows]}`` of a run's triplets."""
    out: dict[str, list[dict[str, Any]]] = {}
    for scene in dict.fromkeys(t["scene"] for t in run["triplets"]):
        mine = [t for t in run["triplets"] if t["scene"] == scene]
        out[scene] = [gap_summary(g, [t for t in mine if t["gap"] == g]) for g in dict.fromkeys(t["gap"] for t in mine)]
    return out


def angle_bins(run: dict[str, Any], width: float) -> dict[str, list[dict[str, Any]]]:
    """``{scene: rows}`` as :func:`curves`, the triplets of all gaps pooled into context-angle bins ``width``
    degrees wide (row ``"bin"``: the lower edge), empty bins left out."""
    out: dict[str, list[dict[str, Any]]] = {}
    for scene in dict.fromkeys(t["scene"] for t in run["triplets"]):
        mine = [t for t in run["triplets"] if t["scene"] == scene]
        edges = sorted({math.floor(t["angle_deg"] / width) for t in mine})
        out[scene] = [gap_summary(0, [t for t in mine if math.floor(t["angle_deg"] / width) == k])
                      | {"bin": k * width} for k in edges]
    return out


# ------------------------------------------------------------------------------------------ outputs

def _f(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _table(rows: list[dict[str, Any]], first: str, width: float | None = None) -> list[str]:
    """Markdown lines: the gap (or, with the bins' ``width``, the bin ``lo-hi``), triplets, angle, PSNR, SSIM,
    edge P/R."""
    edges = any(r.get("edge_p_model") is not None or r.get("edge_r_model") is not None for r in rows)
    head = [first, "triplets", "angle mean (range) deg", "PSNR model", "PSNR nearest", "model - nearest",
            "SSIM model", "SSIM nearest"] + (["edge P model", "edge R model"] if edges else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        diff = r["psnr_model"] - r["psnr_nearest"] if None not in (r["psnr_model"], r["psnr_nearest"]) else None
        key = f"{r['bin']:g}-{r['bin'] + width:g}" if width else str(r["gap"])
        cells = [key, str(r["entries"]), f"{_f(r['angle_mean'], 1)} ({_f(r['angle_min'], 1)}-{_f(r['angle_max'], 1)})",
                 _f(r["psnr_model"]), _f(r["psnr_nearest"]), _f(diff), _f(r["ssim_model"], 3), _f(r["ssim_nearest"], 3)]
        if edges:
            cells += [_f(r.get("edge_p_model"), 3), _f(r.get("edge_r_model"), 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def markdown(runs: list[dict[str, Any]], bin_width: float | None = None) -> str:
    """Per run and scene a table by gap and, with ``bin_width``, one by context-angle bin (all gaps pooled)."""
    lines = []
    for run in runs:
        bins = angle_bins(run, bin_width) if bin_width and "triplets" in run else {}
        for scene, rows in run["curves"].items():
            lines += [f"### {run['label']}: {scene} ({run['meta'].get('size_wh', '?')}, middle target)", "",
                      *_table(rows, "gap"), ""]
            if bins.get(scene):
                lines += [f"By context angle, all gaps pooled ({bin_width:g} deg bins):", "",
                          *_table(bins[scene], "angle bin", bin_width), ""]
    return "\n".join(lines)


def plot(path: Path, runs: list[dict[str, Any]], threshold: float) -> None:
    """PSNR (model and nearest) and edge precision (SSIM without edge figures) against the mean context
    angle, one line per run, method and scene; the threshold as a vertical line."""
    from pipelines.evaluation.plots import PlotStyle, line_plot_image, panel_grid, save_png

    scenes = {s for run in runs for s in run["curves"]}
    edges = any(r.get("edge_p_model") is not None for run in runs for rows in run["curves"].values() for r in rows)
    second = ("edge_p", "edge precision") if edges else ("ssim", "SSIM")
    panels = []
    for metric, title in (("psnr", "PSNR (dB)"), second):
        series: dict[str, tuple[list[float], list[float]]] = {}
        for run in runs:
            for scene, rows in run["curves"].items():
                for method in METHODS:
                    if all(r.get(f"{metric}_{method}") is None for r in rows):
                        continue
                    name = f"{run['label']}{' ' + scene if len(scenes) > 1 else ''} {method}"
                    series[name] = ([r["angle_mean"] for r in rows], [r.get(f"{metric}_{method}") for r in rows])
        values = [y for _, ys in series.values() for y in ys if y is not None]
        if values:
            series[f"{threshold:g} deg threshold"] = ([threshold, threshold], [min(values), max(values)])
        panels.append(line_plot_image(series, f"{title} vs context angle", "angle between context views (deg)", title,
                                      style=PlotStyle(width=820, height=460)))
    save_png(path, panel_grid(panels, cols=2))


def load_run(path: Path) -> dict[str, Any]:
    """An earlier ``angle_curve.json`` (``--compare``), its curves recomputed from its triplets."""
    try:
        run = json.loads(Path(path).read_text())
        run["curves"] = curves(run)
        run["label"] = str(run.get("label", Path(path).parent.name))
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as err:
        raise CurveError(f"{path}: not an angle_curve.json ({err}); pass a file this script wrote") from None
    return run


def evaluate_run(args: argparse.Namespace) -> dict[str, Any]:
    """Load the model and the Scenes, check every (scene, gap) has triplets, then score them all."""
    import torch

    from pipelines.cli.scenes import scene_for
    from pipelines.evaluation.evaluate import EvalConfig
    from pointweave.capture_gaps import WELL_RENDERED_GAP_DEG
    from pointweave.pretrained import load_model

    if args.entries < 1:
        raise CurveError(f"--entries {args.entries}: must be >= 1")
    torch.set_num_threads(1)
    model, info = load_model(args.preset, args.checkpoint, device=args.device, refine=args.refine,
                             agreement=args.agreement)
    cfg = apply_eval_options(EvalConfig(size=tuple(args.size), options=info.options, methods=METHODS, grids=0),
                             args.eval_option)
    scenes = [(Path(raw).name, scene_for(Path(raw), REPO / "out" / ".pointweave_scenes")) for raw in args.scenes]
    for _, scene in scenes:  # before the first evaluation
        A = scene_angles(scene)
        for gap in args.gaps:
            middle_triplets(scene, gap, args.entries, A)
    t0 = time.perf_counter()
    triplets = []
    with torch.inference_mode():
        for name, scene in scenes:
            triplets += evaluate_gaps(model, scene, name, args.gaps, args.entries, cfg, args.device)
    meta = {"scenes": [str(s) for s in args.scenes], "size_wh": f"{args.size[1]}x{args.size[0]}",
            "entries": args.entries, "gaps": args.gaps, "eval_options": args.eval_option,
            "checkpoint": str(info.checkpoint), "preset": info.preset, "threshold_deg": WELL_RENDERED_GAP_DEG,
            "seconds": time.perf_counter() - t0}
    return {"label": args.label or Path(args.out).name, "meta": meta, "triplets": triplets}


def main(argv: list[str] | None = None) -> int:
    from pipelines.sizes import size_type
    from pointweave.atomic import atomic_file
    from pointweave.capture_gaps import WELL_RENDERED_GAP_DEG

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=DEFAULT_SCENES, help="dense Scenes or dataset folders")
    ap.add_argument("--gaps", nargs="+", type=int, default=DEFAULT_GAPS, help="even context gaps (views apart)")
    ap.add_argument("--entries", type=int, default=6, help="triplets per gap and scene (default 6)")
    ap.add_argument("--size", type=size_type(), default=(256, 256), metavar="WxH", help="evaluation size")
    ap.add_argument("-o", "--out", required=True, help="output folder (angle_curve.json, .md, .png)")
    ap.add_argument("--label", default=None, help="name of this run in the table and plot (default: -o's name)")
    ap.add_argument("--compare", nargs="*", default=[], metavar="JSON", help="earlier angle_curve.json to overlay")
    ap.add_argument("--eval-option", action="append", default=[], metavar="KEY=VALUE",
                    help="set an EvalConfig field (repeatable; dotted for nested: options.K=12)")
    ap.add_argument("--bin-width", type=float, default=10.0, help="degrees per bin of the pooled table (0: none)")
    ap.add_argument("--replot", action="store_true",
                    help="no evaluation: redraw the table and plot of -o's own angle_curve.json")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--refine", default=None, help="depth refinement level (pointweave eval --refine)")
    ap.add_argument("--agreement", default=None, help="agreement tolerance or off (pointweave eval --agreement)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    try:
        compare = [load_run(Path(p)) for p in args.compare]
        run = load_run(out / "angle_curve.json") if args.replot else evaluate_run(args)
    except CurveError as err:
        raise SystemExit(f"angle_curve: {err}") from None
    run["curves"] = curves(run)
    seen: set[str] = set()
    for r in (run, *compare):  # the same label twice would draw one run over the other unseen
        base, k = r["label"], 2
        while r["label"] in seen:
            r["label"], k = f"{base} ({k})", k + 1
        seen.add(r["label"])
    out.mkdir(parents=True, exist_ok=True)
    if not args.replot:
        with atomic_file(out / "angle_curve.json", overwrite=True) as tmp:
            tmp.write_text(json.dumps(run, indent=1))
    table = markdown([run, *compare], args.bin_width or None)
    with atomic_file(out / "angle_curve.md", overwrite=True) as tmp:
        tmp.write_text(table)
    plot(out / "angle_curve.png", [run, *compare], WELL_RENDERED_GAP_DEG)
    print(table)
    print(f"wrote {out / 'angle_curve.md'}, {out / 'angle_curve.png'}"
          + ("" if args.replot else f" and {out / 'angle_curve.json'}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
