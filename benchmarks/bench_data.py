"""How fast the procedural data is: generation time per sample, and pool vs on-the-fly throughput.

    python benchmarks/bench_data.py [--sizes 64 128 256] [--samples 12] [--workers 2] [--json out.json]

Prints one JSON object and a table. Generation is timed single-threaded (as in a data-loader
worker) for 3-view samples (2 context + 1 target). Throughput is steady-state samples/s
delivered as collated batches of 4 (after the first batch, whose wait is reported apart) by:
in-process generation, DataLoader workers generating on the fly, and a pre-generated pool
read in process and by workers. The machine's load average is recorded: on a shared 2-core
machine every number here moves with what else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from pipelines.training.data import PoolDataset, ProceduralDataset, StepSampler, build_pool, collate, make_loader
from synth.scenes import ProceduralConfig, generate_sample
from synth.textures import texture_bank

BATCH = 4


def time_generation(size: int, samples: int) -> dict:
    cfg = ProceduralConfig(size=(size, size), num_context=2, num_target=1)
    generate_sample(0, cfg)  # warm-up (texture bank, allocator)
    per_regime: dict[str, list[float]] = {}
    times = []
    for seed in range(1, samples + 1):
        start = time.perf_counter()
        sample = generate_sample(seed, cfg)
        elapsed = time.perf_counter() - start
        times.append(elapsed)
        per_regime.setdefault(sample.regime, []).append(elapsed)
    return {"size": size, "samples": samples, "mean_s": statistics.mean(times), "median_s": statistics.median(times),
            "max_s": max(times), "per_regime_mean_s": {k: statistics.mean(v) for k, v in sorted(per_regime.items())}}


def throughput(dataset, num_workers: int, batches: int) -> tuple[float, float]:
    """Steady-state samples per second delivered as batches (after the first batch), and the
    seconds until the first batch (worker start-up included)."""
    sampler = StepSampler(offset=1, global_batch=BATCH, num_steps=batches + 1)
    start = time.perf_counter()
    if num_workers == 0:
        stream = (collate([dataset[i] for i in ids]) for ids in sampler)
    else:
        stream = iter(make_loader(dataset, sampler, num_workers=num_workers))
    next(stream)
    first = time.perf_counter()
    for _ in stream:
        pass
    return batches * BATCH / (time.perf_counter() - first), first - start


def compare_pool(size: int, batches: int, workers: int) -> dict:
    cfg = ProceduralConfig(size=(size, size), num_context=2, num_target=1)
    fly = ProceduralDataset(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        build_pool(Path(tmp) / "pool", cfg, range(1, (batches + 1) * BATCH + 1), num_workers=workers,
                   progress=False)
        build_s = time.perf_counter() - start
        pool = PoolDataset(Path(tmp) / "pool")
        bytes_per_sample = sum(f.stat().st_size for f in pool.files) / len(pool.files)
        result = {"size": size, "batch": BATCH, "workers": workers,
                  "pool_build_s_per_sample": build_s / ((batches + 1) * BATCH),
                  "pool_bytes_per_sample": bytes_per_sample}
        for name, dataset in (("fly", fly), ("pool", pool)):
            for mode, n in (("in_process", 0), ("workers", workers)):
                rate, first = throughput(dataset, n, batches)
                result[f"{name}_{mode}_samples_per_s"] = rate
                result[f"{name}_{mode}_first_batch_s"] = first
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--samples", type=int, default=12, help="samples timed per size")
    parser.add_argument("--pool-sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--batches", type=int, default=8, help="batches of 4 per throughput run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    start = time.perf_counter()
    texture_bank(0)
    bank_s = time.perf_counter() - start
    report = {"torch_threads": 1, "texture_bank_build_s": bank_s, "load_average_at_start": os.getloadavg()[0],
              "generation": [time_generation(s, max(2, args.samples * 64 // s)) for s in args.sizes],
              "throughput": [compare_pool(s, args.batches, args.workers) for s in args.pool_sizes]}
    report["load_average_at_end"] = os.getloadavg()[0]
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)

    print("\nGeneration, 3-view sample, 1 thread")
    print(f"{'size':>6} {'mean s':>8} {'median s':>9} {'max s':>7}  per regime (mean s)")
    for g in report["generation"]:
        regimes = ", ".join(f"{k} {v:.3f}" for k, v in g["per_regime_mean_s"].items())
        print(f"{g['size']:>5}² {g['mean_s']:>8.3f} {g['median_s']:>9.3f} {g['max_s']:>7.3f}  {regimes}")
    print(f"\nThroughput, samples/s in batches of {BATCH} ({args.workers} single-threaded workers)")
    print(f"{'size':>6} {'fly, in-proc':>13} {'fly, workers':>13} {'pool, in-proc':>14} {'pool, workers':>14} "
          f"{'KB/sample':>10}")
    for t in report["throughput"]:
        print(f"{t['size']:>5}² {t['fly_in_process_samples_per_s']:>13.1f} {t['fly_workers_samples_per_s']:>13.1f} "
              f"{t['pool_in_process_samples_per_s']:>14.1f} {t['pool_workers_samples_per_s']:>14.1f} "
              f"{t['pool_bytes_per_sample'] / 1024:>10.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
