"""Fly-through benchmark: the time split on Middlebury templeRing and the peak memory of a 1080p frame.

    .venv/bin/python benchmarks/bench_flythrough.py [--frames 120] [--size 256x256] [--checkpoint PATH]

1. ``pointweave flythrough ../shared/data/middlebury_templeRing`` (120 frames at 256x256, ingest
   through the Middlebury importer included) with the stage split: ingest, encode, render per
   frame, video write per frame.
2. The model alone on the same PointSet: ``PointWeave.render`` of one 256x256 target, repeated,
   for the per-frame figure the fly-through should match (it never re-encodes per frame).
3. In a fresh process (so its peak is that frame's): one 1920x1080 frame rendered from the
   exported PLY, with the peak resident memory (``resource.ru_maxrss``), the Python-heap peak
   (``tracemalloc``) and the chunk used.

Writes ``out/bench/flythrough_bench.json`` and prints a table. Uses the shipped weights (random ones only when none
ship: the timings do not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TEMPLE = (REPO / ".." / "shared" / "data" / "middlebury_templeRing").resolve()


def _untrained(checkpoint: str | None) -> bool:
    """Random weights only when neither a checkpoint nor shipped weights exist (timings do not depend on them)."""
    from pointweave.pretrained import DEFAULT_PRESET, shipped_weights_path

    return checkpoint is None and not shipped_weights_path(DEFAULT_PRESET).is_file()


def peak_frame(ply: str, size: tuple[int, int], budget_mb: float, checkpoint: str | None) -> dict:
    """Render one frame from ``ply`` at ``size`` (H, W); report time and memory peaks."""
    import tracemalloc

    import torch

    from pipelines.render.config import FlythroughConfig
    from pipelines.render.frame_loop import choose_chunk, render_frames
    from pipelines.render.inputs import model_for_points
    from pointweave.options import DEFAULT_CHUNK
    from pointweave.ply import load_ply
    from pointweave.views import fit_intrinsics

    points, info = load_ply(ply)
    model, _ = model_for_points(info, FlythroughConfig(checkpoint=checkpoint, untrained=_untrained(checkpoint)))
    H, W = size
    K = torch.from_numpy(fit_intrinsics(points.cameras.K[0, 0].double().numpy(), points.cameras.height,
                                        points.cameras.width, H, W)).unsqueeze(0)
    w2c = points.cameras.w2c[0, :1].double()
    chunk = choose_chunk(H, W, model.cfg.knn_k, budget_mb, DEFAULT_CHUNK["cpu"])
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tracemalloc.start()
    t0 = time.perf_counter()
    frame = next(render_frames(model, points, w2c, K, size, chunk=chunk))
    seconds = time.perf_counter() - t0
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"size": [H, W], "chunk": chunk, "budget_mb": budget_mb, "seconds": seconds,
            "peak_rss_mb": rss_peak, "rss_before_render_mb": rss_before, "python_heap_peak_mb": py_peak / 2**20,
            "frame_shape": list(frame.shape), "finite": bool(torch.isfinite(frame).all())}


def model_only_render(ply: str, size: tuple[int, int], repeats: int, checkpoint: str | None) -> dict:
    """Per-frame time of ``PointWeave.render`` alone on the saved PointSet (after one warm-up)."""
    import torch

    from pipelines.render.config import FlythroughConfig
    from pipelines.render.inputs import model_for_points
    from pointweave.cameras import Cameras
    from pointweave.ply import load_ply
    from pointweave.views import fit_intrinsics

    points, info = load_ply(ply)
    model, _ = model_for_points(info, FlythroughConfig(checkpoint=checkpoint, untrained=_untrained(checkpoint)))
    H, W = size
    K = torch.from_numpy(fit_intrinsics(points.cameras.K[0, 1].double().numpy(), points.cameras.height,
                                        points.cameras.width, H, W)).float().view(1, 1, 3, 3)
    cams = Cameras(K, points.cameras.w2c[:, 1:2].float(), H, W)
    times = []
    with torch.inference_mode():
        model.render(points, cams)
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.render(points, cams)
            times.append(time.perf_counter() - t0)
    times.sort()
    return {"repeats": repeats, "median_ms": 1000 * times[len(times) // 2], "min_ms": 1000 * times[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--size", default="256x256", help="WxH of the templeRing video")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--out", default=str(REPO / "out" / "bench"))
    parser.add_argument("--repeats", type=int, default=5, help="model-only renders to time")
    parser.add_argument("--budget", type=float, default=1024.0, help="render memory budget (MB) for 1080p")
    parser.add_argument("--skip-1080p", action="store_true", help="skip step 3 (minutes on a CPU)")
    parser.add_argument("--peak-frame", nargs=3, metavar=("PLY", "W", "H"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.peak_frame:  # the child process of step 3
        ply, w, h = args.peak_frame
        print(json.dumps(peak_frame(ply, (int(h), int(w)), args.budget, args.checkpoint)))
        return 0

    from pipelines.render.config import FlythroughConfig
    from pipelines.render.flythrough import run_flythrough
    from pipelines.sizes import parse_size

    if not TEMPLE.exists():
        print(f"{TEMPLE} not found: the real photo sets live in ../shared/data beside the checkout", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = parse_size(args.size)
    cfg = FlythroughConfig(frames=args.frames, size=size, checkpoint=args.checkpoint,
                           untrained=_untrained(args.checkpoint), ply=str(out / "temple_points.ply"),
                           scene_dir=str(out / "temple_scene"), reingest=True, overwrite=True, progress=True)
    summary = run_flythrough(TEMPLE, out / "temple.mp4", cfg)
    ply = str(out / "temple_points.ply")
    model_only = model_only_render(ply, size, args.repeats, args.checkpoint)
    st = summary["stages_s"]
    n = summary["frames"]
    result = {
        "scene": str(TEMPLE), "frames": n, "video_size": summary["video_size"],
        "context_views": summary["context_views"],
        "points": summary["points"], "model": summary["model"], "device": summary["device"],
        "ingest_s": st["ingest"], "load_model_s": st["load_model"], "encode_s": st["encode"],
        "trajectory_s": st["trajectory"], "render_ms_per_frame": 1000 * st["render"] / n,
        "video_write_ms_per_frame": 1000 * st["video"] / n, "total_s": summary["total_s"],
        "model_only_render_ms": model_only, "model_render_stages_s": summary["model_render_stages_s"],
    }
    (out / "flythrough_bench.json").write_text(json.dumps(result, indent=1))  # steps 1-2 even if 3 is cut short
    peak = None
    if not args.skip_1080p:
        child = [sys.executable, __file__, "--peak-frame", ply, "1920", "1080", "--budget", str(args.budget)]
        if args.checkpoint:
            child += ["--checkpoint", args.checkpoint]
        run = subprocess.run(child, check=True, capture_output=True, text=True)
        peak = json.loads(run.stdout.strip().splitlines()[-1])
        result["frame_1080p"] = peak
        (out / "flythrough_bench.json").write_text(json.dumps(result, indent=1))
    print(f"\ntempleRing fly-through, {n} frames at {size[1]}x{size[0]}, {len(summary['context_views'])} context "
          f"views, {summary['points']} points, device {summary['device']}")
    print(f"  ingest             {st['ingest']:8.2f} s")
    print(f"  encode (once)      {st['encode']:8.2f} s")
    print(f"  render per frame   {1000 * st['render'] / n:8.1f} ms   (model alone: {model_only['median_ms']:.1f} ms)")
    print(f"  video write/frame  {1000 * st['video'] / n:8.1f} ms")
    print(f"  total              {summary['total_s']:8.2f} s")
    if peak:
        print(f"1920x1080 frame: {peak['seconds']:.1f} s, peak RSS {peak['peak_rss_mb']:.0f} MB "
              f"(before render {peak['rss_before_render_mb']:.0f} MB), chunk {peak['chunk']} px")
    print(f"wrote {out / 'flythrough_bench.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
