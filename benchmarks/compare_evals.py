"""Two or more ``pointweave eval`` outputs side by side: per scene PSNR, SSIM, edge precision and recall, and the
differences to the first.

    python benchmarks/compare_evals.py out/geometry/before out/geometry/after [...] [--labels before after]
        [--method model] [--reference-method nearest] [-o table.md]

Each folder holds the ``summary.json`` that ``pointweave eval`` writes. ``--reference-method`` adds that method's
PSNR and SSIM from the first folder (e.g. the nearest photo). Prints the markdown table; ``-o`` also writes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load(folder: str) -> dict:
    path = Path(folder) / "summary.json"
    try:
        return json.loads(path.read_text())["methods"]
    except (OSError, KeyError, json.JSONDecodeError) as err:
        raise SystemExit(f"{path}: not a pointweave eval summary ({err}); run pointweave eval -o {folder}") from None


def fmt(value, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def table(runs: list[dict], labels: list[str], method: str, reference: str | None) -> str:
    scenes = list(runs[0][method]["scenes"])
    head = ["scene"]
    if reference:
        head.append(f"{reference} PSNR (SSIM)")
    head += [f"{label} PSNR (SSIM) [edge P / R]" for label in labels]
    head += [f"Δ {label} dB (edge P)" for label in labels[1:]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for scene in scenes + ["(mean)"]:
        def stats(run, m=method, scene=scene):
            return run[m] if scene == "(mean)" else run[m]["scenes"].get(scene)
        row = [scene]
        if reference:
            r = stats(runs[0], reference)
            row.append(f"{fmt(r['psnr'], 2)} ({fmt(r['ssim'], 3)})" if r else "n/a")
        cells = [stats(run) for run in runs]
        for s in cells:
            row.append("n/a" if s is None else f"{fmt(s['psnr'], 2)} ({fmt(s['ssim'], 3)}) "
                       f"[{fmt(s.get('edge_p'), 3)} / {fmt(s.get('edge_r'), 3)}]")
        base = cells[0]
        for s in cells[1:]:
            if s is None or base is None:
                row.append("n/a")
                continue
            dp = None if s.get("edge_p") is None or base.get("edge_p") is None else s["edge_p"] - base["edge_p"]
            row.append(f"{s['psnr'] - base['psnr']:+.2f} ({'n/a' if dp is None else f'{dp:+.3f}'})")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--labels", nargs="+", default=None)
    ap.add_argument("--method", default="model")
    ap.add_argument("--reference-method", default=None)
    ap.add_argument("-o", "--out", default=None)
    args = ap.parse_args(argv)
    labels = args.labels or [Path(f).name for f in args.folders]
    if len(labels) != len(args.folders):
        raise SystemExit(f"--labels: {len(labels)} labels for {len(args.folders)} folders")
    text = table([load(f) for f in args.folders], labels, args.method, args.reference_method)
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
