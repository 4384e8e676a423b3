"""Live-render latency of `pointweave view`: ms per frame at the viewer's widths, and the time to full
refinement, through the viewer's own per-camera path (:class:`pipelines.viewer.live.LiveRenderer`:
per-frame context, shared encode cache).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_viewer.py                      # the temple when present
    .venv/bin/python benchmarks/bench_viewer.py --input scenes/mine --widths 64 96 128 256 -o out/bench_viewer.json

Cameras: midway between consecutive capture cameras (rotation slerped), so each frame needs the views
that serve it; the first render of each set (its encode) is timed apart and left out of the per-frame
figure. Wall ms (what the viewer shows) and process CPU ms (steadier on a shared machine; one thread
with ``OMP_NUM_THREADS=1``) per frame. Prints JSON (``-o`` writes it too) and a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

REPO = Path(__file__).resolve().parents[1]

TEMPLE = (REPO / ".." / "shared" / "data" / "middlebury_templeRing").resolve()


def between(w2c: np.ndarray, count: int) -> list[np.ndarray]:
    """``count`` cameras midway between consecutive capture cameras ``(N, 4, 4)``."""
    out = []
    n = len(w2c)
    for i in np.linspace(0, n - 2, count).round().astype(int):
        a, b = w2c[i], w2c[i + 1]
        Ca, Cb = -a[:3, :3].T @ a[:3, 3], -b[:3, :3].T @ b[:3, 3]
        R = Slerp([0, 1], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))(0.5).as_matrix()
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, -R @ (0.5 * (Ca + Cb))
        out.append(M)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--input", default=None, help="a Scene/photo folder/dataset (default: the temple, "
                        "else a procedural scene)")
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 80, 96, 128, 256])
    parser.add_argument("--preview-width", type=int, default=80, help="the viewer's preview width (default 80)")
    parser.add_argument("--cameras", type=int, default=3, help="cameras per width (default 3)")
    parser.add_argument("--repeats", type=int, default=2, help="renders per camera, median taken (default 2)")
    parser.add_argument("--views", type=int, default=2, help="context views per frame (default 2)")
    parser.add_argument("--aspect", type=float, default=None,
                        help="width / height of the view (default: the first photo's; 1 renders 256x256 at 256)")
    parser.add_argument("--K", type=int, default=None)
    parser.add_argument("--untrained", action="store_true")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("-o", "--output", default=None)
    args = parser.parse_args(argv)

    from pipelines.render.config import FlythroughConfig
    from pipelines.viewer.live import LiveRenderer, LiveSettings
    from pipelines.viewer.progressive import refine_widths
    from pipelines.viewer.source import load_source

    tmp = Path(tempfile.mkdtemp(prefix="bench_viewer_"))
    source_path = args.input
    if source_path is None:
        if TEMPLE.exists():
            source_path = str(TEMPLE)
        else:
            from synth.scenes import ProceduralConfig, write_scene

            write_scene(3, tmp / "scene", ProceduralConfig(size=(96, 128), regime_weights={"orbit": 1.0},
                                                           supersample=1), num_views=8)
            source_path = str(tmp / "scene")
    cfg = FlythroughConfig(untrained=args.untrained, checkpoint=args.checkpoint, progress=False, K=args.K)
    t0 = time.perf_counter()
    src = load_source(source_path, cfg, tmp / "ingested")
    load_s = time.perf_counter() - t0
    settings = LiveSettings(K=args.K or src.model.cfg.knn_k, views=min(args.views, len(src.names)))
    live = LiveRenderer(src.model, src.scene, src.similarity, src.encode_size, src.capture_w2c, src.names,
                        src.depth, src.cache, preset_points=src.preset_points, fixed_points=src.fixed_points,
                        settings=settings)
    cams = between(src.capture_w2c.numpy(), args.cameras)
    fov, aspect = float(src.capture_fov[0]), float(args.aspect or src.capture_aspect[0])
    encode_ms = []
    for M in cams:  # encode every set once (timed apart: a live session pays it once per set)
        t = time.perf_counter()
        live.render(M, fov, aspect, 16)
        encode_ms.append(1000 * (time.perf_counter() - t))
    rows = []
    for width in args.widths:
        per_cam, per_cam_cpu = [], []
        for M in cams:
            times, cpu = [], []
            for _ in range(args.repeats):
                c0 = time.process_time()
                times.append(live.render(M, fov, aspect, width).ms)
                cpu.append(1000 * (time.process_time() - c0))
            per_cam.append(float(np.median(times)))
            per_cam_cpu.append(float(np.median(cpu)))
        H = int(round(width / aspect))
        rows.append({"width": width, "height": H, "ms_per_frame": float(np.median(per_cam)),
                     "ms_min": float(np.min(per_cam)), "ms_max": float(np.max(per_cam)),
                     "cpu_ms_per_frame": float(np.median(per_cam_cpu))})
    by_width = {r["width"]: r["ms_per_frame"] for r in rows}
    steps = refine_widths(args.preview_width, max(args.widths))
    totals = []
    for M in cams:  # what the viewer does once the camera stops: every step in turn
        t = time.perf_counter()
        for w in steps:
            live.render(M, fov, aspect, w)
        totals.append(1000 * (time.perf_counter() - t))
    refine = float(np.median(totals))
    preview = args.preview_width
    result = {
        "input": source_path, "views": len(src.names), "encode_size": list(src.encode_size),
        "model": {"preset": src.info.preset, "trained": src.info.trained}, "K": settings.K,
        "context_views_per_frame": settings.views, "threads": torch.get_num_threads(), "aspect": aspect,
        "load_average_1min": os.getloadavg()[0], "load_and_first_encode_s": load_s,
        "first_render_with_encode_ms": encode_ms, "per_width": rows,
        "progressive": {"widths": steps, "time_to_full_ms": refine,
                        "note": "preview + every refinement step rendered in turn once the camera stops"},
        "preview_width": preview,
        "preview_within_500ms": by_width[preview] <= 500.0 if preview in by_width else None,
    }
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"\n{'width':>6} {'height':>6} {'ms/frame':>9} {'min':>7} {'max':>7} {'cpu ms':>7}")
    for r in rows:
        print(f"{r['width']:>6} {r['height']:>6} {r['ms_per_frame']:>9.0f} {r['ms_min']:>7.0f} {r['ms_max']:>7.0f} "
              f"{r['cpu_ms_per_frame']:>7.0f}")
    print(f"time to full refinement ({' -> '.join(map(str, steps))}): {refine:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
