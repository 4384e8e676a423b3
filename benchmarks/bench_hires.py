#!/usr/bin/env python3
"""High-resolution fly-throughs: time per frame and popping at context switches, several ways, in one run.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_hires.py SCENE --size 1280x720 --frames 120 \\
        --variants transfer dominant off --threads 2 [--base /path/to/an/older/tree] --out out/hires

Each variant is a fresh process running ``pointweave flythrough SCENE --size ... --frames ...`` (per-frame
context, the default transition and geometry): ``transfer`` (the default: the network at the encode size's
long side, the detail from the photos, every set of a cross-fade frame lifted), ``dominant`` (a cross-fade
frame blends the working-size renders and lifts the heavier set only), ``off`` (the network at the video
size, as before detail transfer), and ``base`` (``--base``: the same command in another checkout). Prints,
per variant, wall time per frame (render, and encode + render), the estimate printed before rendering
against the actual time, and the largest consecutive-frame change at switches against elsewhere (a pop
shows as the first above the second). Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_variant(name: str, tree: Path, scene: Path, out: Path, args) -> dict:
    video = out / f"{name}.mp4"
    cmd = [sys.executable, "-m", "pipelines.cli", "flythrough", str(scene), "-o", str(video), "--frames",
           str(args.frames), "--overwrite", "--json"]
    if args.size:
        cmd += ["--size", args.size]
    if name == "off":
        cmd += ["--detail", "off"]
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    if name == "dominant":  # a level the CLI does not name: set in the child before it renders
        cmd = [sys.executable, "-c", "import sys, dataclasses; import pointweave.model.detail as d; "
               "d.DETAIL_LEVELS['transfer'] = dataclasses.replace(d.DETAIL_LEVELS['transfer'], blend='dominant'); "
               "from pipelines.cli.entry import main; sys.argv = ['pointweave'] + sys.argv[1:]; sys.exit(main())",
               *cmd[3:]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=str(tree), env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{name}: failed\n{proc.stderr[-3000:]}")
    summary = json.loads(proc.stdout)
    steps = summary.get("frame_steps") or {}
    frames = summary["frames"]
    stages = summary["stages_s"]
    return {"variant": name, "tree": str(tree), "size": summary.get("video_size"), "frames": frames,
            "wall_s": wall, "render_s_per_frame": stages["render"] / frames,
            "encode_render_s_per_frame": (stages["render"] + stages["encode"]) / frames,
            "estimate_s": (summary.get("estimate") or {}).get("estimate_s"),
            "encode_render_s": stages["render"] + stages["encode"],
            "max_step_at_switch": steps.get("max_at_switch"), "max_step_elsewhere": steps.get("max_elsewhere")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--size", default="1280x720", help="WxH, or '' for the default size")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=["transfer", "dominant"],
                    choices=("transfer", "dominant", "off", "base"))
    ap.add_argument("--base", type=Path, default=None, help="another checkout, run as variant 'base'")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "hires")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.variants:
        tree = args.base if name == "base" else REPO
        if tree is None:
            raise SystemExit("variant 'base' needs --base")
        rows.append(run_variant(name, tree, args.scene.resolve(), args.out.resolve(), args))
        row = rows[-1]
        print(f"{name:<9} {row['size']} render {row['render_s_per_frame']:.2f} s/frame, encode+render "
              f"{row['encode_render_s_per_frame']:.2f} s/frame, wall {row['wall_s']:.0f} s; estimate "
              f"{row['estimate_s'] or float('nan'):.0f} s vs {row['encode_render_s']:.0f} s; max step at switch "
              f"{row['max_step_at_switch'] or float('nan'):.4f} vs elsewhere "
              f"{row['max_step_elsewhere'] or float('nan'):.4f}",
              flush=True)
    (args.out / "bench_hires.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
