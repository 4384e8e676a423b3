"""Score a checkpoint against the shipped weights and the nearest view on the real validation captures.

For every capture in ``pipelines.training.real_split.VALIDATION`` (Scenes cached by ``scripts/ingest_train.py``)
and any extra Scene / dataset folders given with ``--sets``: neighbour-view triplets
(``photo_set_index`` with gap 2: views i and i+2 as context, view i+1 as target), at most
``--max-entries`` entries spread over the capture, scored with ``evaluate_scene`` at every
``--sizes`` size. Writes ``summary.json`` and ``table.md`` into ``-o`` and prints the table and a JSON
line. With ``--curve`` the checkpoint's mean PSNR at its training step is appended to
``out/real_eval/curve.json`` and the curve redrawn as ``out/real_eval/curve.png``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/eval_real_split.py --checkpoint runs/real1/last.pt \
        --sizes 128 --max-entries 4 --no-shipped --no-nearest --curve -o out/real_eval/step_0100
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from pipelines.evaluation.evaluate import EvalConfig, evaluate_scene, spread_index, summarize
from pipelines.training.real_split import VALIDATION

REPO = Path(__file__).resolve().parents[1]

DEFAULT_CACHE = Path("/work/cache/train_scenes")
CURVE_DIR = REPO / "out" / "real_eval"


def checkpoint_step(path: str | None) -> int | None:
    if path is None:
        return None
    payload = torch.load(path, map_location="cpu", weights_only=True)
    train = payload.get("train") if isinstance(payload, dict) else None
    return int(train["step"]) if train and "step" in train else None


def fmt(s: dict | None) -> str:
    if not s or s.get("psnr") is None:
        return "—"
    parts = [f"{s['ssim']:.3f}"]
    if s.get("sharpness") is not None:
        parts.append(f"{s['sharpness']:.2f}")
    edge_p, edge_r = s.get("edge_p"), s.get("edge_r")
    if edge_p is not None or edge_r is not None:  # summaries written before the edge measure have neither
        parts.append("/".join("n/a" if v is None else f"{v:.2f}" for v in (edge_p, edge_r)))
    return f"{s['psnr']:.2f} ({', '.join(parts)})"


def table(results: dict, sizes: list[int], names: list[str], columns: list[str]) -> str:
    lines = []
    for size in sizes:
        key = str(size)
        lines += [f"**{size}×{size}**, PSNR dB (SSIM, sharpness = Laplacian variance render / photo, "
                  "edge precision / recall within 2 px), neighbour-view triplets (gap 2)", "",
                  "| capture | entries | " + " | ".join(columns) + " |",
                  "|---|---|" + "---|" * len(columns)]
        for name in names + ["(mean)"]:
            cells, entries = [], "—"
            for col in columns:
                summ = results.get(col, {}).get(key)
                if summ is None:
                    cells.append("—")
                    continue
                s = summ if name == "(mean)" else summ["scenes"].get(name)
                if s is not None and name != "(mean)":
                    entries = str(s["entries"])
                cells.append(fmt(s))
            lines.append(f"| {name} | {entries} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def update_curve(step: int, mean_psnr: float, per_capture: dict[str, float], label: str) -> None:
    from pipelines.evaluation.plots import line_plot

    CURVE_DIR.mkdir(parents=True, exist_ok=True)
    path = CURVE_DIR / "curve.json"
    data = json.loads(path.read_text()) if path.exists() else {"points": []}
    data["points"] = [p for p in data["points"] if not (p["step"] == step and p["label"] == label)]
    data["points"].append({"step": step, "label": label, "psnr": mean_psnr, "captures": per_capture,
                           "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    data["points"].sort(key=lambda p: (p["label"], p["step"]))
    path.write_text(json.dumps(data, indent=1))
    pts = data["points"]
    # the fine-tuning starts from the shipped weights: they are the curve's step 0
    curve = sorted([(0, p["psnr"]) for p in pts if p["label"] == "shipped"][-1:]
                   + [(p["step"], p["psnr"]) for p in pts if p["label"] not in ("shipped", "nearest view")])
    series = {"fine-tuned (step 0 = shipped)": ([x for x, _ in curve], [y for _, y in curve])}
    near = [p["psnr"] for p in pts if p["label"] == "nearest view"]
    if near and curve:
        series["nearest view"] = ([curve[0][0], curve[-1][0]], [near[-1]] * 2)
    line_plot(CURVE_DIR / "curve.png", series, title="real validation captures, 128², gap-2 triplets",
              xlabel="fine-tuning step", ylabel="mean PSNR (dB)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="weights to score beside the shipped ones")
    p.add_argument("--no-shipped", action="store_true", help="skip the shipped weights")
    p.add_argument("--no-nearest", action="store_true", help="skip the nearest-view baseline")
    p.add_argument("--captures", nargs="*", default=list(VALIDATION), help="capture names in --cache")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    p.add_argument("--sets", nargs="*", default=[], help="extra Scene or dataset folders (e.g. ../shared/data/fox)")
    p.add_argument("--sizes", nargs="+", type=int, default=[128, 256])
    p.add_argument("--max-entries", type=int, default=8)
    p.add_argument("--gap", type=int, default=2)
    p.add_argument("--no-sparse-points", action="store_true",
                   help="do not give a sparse-depth model the captures' SfM points (ablation)")
    p.add_argument("--curve", action="store_true", help="append the checkpoint's 128² mean to out/real_eval/curve")
    p.add_argument("--curve-label", default="fine-tuned")
    p.add_argument("-o", "--out", type=Path, default=CURVE_DIR / "latest")
    args = p.parse_args(argv)

    from pipelines.cli.scenes import scene_for
    from pointweave.pretrained import load_model
    from pointweave.scene import Scene

    torch.set_num_threads(1)
    scenes = {name: Scene.load(args.cache / name) for name in args.captures}
    for raw in args.sets:
        scenes[Path(raw).name] = scene_for(Path(raw), REPO / "out" / ".pointweave_scenes")
    models = {}
    if not args.no_shipped:
        models["shipped"] = load_model()[0]
    if args.checkpoint:
        models[args.curve_label] = load_model(None, args.checkpoint)[0]
    if not models and args.no_nearest:
        p.error("nothing to evaluate")
    t0 = time.perf_counter()
    results: dict[str, dict[str, dict]] = {}
    with torch.inference_mode():
        for size in args.sizes:
            cfg_model = EvalConfig(size=(size, size), methods=("model",), grids=0,
                                   sparse_points=not args.no_sparse_points)
            cfg_near = EvalConfig(size=(size, size), methods=("nearest",), grids=0)
            rows_by = {name: [] for name in models}
            rows_near = []
            for scene_name, scene in scenes.items():
                index = spread_index(scene, args.gap, args.max_entries)
                for name, model in models.items():
                    rows_by[name] += evaluate_scene(model, scene, index, cfg_model, scene_name)
                if not args.no_nearest:
                    # the nearest view needs no model; any model object satisfies the signature
                    rows_near += evaluate_scene(next(iter(models.values()), None) or torch.nn.Identity(),
                                                scene, index, cfg_near, scene_name)
            for name, rows in rows_by.items():
                results.setdefault(name, {})[str(size)] = summarize(rows)["model"]
            if rows_near:
                results.setdefault("nearest view", {})[str(size)] = summarize(rows_near)["nearest"]
    seconds = time.perf_counter() - t0
    step = checkpoint_step(args.checkpoint)
    columns = list(results)
    text = table(results, args.sizes, list(scenes), columns)
    meta = {"checkpoint": args.checkpoint, "step": step, "sparse_points": not args.no_sparse_points,
            "captures": list(scenes), "sizes": args.sizes,
            "max_entries": args.max_entries, "gap": args.gap, "seconds": seconds}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    header = f"checkpoint {args.checkpoint} (step {step}); {seconds:.0f} s\n\n"
    (args.out / "table.md").write_text(header + text)
    print(header + text)
    brief = {col: {size: round(r["psnr"], 3) for size, r in by.items()} for col, by in results.items()}
    print(json.dumps({"meta": meta, "mean_psnr": brief}))
    if args.curve and "128" in {str(s) for s in args.sizes}:
        for col in results:
            s = results[col]["128"]
            update_curve(int(step or 0) if col == args.curve_label else 0, s["psnr"],
                         {k: v["psnr"] for k, v in s["scenes"].items()}, col)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
