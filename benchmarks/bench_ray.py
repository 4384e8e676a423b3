#!/usr/bin/env python3
"""Fly-throughs on Ray against one process: the same PNG frames, and the wall time of each, side by side.

    .venv/bin/python benchmarks/bench_ray.py /work/cache/train_scenes/kermit --frames 120 --size 320x240 \\
        --out out/bench_ray

Runs ``pointweave flythrough SCENE --output-format images --json`` twice, each a fresh process: ``single``
with ``--single-threads`` torch threads (default 2: every core of a 2-core machine in one process), then
``ray`` with ``--ray auto`` (a local Ray, one worker per core, one torch thread each) under
``OMP_NUM_THREADS=1``, so both use the same cores. Prints, per run, the wall time of the whole command and its
stage table (the Ray run's ``workers`` stage: starting Ray and the workers, shipping the model), per worker
the frames it rendered, its busy seconds, its encodes and the sets it encoded on the side for the refinement
memo; then whether every frame is identical (the PNGs compared as arrays) to a single process with the
workers' one thread (run too when ``--single-threads`` is not 1: torch's sums round differently with
another thread count, so that one may differ in a few pixels, by more where a hard test flips). Needs
``pip install -e '.[cluster]'``. Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pipelines.render.frame_sinks import read_png_frames

REPO = Path(__file__).resolve().parents[1]


def run(name: str, scene: Path, out: Path, threads: int, extra: list[str], args) -> dict:
    frames = out / name
    cmd = [sys.executable, "-m", "pipelines.cli", "flythrough", str(scene), "-o", str(frames), "--frames",
           str(args.frames), "--output-format", "images", "--overwrite", "--json", "--quiet", *extra, *args.extra]
    if args.size:
        cmd += ["--size", args.size]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=str(REPO), env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{name}: failed\n{proc.stderr[-3000:]}")
    summary = json.loads(proc.stdout)
    return {"run": name, "threads": threads, "command": " ".join(cmd[1:]), "wall_s": wall,
            "stages_s": summary["stages_s"], "total_s": summary["total_s"], "frames": summary["frames"],
            "video_size": summary["video_size"], "sets_encoded": summary["context"]["sets_encoded"],
            "distinct_sets": summary["context"]["distinct_sets"], "evicted": summary["context"]["evicted"],
            "ray": summary.get("ray"), "folder": str(frames)}


def report(row: dict) -> None:
    stages = ", ".join(f"{k} {v:.1f}" for k, v in row["stages_s"].items() if v >= 0.05)
    print(f"{row['run']:<7} {row['threads']} thread(s)/process: wall {row['wall_s']:.1f} s ({row['frames']} frames "
          f"{row['video_size'][1]}x{row['video_size'][0]}, {row['sets_encoded']} encodes of "
          f"{row['distinct_sets']} sets, {row['evicted']} evicted); stages: {stages}", flush=True)
    for w in (row["ray"] or {}).get("per_worker", []):
        print(f"        worker frames {w['frames'][0]}-{w['frames'][1] - 1}: busy {w['busy_s']:.1f} s "
              f"(encode {w['encode_s']:.1f} s), {w['sets_encoded']} encodes, {w['memo_warmups']} memo warm-ups, "
              f"{w['threads']} thread(s)", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--size", default="320x240", help="WxH, or '' for the default size")
    ap.add_argument("--single-threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_ray")
    ap.add_argument("extra", nargs="*", help="more flythrough options for both runs (after --)")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene = args.scene.resolve()
    rows = [run("single", scene, out, args.single_threads, [], args)]
    report(rows[-1])
    if args.single_threads != 1:  # the workers' thread count: the frames to match bit for bit
        rows.append(run("single1", scene, out, 1, [], args))
        report(rows[-1])
    rows.append(run("ray", scene, out, 1, ["--ray", "auto"], args))
    report(rows[-1])
    frames = {row["run"]: read_png_frames(row["folder"]) for row in rows}
    ray_frames = frames["ray"]
    result = {"scene": str(scene), "runs": rows}
    for name in [row["run"] for row in rows[:-1]]:
        other = frames[name]
        same = other.shape == ray_frames.shape and np.array_equal(other, ray_frames)
        differing = (int((other != ray_frames).reshape(len(other), -1).any(1).sum())
                     if other.shape == ray_frames.shape else None)
        largest = int(np.abs(other.astype(int) - ray_frames).max()) if differing else 0
        result[f"identical_to_{name}"] = same
        print(f"ray frames identical to {name}: {same} ({len(other)} frames"
              f"{'' if same else f', {differing} differ, by at most {largest}/255'})", flush=True)
    speedup = rows[0]["wall_s"] / rows[-1]["wall_s"]
    print(f"wall single ({args.single_threads} threads) {rows[0]['wall_s']:.1f} s vs ray {rows[-1]['wall_s']:.1f} s: "
          f"{speedup:.2f}x", flush=True)
    result["speedup_wall"] = speedup
    same = result["identical_to_single1" if args.single_threads != 1 else "identical_to_single"]
    (out / "bench_ray.json").write_text(json.dumps(result, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
