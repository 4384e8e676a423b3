"""Per-frame context against one fixed set: render time per frame with the encodes amortized.

    python benchmarks/bench_context.py [SCENE] [--frames 60] [--size 256x256] [--baseline-repo PATH] [-o out/bench]

Runs ``pointweave flythrough`` on SCENE (default: Middlebury templeRing from ../shared/data) in one go,
one variant after the other on the same machine: per-frame context (the default cross-fade), per-frame
with hard switches (``--blend 0``), ``--fixed-context``, and, with ``--baseline-repo`` (a checkout of
an older PointWeave, e.g. ``git worktree add /tmp/base <commit>``), that version's fly-through, which
encoded one fixed set. Each run is a fresh single-threaded process; besides wall time it reports the
process's CPU time (steady on a busy machine). Prints a table and writes ``context_bench.json``:
seconds in encode and render,
(encode + render) per frame, sets encoded, cache hits, cross-faded frames, and each variant's ratio to
the fixed-set mode.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TEMPLE = (REPO / ".." / "shared" / "data" / "middlebury_templeRing").resolve()


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run(repo: Path, scene: str, out: Path, frames: int, size: str, extra: list[str]) -> dict:
    """One fly-through in a fresh single-threaded process; its summary plus ``cpu_s``, the CPU time
    of the whole process (ffmpeg included), which a busy machine disturbs far less than wall time."""
    cmd = [sys.executable, "-m", "pipelines.cli", "flythrough", scene, "-o", str(out), "--frames", str(frames),
           "--size", size, "--quiet", "--json", "--overwrite", *extra]
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    before = _children_cpu()
    done = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, check=True)
    summary = json.loads(done.stdout[done.stdout.index("{"):])
    summary["cpu_s"] = _children_cpu() - before
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default=str(TEMPLE))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="256x256")
    ap.add_argument("--baseline-repo", default=None)
    ap.add_argument("-o", "--out", default="out/bench")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = [("per-frame", REPO, []), ("per-frame, --blend 0", REPO, ["--blend", "0"]),
                ("--fixed-context", REPO, ["--fixed-context"])]
    if args.baseline_repo:
        variants.append(("baseline (one fixed set)", Path(args.baseline_repo).resolve(), []))
    rows = []
    with tempfile.TemporaryDirectory(prefix="ctxbench_") as tmp:
        for name, repo, extra in variants:
            s = run(repo, args.scene, Path(tmp) / f"v{len(rows)}.mp4", args.frames, args.size,
                    extra + ["--scene-dir", str(Path(tmp) / f"scene{len(rows)}")])
            st, ctx = s["stages_s"], s.get("context", {})
            rows.append({"variant": name, "frames": s["frames"], "encode_s": st["encode"], "render_s": st["render"],
                         "ms_per_frame": 1000 * (st["encode"] + st["render"]) / s["frames"],
                         "render_ms_per_frame": 1000 * st["render"] / s["frames"],
                         "sets_encoded": ctx.get("sets_encoded", 1), "cache_hits": ctx.get("cache_hits"),
                         "blended_frames": ctx.get("blended_frames", 0), "total_s": s["total_s"],
                         "cpu_s": s["cpu_s"], "cpu_ms_per_frame": 1000 * s["cpu_s"] / s["frames"]})
            print(f"{name}: {rows[-1]['ms_per_frame']:.0f} ms/frame wall, {rows[-1]['cpu_ms_per_frame']:.0f} ms/frame "
                  "CPU (whole run)", flush=True)
    fixed = next(r for r in rows if r["variant"] == "--fixed-context")
    for r in rows:
        r["ratio_to_fixed"] = r["ms_per_frame"] / fixed["ms_per_frame"]
        r["cpu_ratio_to_fixed"] = r["cpu_s"] / fixed["cpu_s"]
    (out / "context_bench.json").write_text(json.dumps({"scene": args.scene, "size": args.size, "rows": rows},
                                                       indent=1))
    print(f"| variant ({args.size}, {args.frames} frames) | encode s | render s | (encode+render) ms/frame | "
          "CPU ms/frame (whole run) | sets encoded | cache hits | cross-faded frames | × fixed (wall) | "
          "× fixed (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['encode_s']:.1f} | {r['render_s']:.1f} | {r['ms_per_frame']:.0f} | "
              f"{r['cpu_ms_per_frame']:.0f} | {r['sets_encoded']} | {r['cache_hits']} | {r['blended_frames']} | "
              f"{r['ratio_to_fixed']:.2f} | {r['cpu_ratio_to_fixed']:.2f} |")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
