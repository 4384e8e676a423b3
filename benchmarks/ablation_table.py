"""Issue #17's ablation table from ``scripts/eval_checkpoint.sh`` folders, with render times measured here.

Each ``DIR`` (``OUT_ROOT/NAME``) holds ``real/summary.json`` (held-out captures), ``seam/seam.json``,
``shared/summary.json`` (the shared sets) and ``proc.json`` (procedural). Render time: each checkpoint
in ``DIR/DONE`` renders one 256² templeRing target from 2 views, interleaved with the others, minimum
of ``--repeats`` CPU times (one thread), so the ratios compare models measured side by side.
Writes ``table.md`` and ``table.json`` into ``-o`` and prints both; with ``--train-runs`` also
``val_curves.png``, the runs' validation PSNR against steps.

    .venv/bin/python benchmarks/ablation_table.py out/ablation/shipped out/ablation/real2 -o out/ablation
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = ("middlebury_templeRing", "middlebury_templeSparseRing", "fox", "llff_fern", "sacre")
SHORT = {"middlebury_templeRing": "templeRing", "middlebury_templeSparseRing": "TSR", "llff_fern": "fern",
         "sacre": "Sacré-Cœur"}


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


#: the Sacré-Cœur scene is named after its folder: an ingested Scene ("sacre") or the photo folder ("mapping")
ALIASES = {"mapping": "sacre"}


def collect(run: Path) -> dict:
    """One run folder -> flat figures (None where a part is missing)."""
    row: dict = {"name": run.name}
    real = _load(run / "real" / "summary.json")
    if real:
        summ = next(iter(real["results"].values()))["256"]
        row["val_psnr"], row["val_ssim"], row["val_sharp"] = summ["psnr"], summ["ssim"], summ.get("sharpness")
        row["val_edge_p"], row["val_edge_r"] = summ.get("edge_p"), summ.get("edge_r")  # absent from older runs
        row["val_scenes"] = {k: v["psnr"] for k, v in summ["scenes"].items()}
    seam = _load(run / "seam" / "seam.json")
    if seam:
        per = next(iter(seam["results"].values()))
        gaps = [v["gap"] for v in per.values() if v["gap"] is not None]
        bands = [v["band_psnr"] for v in per.values() if v["band_psnr"] is not None]
        row["seam_gap"] = sum(gaps) / len(gaps) if gaps else None
        row["seam_band"] = sum(bands) / len(bands) if bands else None
    shared = _load(run / "shared" / "summary.json")
    if shared:
        scenes = {ALIASES.get(k, k): v for k, v in shared["methods"]["model"]["scenes"].items()}
        row["shared"] = {name: scenes[name]["psnr"] for name in SHARED if name in scenes}
        row["shared_ssim"] = {name: scenes[name]["ssim"] for name in SHARED if name in scenes}
        for key, metric in (("shared_sharp", "sharpness"), ("shared_edge_p", "edge_p"), ("shared_edge_r", "edge_r")):
            values = [scenes[n][metric] for n in SHARED if n in scenes and scenes[n].get(metric) is not None]
            row[key] = sum(values) / len(values) if values else None
    proc = _load(run / "proc.json")
    if proc:
        row["proc_psnr"] = proc["psnr"]["all"]["model"]
    done = run / "DONE"
    row["checkpoint"] = done.read_text().strip() if done.exists() else None
    return row


def render_ms(checkpoints: dict[str, str], repeats: int) -> dict[str, float]:
    """Min CPU ms of one 256² render (encode excluded) per checkpoint, interleaved."""
    from pipelines.cli.scenes import scene_for
    from pointweave.pretrained import load_model
    from pointweave.views import prepare_views

    torch.set_num_threads(1)
    scene = scene_for(REPO.parent / "shared" / "data" / "middlebury_templeRing", REPO / "out" / ".pointweave_scenes")
    ctx, tgt, _ = prepare_views(scene, [0, 2], [1], size=(256, 256))
    models = {name: load_model(None, ck)[0] for name, ck in checkpoints.items()}
    best = {name: float("inf") for name in models}
    with torch.inference_mode():
        points = {name: m.encode(ctx) for name, m in models.items()}
        for _ in range(repeats + 1):  # the first round warms up
            for name, model in models.items():
                t0 = time.process_time()
                model.render(points[name], tgt.cameras)
                best[name] = min(best[name], (time.process_time() - t0) * 1e3)
    return best


def draw_curves(specs: list[str], path: Path) -> None:
    """The trainer's validation PSNR (its held-out procedural samples) per step, one line per run."""
    import csv

    from pipelines.evaluation.plots import line_plot

    series = {}
    for spec in specs:
        label, _, run = spec.rpartition("=")
        rows = list(csv.DictReader(open(Path(run) / "val_log.csv", newline="")))
        series[label or Path(run).name] = ([int(r["step"]) for r in rows], [float(r["psnr"]) for r in rows])
    path.parent.mkdir(parents=True, exist_ok=True)
    line_plot(path, series, title="procedural validation, 128²", xlabel="fine-tuning step from stage 4",
              ylabel="PSNR (dB)")


def _f(value, digits: int = 2) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--labels", nargs="*", default=None, help="a description per run (default: its folder name)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-time", action="store_true")
    p.add_argument("--train-runs", nargs="*", default=[], metavar="LABEL=RUN_DIR",
                   help="training run folders whose val_log.csv to draw as val_curves.png")
    p.add_argument("-o", "--out", type=Path, default=REPO / "out" / "ablation")
    args = p.parse_args(argv)
    if args.train_runs:
        draw_curves(args.train_runs, args.out / "val_curves.png")
    rows = [collect(run) for run in args.runs]
    labels = args.labels or [r["name"] for r in rows]
    if not args.no_time:
        cks = {r["name"]: r["checkpoint"] for r in rows if r.get("checkpoint")}
        times = render_ms(cks, args.repeats)
        for r in rows:
            r["render_ms"] = times.get(r["name"])
    base = rows[0].get("render_ms")
    head = ("| run | held-out captures PSNR (SSIM, sharp, edge P/R) | seam band / gap | "
            + " | ".join(SHORT.get(n, n) for n in SHARED) + " | procedural | render ms (× first) |")
    lines = [head, "|---" * (5 + len(SHARED)) + "|"]
    for label, r in zip(labels, rows, strict=True):
        shared = r.get("shared", {})
        ms = r.get("render_ms")
        ratio = f" ({ms / base:.2f}×)" if ms and base else ""
        lines.append(f"| {label} | {_f(r.get('val_psnr'))} ({_f(r.get('val_ssim'), 3)}, {_f(r.get('val_sharp'))}, "
                     f"{_f(r.get('val_edge_p'))}/{_f(r.get('val_edge_r'))}) | "
                     f"{_f(r.get('seam_band'))} / {_f(r.get('seam_gap'))} | "
                     + " | ".join(_f(shared.get(n)) for n in SHARED)
                     + f" | {_f(r.get('proc_psnr'))} | {_f(ms, 0)}{ratio} |")
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(text + "\n")
    (args.out / "table.json").write_text(json.dumps({"labels": labels, "rows": rows}, indent=1))
    print(text)
    print(json.dumps({"labels": labels, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
