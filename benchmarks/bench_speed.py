#!/usr/bin/env python3
"""Render/encode speed of this tree against another commit's tree, side by side in one run.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_speed.py --base /work/base_b964403 [--rounds 2]

Every measurement runs in a fresh subprocess (``PYTHONPATH`` = the tree, one thread, CPU time
``time.process_time``: other processes on a loaded machine inflate it far less than wall time),
alternating base and new, and keeps the minimum per tree over ``--rounds``:

* ``flythrough``: Middlebury templeRing (the cached Scene), 4 context views encoded at 256², 8
  frames along ``--trajectory interpolate`` at 256², K = 5 and K = 20; per-frame render time and
  the per-stage shares (``render(timings=...)`` on the same CPU clock);
* ``frame1080``: one 1920x1080 frame from the same points: CPU time and peak RSS
  (``ru_maxrss`` of that process, the model and the points included);
* ``encode512``: encoding 2 context views at 512² and at 1024x768.

Prints one JSON object (also written to ``--out``) and a table. Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCENE = Path(os.environ.get("POINTWEAVE_BENCH_SCENE", "/work/cache/sets/templeRing"))
STAGES = ("knn", "attention", "retrieval", "decoder")


# ----------------------------------------------------------------------------- worker (runs in the tree under test)
def _interpolate():
    """The trajectory helper, wherever this tree keeps it (pipelines/ was split into rooms)."""
    import importlib

    for name in ("pipelines.render.trajectories", "pipelines.trajectories"):
        try:
            return importlib.import_module(name).interpolate
        except ImportError:
            continue
    raise SystemExit("no pipelines trajectories module in this tree")


def _setup(size: tuple[int, int], views: int):
    import numpy as np
    import torch

    from ingest.select import select_context
    from pointweave.pretrained import load_model
    from pointweave.scene import Scene
    from pointweave.views import fit_intrinsics, prepare_views

    torch.set_num_threads(1)
    import pointweave.model.pointweave as pw

    pw.STAGE_CLOCK = time.process_time
    scene = Scene.load(SCENE, check_images=False)
    # the same weights in both trees (the shipped ones changed after b964403; timings do not depend on them)
    model, _ = load_model("cpu", checkpoint=os.environ.get("POINTWEAVE_BENCH_WEIGHTS") or None)
    context = select_context(scene, views)
    ctx, _, sim = prepare_views(scene, context, size=size)
    w2c_all = sim.w2c_to_normalized(torch.from_numpy(scene.w2c_array()))
    K_all = torch.from_numpy(np.stack([fit_intrinsics(v.K, v.height, v.width, *size) for v in scene.views]))
    return torch, model, ctx, w2c_all, K_all


def _cams(torch, w2c, K, H, W):
    from pointweave.cameras import Cameras

    return Cameras(K.to(torch.float32).view(1, 1, 3, 3), w2c.to(torch.float32).view(1, 1, 4, 4), H, W)


def worker_flythrough(ks: list[int], frames: int, precision: str | None = None) -> dict:
    torch, model, ctx, w2c_all, K_all = _setup((256, 256), 4)
    import numpy as np

    n = w2c_all.shape[0]
    keys = np.unique(np.round(np.linspace(0, n - 1, max(2, min(n, frames // 4 if frames >= 8 else 2)))).astype(int))
    w2c, K = _interpolate()(w2c_all[keys], K_all[keys], frames)
    out: dict = {"frames": frames}
    with torch.inference_mode():
        t0 = time.process_time()
        pts = model.encode(ctx)
        out["encode_s"] = time.process_time() - t0
        out["points"] = int(pts.num_points)
        model.render(pts, _cams(torch, w2c[0], K[0], 256, 256), K=max(ks))  # warm-up
        for k in ks:
            stages: dict[str, float] = {}
            t0 = time.process_time()
            for f in range(frames):
                if precision:  # trees from before RenderOptions.decoder_precision never get here
                    from pointweave.options import RenderOptions

                    model.render(pts, _cams(torch, w2c[f], K[f], 256, 256), RenderOptions(decoder_precision=precision),
                                 K=k, timings=stages)
                else:
                    model.render(pts, _cams(torch, w2c[f], K[f], 256, 256), K=k, timings=stages)
            dt = (time.process_time() - t0) / frames
            out[f"K{k}"] = {"render_ms": dt * 1e3,
                            "stages_ms": {s: stages.get(s, 0.0) / frames * 1e3 for s in stages}}
    return out


def worker_frame1080() -> dict:
    torch, model, ctx, w2c_all, K_all = _setup((256, 256), 4)
    from pointweave.views import fit_intrinsics

    with torch.inference_mode():
        pts = model.encode(ctx)
        v = 3
        import numpy as np

        from pointweave.scene import Scene

        scene = Scene.load(SCENE, check_images=False)
        Kv = torch.from_numpy(np.asarray(fit_intrinsics(scene.views[v].K, scene.views[v].height,
                                                        scene.views[v].width, 1080, 1920)))
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        hwm_reset = _reset_peak_rss()  # so the render's own peak is read apart from the encode's
        stages: dict[str, float] = {}
        t0 = time.process_time()
        img = model.render(pts, _cams(torch, w2c_all[v], Kv, 1080, 1920), timings=stages).image
        dt = time.process_time() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"render_s": dt, "stages_s": stages, "peak_rss_mb": peak, "rss_before_render_mb": rss0,
            "render_peak_rss_mb": _status_mb("VmHWM") if hwm_reset else None, "shape": list(img.shape)}


def _status_mb(key: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Linux: set the process's peak RSS (VmHWM) to its current RSS (``clear_refs`` 5); False elsewhere."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


ENCODE_SIZES = {"512x512": (512, 512), "1024x768": (768, 1024)}


def worker_encode(repeats: int, sizes: list[str]) -> dict:
    out = {}
    for name in sizes:
        size = ENCODE_SIZES[name]
        torch, model, _, _, _ = _setup(size, 2)
        from ingest.select import select_context
        from pointweave.scene import Scene
        from pointweave.views import prepare_views

        scene = Scene.load(SCENE, check_images=False)
        ctx, _, _ = prepare_views(scene, select_context(scene, 2), size=size)
        best = float("inf")
        with torch.inference_mode():
            model.encode(ctx)  # warm-up
            for _ in range(repeats):
                t0 = time.process_time()
                model.encode(ctx)
                best = min(best, time.process_time() - t0)
        out[name] = {"encode_s": best}
    return out


def worker_renders(out_path: str, triplets: int) -> dict:
    """Eval-style renders (views i, i + 2 as context, i + 1 as target, 256²) of the four real sets, saved to
    ``out_path`` (npz) for :func:`compare_renders`."""
    import numpy as np
    import torch

    from pointweave.scene import Scene
    from pointweave.views import prepare_views

    torch_, model, _, _, _ = _setup((256, 256), 2)
    images = {}
    for name in RENDER_SETS:
        scene = Scene.load(Path("/work/cache/sets") / name, check_images=False)
        step = max(1, (len(scene) - 2) // triplets)
        for i in range(0, min(len(scene) - 2, step * triplets), step):
            ctx, tgt, _ = prepare_views(scene, [i, i + 2], targets=[i + 1], size=(256, 256))
            with torch.inference_mode():
                img = model.render(model.encode(ctx), tgt.cameras).image
            images[f"{name}_{i}"] = img[0, 0].clamp(0, 1).numpy()
            images[f"target:{name}_{i}"] = tgt.images[0, 0].float().numpy()
    np.savez_compressed(out_path, **images)
    return {"renders": len(images)}


RENDER_SETS = ("templeRing", "templeSparseRing", "fox", "fern")


def compare_renders(base: Path, new: Path, triplets: int) -> dict:
    """Max |new − base| per set of eval-style renders with the same weights (the quick PSNR check)."""
    import numpy as np

    out = {}
    files = {}
    for name, tree in (("base", base), ("new", new)):
        files[name] = Path(f"/tmp/bench_speed_renders_{name}.npz")
        _spawn(tree, "renders", ["--renders-out", str(files[name]), "--triplets", str(triplets)])
    a, b = np.load(files["base"]), np.load(files["new"])
    psnr: dict[str, dict[str, list[float]]] = {}
    for key in a.files:
        if key.startswith("target:"):
            continue
        out[key] = float(np.abs(a[key] - b[key]).max())
        target = a[f"target:{key}"]
        for tree, imgs in (("base", a), ("new", b)):
            mse = float(np.mean((np.clip(imgs[key], 0, 1) - np.clip(target, 0, 1)) ** 2))
            psnr.setdefault(key.rsplit("_", 1)[0], {}).setdefault(tree, []).append(-10 * np.log10(max(mse, 1e-12)))
    mean_psnr = {s: {t: float(np.mean(v)) for t, v in d.items()} for s, d in psnr.items()}
    return {"max_abs_diff": out, "worst": max(out.values()) if out else None, "psnr_db": mean_psnr}


def run_worker(args) -> int:
    import pipelines
    import pointweave

    where = {mod.__name__: str(Path(mod.__file__).parent.parent) for mod in (pointweave, pipelines)}
    if args.worker == "flythrough":
        res = worker_flythrough(args.k, args.frames, args.precision)
    elif args.worker == "frame1080":
        res = worker_frame1080()
    elif args.worker == "renders":
        res = worker_renders(args.renders_out, args.triplets)
    else:
        res = worker_encode(args.repeats, args.encode_sizes)
    res["tree"] = where
    try:
        from pointweave.model import kernels
    except ImportError:  # a tree from before the C kernels
        kernels = None
    res["isa"] = kernels.isa() if hasattr(kernels, "isa") else "native"  # trees before the dispatch: -march=native
    print("RESULT " + json.dumps(res))
    return 0


# ----------------------------------------------------------------------------- driver
_WEIGHTS: list[Path] = []  # set by main: the one checkpoint both trees load


def _spawn(tree: Path, worker: str, extra: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               POINTWEAVE_BENCH_WEIGHTS=str(_WEIGHTS[0]))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", worker, *extra]
    proc = subprocess.run(cmd, env=env, cwd=str(tree), capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise SystemExit(f"{worker} in {tree} failed:\n{proc.stderr[-3000:]}")
    res = json.loads(lines[-1][7:])
    if Path(res["tree"]["pointweave"]).resolve() != tree.resolve():
        raise SystemExit(f"{worker}: imported {res['tree']} instead of {tree}")
    return res


def _better(a: dict | None, b: dict, key) -> dict:
    return b if a is None or key(b) < key(a) else a


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", choices=("flythrough", "frame1080", "encode", "renders"), help=argparse.SUPPRESS)
    ap.add_argument("--renders-out", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--new-only-bf16", action="store_true",
                    help="also time the new tree's fly-through with the bfloat16 decoder (--decoder-precision)")
    ap.add_argument("--encode-sizes", nargs="+", default=["512x512"], choices=sorted(ENCODE_SIZES),
                    help=argparse.SUPPRESS)
    ap.add_argument("--new-only-encode", nargs="*", default=["1024x768"], choices=sorted(ENCODE_SIZES),
                    help="encode sizes timed in the new tree only (b964403 needs ~15 GB for a 1024x768 pair: "
                         "its window attention materializes every score matrix)")
    ap.add_argument("--triplets", type=int, default=3, help="eval triplets per real set for --compare-renders")
    ap.add_argument("--compare-renders", action="store_true",
                    help="only: eval-style renders of the four real sets, base vs new, max |difference|")
    ap.add_argument("--isa", choices=("auto", "avx512", "avx2", "portable"), default="auto",
                    help="force the C kernels' instruction set in both trees ($POINTWEAVE_KERNEL_ISA; trees from "
                         "before the dispatch build with -march=native)")
    ap.add_argument("--base", type=Path, default=Path("/work/base_b964403"))
    ap.add_argument("--new", type=Path, default=REPO)
    ap.add_argument("--weights", type=Path, default=None,
                    help="checkpoint rendered by both trees (default: the base tree's shipped cpu.pt, which a newer "
                         "tree reads too; newer weights carry config fields an older tree refuses)")
    ap.add_argument("--k", nargs="+", type=int, default=[5, 20])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip", nargs="*", default=[], choices=("flythrough", "frame1080", "encode"))
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench" / "bench_speed.json")
    args = ap.parse_args(argv)
    if args.isa != "auto":
        os.environ["POINTWEAVE_KERNEL_ISA"] = args.isa  # the workers inherit it
    if args.worker:
        return run_worker(args)
    _WEIGHTS[:] = [args.weights or args.base / "pointweave" / "weights" / "cpu.pt"]
    if not _WEIGHTS[0].is_file():
        raise SystemExit(f"{_WEIGHTS[0]}: no such checkpoint; pass --weights with one both trees can load")
    if args.compare_renders:
        res = compare_renders(args.base, args.new, args.triplets)
        print(json.dumps(res))
        for key, d in res["max_abs_diff"].items():
            print(f"{key:<24} max |new - base| {d:.2e}")
        for name, d in res["psnr_db"].items():
            print(f"{name:<18} PSNR base {d['base']:.4f} dB  new {d['new']:.4f} dB  diff {d['new'] - d['base']:+.4f}")
        return 0
    trees = {"base": args.base, "new": args.new}
    best: dict[str, dict[str, dict | None]] = {w: {"base": None, "new": None}
                                               for w in ("flythrough", "frame1080", "encode") if w not in args.skip}
    keys = {"flythrough": lambda r: r[f"K{args.k[-1]}"]["render_ms"], "frame1080": lambda r: r["render_s"],
            "encode": lambda r: r["512x512"]["encode_s"]}
    extra = {"flythrough": ["--k", *map(str, args.k), "--frames", str(args.frames)], "frame1080": [],
             "encode": ["--repeats", str(args.repeats), "--encode-sizes", "512x512"]}
    for rnd in range(args.rounds):
        for worker in best:
            for name in (("base", "new") if rnd % 2 == 0 else ("new", "base")):
                t0 = time.time()
                res = _spawn(trees[name], worker, extra[worker])
                print(f"round {rnd} {worker:<10} {name:<4} {time.time() - t0:6.0f} s wall", file=sys.stderr)
                if worker == "flythrough":  # keep the per-K minimum
                    prev = best[worker][name]
                    if prev is not None:
                        for k in args.k:
                            if prev[f"K{k}"]["render_ms"] < res[f"K{k}"]["render_ms"]:
                                res[f"K{k}"] = prev[f"K{k}"]
                    best[worker][name] = res
                else:
                    best[worker][name] = _better(best[worker][name], res, keys[worker])
    if "flythrough" in best and args.new_only_bf16:
        bf16 = _spawn(args.new, "flythrough", extra["flythrough"] + ["--precision", "bfloat16"])
        best["flythrough_bf16"] = {"new": bf16}
    if "encode" in best and args.new_only_encode:
        res = _spawn(args.new, "encode", ["--repeats", "1", "--encode-sizes", *args.new_only_encode])
        best["encode"]["new"].update({k: v for k, v in res.items() if k != "tree"})
    report = {"clock": "process_time, 1 thread", "rounds": args.rounds, "base": str(args.base), "new": str(args.new),
              "results": best}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(args.out)
    print(json.dumps(report))
    _table(report, args.k)
    return 0


def _table(report: dict, ks: list[int]) -> None:
    res = report["results"]
    isas = {side: {r[side].get("isa") for r in res.values() if side in r} for side in ("base", "new")}
    names = {side: "/".join(sorted(map(str, found))) for side, found in isas.items()}
    print(f"\nC kernels: base {names['base']}, new {names['new']}")
    print(f"{'measure':<34} {'base':>10} {'new':>10} {'speed-up':>9}")
    rows = []
    if "flythrough" in res:
        b, n = res["flythrough"]["base"], res["flythrough"]["new"]
        for k in ks:
            rows.append((f"render ms/frame 256² K={k}", b[f"K{k}"]["render_ms"], n[f"K{k}"]["render_ms"]))
        for k in ks:
            for name, r in (("base", b), ("new", n)):
                st = r[f"K{k}"]["stages_ms"]
                pix = sum(st.get(s, 0.0) for s in ("knn", "attention", "retrieval"))
                print(f"  {name} K={k}: per-pixel stages {100 * pix / r[f'K{k}']['render_ms']:.1f} % of render "
                      + " ".join(f"{s}={v:.1f}ms" for s, v in st.items()))
        print(f"  K={ks[-1]}/K={ks[0]} ratio: base {b[f'K{ks[-1]}']['render_ms'] / b[f'K{ks[0]}']['render_ms']:.2f}, "
              f"new {n[f'K{ks[-1]}']['render_ms'] / n[f'K{ks[0]}']['render_ms']:.2f}")
    if "frame1080" in res:
        b, n = res["frame1080"]["base"], res["frame1080"]["new"]
        rows.append(("1920x1080 frame s", b["render_s"], n["render_s"]))
        print(f"  1080p peak RSS MB: base {b['peak_rss_mb']:.0f}, new {n['peak_rss_mb']:.0f} (process); render alone "
              f"(VmHWM from the encoded points on): new {n.get('render_peak_rss_mb') or float('nan'):.0f}")
    if "flythrough_bf16" in res:
        n16 = res["flythrough_bf16"]["new"]
        for k in ks:
            rows.append((f"render ms/frame 256² K={k} bf16 decoder", res["flythrough"]["base"][f"K{k}"]["render_ms"],
                         n16[f"K{k}"]["render_ms"]))
    if "encode" in res:
        b, n = res["encode"]["base"], res["encode"]["new"]
        for size in ENCODE_SIZES:
            if size in b and size in n:
                rows.append((f"encode 2 views {size} s", b[size]["encode_s"], n[size]["encode_s"]))
            elif size in n:
                print(f"  encode 2 views {size}: new {n[size]['encode_s']:.2f} s (base not run)")
    for name, bv, nv in rows:
        print(f"{name:<34} {bv:>10.2f} {nv:>10.2f} {bv / nv:>8.2f}x")


if __name__ == "__main__":
    sys.exit(main())
