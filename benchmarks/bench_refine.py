"""What geometry refinement costs: fly-through wall time per setting side by side, and seconds per refined photo.

    python benchmarks/bench_refine.py SCENE [-o out/bench_refine] [--frames 120] [--settings off full:0.1 ...]

1. For each setting ``LEVEL[:AGREEMENT]`` (``off``, ``fast``, ``full``, ``full:0.1`` = ``--refine full
   --agreement 0.1``), one ``pointweave flythrough SCENE`` (default path, per-frame context, PNG frames so no
   encoder time is measured) in a fresh single-threaded process, one after the other on the same machine:
   wall seconds, the process's CPU seconds, and the ratio to the first setting. The frames and contact sheet
   stay under ``-o/<setting>/`` to be looked at.
2. In this process: the refinement's own cost per photo, the median over ``--repeats`` encodes of one
   two-view set with and without it, divided by the two views.

Writes ``bench_refine.json`` and ``bench_refine.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def parse_setting(text: str) -> tuple[str, str | None]:
    level, _, agreement = text.partition(":")
    return level, (agreement or None)


def run_flythrough(scene: str, out: Path, level: str, agreement: str | None, frames: int) -> dict:
    cmd = [str(REPO / ".venv" / "bin" / "pointweave"), "flythrough", scene, "-o", str(out / "frames"),
           "--output-format", "images", "--frames", str(frames), "--refine", level, "--overwrite", "--quiet"]
    if agreement is not None:
        cmd += ["--agreement", agreement]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"flythrough failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def per_photo_cost(scene_path: str, level: str, agreement: str | None, repeats: int) -> float:
    import statistics

    import torch

    from pipelines.cli.scenes import scene_for
    from pointweave.model.refine import support_count
    from pointweave.pretrained import load_model
    from pointweave.views import prepare_with_support

    torch.set_num_threads(1)
    scene = scene_for(Path(scene_path), REPO / "out" / ".pointweave_scenes")
    model, base = load_model(refine="off", agreement="off")
    _, info = load_model(refine=level, agreement=agreement or "off")
    ctx, _, support, _ = prepare_with_support(scene, [0, 1], support_count=max(1, support_count(info.options)),
                                              size=(256, 256))

    def timed(options) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            with torch.inference_mode():
                model.encode(ctx, options, support)
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    timed(base.options)  # warm-up
    return (timed(info.options) - timed(base.options)) / 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("-o", "--out", default=str(REPO / "out" / "bench_refine"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--settings", nargs="+", default=["off", "full:0.1"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for text in args.settings:
        level, agreement = parse_setting(text)
        row = {"setting": text, **run_flythrough(args.scene, out / text.replace(":", "_"), level, agreement,
                                                 args.frames)}
        if level != "off":
            row["refine_s_per_photo"] = per_photo_cost(args.scene, level, agreement, args.repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
    first = rows[0]
    lines = ["| setting | wall s | CPU s | wall × first | refine s / photo |", "|---|---|---|---|---|"]
    for row in rows:
        per = row.get("refine_s_per_photo")
        lines.append(f"| {row['setting']} | {row['wall_s']:.1f} | {row['cpu_s']:.1f} | "
                     f"{row['wall_s'] / first['wall_s']:.2f} | {'—' if per is None else f'{per:.2f}'} |")
    (out / "bench_refine.json").write_text(json.dumps({"scene": args.scene, "frames": args.frames, "rows": rows},
                                                      indent=1))
    (out / "bench_refine.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
