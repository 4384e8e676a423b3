"""50 MP photos through `ingest`: time and peak memory, with the bounded decode and with a full one.

    OMP_NUM_THREADS=1 python benchmarks/bench_huge_photos.py [--source ../shared/data/train/et_toy/images]
        [--photos 4] [--size 8000x6000] [--work /tmp/huge_photos] [-o out/huge_photos]

Makes ``--photos`` JPEGs of ``--size`` (default 8000x6000, 48 MP) in ``--work`` (never in the
repository) by upscaling consecutive photos of a real capture and adding sensor-like grain (so the
JPEGs are as large as a camera's and SfM still has real 3-D structure), then ingests them twice,
each in a fresh child process: ``bounded`` (the default: JPEGs decoded at reduced scale,
:mod:`ingest.photo_load`) and ``full`` (every pixel decoded to float32 first, as before). Prints
JSON and a table: peak RSS of the child (``VmHWM``), its CPU time, registered photos.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipelines.sizes import size_type

# Peak RSS the bounded ingest of 48 MP photos stays under (documented in ingest/README.md).
RSS_LIMIT_MB = 1024


def make_photos(source: Path, count: int, size: tuple[int, int], work: Path, seed: int = 0) -> list[Path]:
    from pointweave.images import IMAGE_SUFFIXES

    height, width = size
    names = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:count]
    if len(names) < count:
        raise SystemExit(f"{source}: needs {count} photos, has {len(names)}")
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for k, name in enumerate(names):
        target = work / f"huge_{k:02d}.jpg"
        out.append(target)
        if target.is_file():
            continue
        small = cv2.imread(str(name), cv2.IMREAD_COLOR)
        big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        grain = rng.normal(0.0, 4.0, (height, width, 1)).astype(np.float32)
        big = np.clip(big.astype(np.float32) + grain, 0, 255).astype(np.uint8)
        cv2.imwrite(str(target), big, [cv2.IMWRITE_JPEG_QUALITY, 92])
        del big, grain
    return out


def _full_decode(path, max_size):
    """The loader before the bounded decode: every pixel to float32, then resized."""
    from ingest.writer import working_size
    from pointweave.images import load_image

    image = load_image(path)
    h0, w0 = image.shape[:2]
    w, h = working_size(w0, h0, max_size)
    small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return (np.clip(small, 0, 1) * 255 + 0.5).astype(np.uint8), (w0, h0)


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM). Not ``ru_maxrss``: Linux carries that across exec, so
    a spawned child would report the parent's peak (here: making the 48 MP photos)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # not Linux


def _child(folder: str, variant: str, queue) -> None:
    import warnings

    warnings.simplefilter("ignore")
    import ingest.sfm_prepare
    from ingest.photos import SfMConfig, ingest_photos

    if variant == "full":
        ingest.sfm_prepare.load_bounded = _full_decode
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with tempfile.TemporaryDirectory(prefix="huge_scene_") as tmp:
            scene, report = ingest_photos(folder, Path(tmp) / "scene", SfMConfig(progress=False, num_threads=1))
            result = {"registered": len(scene), "load_seconds": report.stage_seconds.get("load"), "status": "ok"}
    except Exception as err:  # a failed variant is a row of the table, not the end of the benchmark
        result = {"registered": 0, "status": f"{type(err).__name__}: {str(err).splitlines()[0]}"}
    result.update(cpu_seconds=round(time.process_time() - c0, 1), wall_seconds=round(time.perf_counter() - t0, 1),
                  peak_rss_mb=round(peak_rss_mb(), 1))
    queue.put(result)


def run_variant(folder: Path, variant: str) -> dict:
    ctx = mp.get_context("spawn")  # a fresh process: its peak RSS is this variant's alone
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(str(folder), variant, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return {"variant": variant, **result}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "train"
                    / "et_toy" / "images")
    ap.add_argument("--photos", type=int, default=4)
    ap.add_argument("--size", type=size_type(maximum=16384), default=(6000, 8000), metavar="WxH")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "huge_photos")
    ap.add_argument("--variants", nargs="+", default=["bounded", "full"], choices=["bounded", "full"])
    ap.add_argument("-o", "--out", type=Path, default=Path("out/huge_photos"))
    args = ap.parse_args(argv)
    photos = make_photos(args.source, args.photos, args.size, args.work)
    mb = sum(p.stat().st_size for p in photos) / 2**20
    print(f"{len(photos)} photos of {args.size[1]}x{args.size[0]} ({mb:.0f} MB of JPEG) in {args.work}", flush=True)
    rows = []
    for variant in args.variants:
        rows.append(run_variant(args.work, variant))
        print(json.dumps(rows[-1]), flush=True)
    summary = {"photos": len(photos), "size": f"{args.size[1]}x{args.size[0]}", "jpeg_mb": round(mb, 1),
               "rss_limit_mb": RSS_LIMIT_MB, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "huge_photos.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    print("| loader | registered | peak RSS (MB) | CPU (s) | load stage (s) | status |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['registered']}/{len(photos)} | {r['peak_rss_mb']:.0f} | {r['cpu_seconds']:.1f} | "
              f"{r.get('load_seconds') or 0:.1f} | {r['status']} |")
    bounded = next((r for r in rows if r["variant"] == "bounded"), None)
    return 0 if bounded is None or bounded["peak_rss_mb"] < RSS_LIMIT_MB else 1


if __name__ == "__main__":
    sys.exit(main())
