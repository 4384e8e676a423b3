#!/usr/bin/env python3
"""Benchmark the PointWeave model: encode and render time per frame, and where render time goes.

Not a test. Prints, for each preset and K, the encode time per scene and the render time per
target frame (2 context views, square frames, random weights and synthetic views), and the share
of render time spent in KNN, attention, retrieval and the decoder. With ``--train`` it also times
one optimizer step (encode + render + L1 loss + backward + AdamW) at the given training sizes.

Timings are the minimum over ``--repeats`` runs after a warm-up, so a busy machine inflates them
less: ``time.perf_counter`` wall time (CUDA synchronized when ``--device cuda``), or with
``--clock cpu --threads 1`` the process CPU time, which other processes on the machine do not
inflate (the stage shares then come from the same CPU clock).

    python benchmarks/bench_model.py                         # both presets, K = 5 and 20, 256x256
    python benchmarks/bench_model.py --presets cpu --train   # + training step at 64² and 128², batch 4
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from pointweave.model import PointWeave
from pointweave.model.synthetic import toy_views

STAGES = ("knn", "attention", "retrieval", "decoder")
CLOCK = time.perf_counter


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench_inference(preset: str, size: int, ks: list[int], repeats: int, device: torch.device) -> list[dict]:
    torch.manual_seed(0)
    model = PointWeave(preset).to(device).eval()
    ctx, tgt = toy_views(height=size, width=size, targets=1, seed=0)
    ctx, tgt = ctx.to(device), tgt.to(device)
    rows = []
    with torch.no_grad():
        pts = model.encode(ctx)  # warm-up
        model.render(pts, tgt, K=max(ks))
        enc = []
        for _ in range(repeats):
            _sync(device)
            t0 = CLOCK()
            pts = model.encode(ctx)
            _sync(device)
            enc.append(CLOCK() - t0)
        for k in ks:
            model.render(pts, tgt, K=k)  # warm-up for this K
            best, best_stages = float("inf"), {}
            for _ in range(repeats):
                stages: dict[str, float] = {}
                _sync(device)
                t0 = CLOCK()
                model.render(pts, tgt, K=k, timings=stages)
                _sync(device)
                dt = CLOCK() - t0
                if dt < best:
                    best, best_stages = dt, stages
            rows.append({"preset": preset, "K": k, "encode": min(enc), "render": best, "stages": best_stages})
    return rows


def bench_train(preset: str, size: int, batch: int, repeats: int, device: torch.device,
                k: int | None = None) -> dict:
    torch.manual_seed(0)
    model = PointWeave(preset).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ctx, tgt = toy_views(batch=batch, height=size, width=size, targets=1, seed=1)
    ctx, tgt = ctx.to(device), tgt.to(device)
    target_images = ctx.images[:, :1]  # any image works for timing

    def step() -> tuple[float, float]:
        _sync(device)
        t0 = CLOCK()
        _, out = model(ctx, tgt, K=k)
        loss = (out.image - target_images).abs().mean()
        _sync(device)
        t1 = CLOCK()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        return t1 - t0, CLOCK() - t1

    step()  # warm-up
    runs = [step() for _ in range(repeats)]
    fwd, bwd = min(r[0] for r in runs), min(r[1] for r in runs)
    total = min(a + b for a, b in runs)
    return {"preset": preset, "size": size, "batch": batch, "K": k or model.cfg.knn_k, "forward": fwd,
            "backward": bwd, "step": total}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--k", nargs="+", type=int, default=[5, 20])
    ap.add_argument("--size", type=int, default=256, help="square frame size for encode/render")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--train", action="store_true", help="also time training steps")
    ap.add_argument("--train-sizes", nargs="+", type=int, default=[64, 128])
    ap.add_argument("--train-batch", type=int, default=4)
    ap.add_argument("--train-k", nargs="+", type=int, default=[20], help="K values for the training steps")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall time, or process CPU time (use with --threads 1 on a busy machine)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    global CLOCK
    if args.clock == "cpu":
        CLOCK = time.process_time
        import pointweave.model.pointweave as pw

        pw.STAGE_CLOCK = time.process_time  # the per-stage timer too
    device = torch.device(args.device)
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads, {args.clock} clock, "
          f"{args.size}x{args.size}, 2 context views, min of {args.repeats}")
    print(f"{'preset':<7} {'K':>3} {'encode ms':>10} {'render ms':>10}   " +
          "  ".join(f"{s:>9}" for s in STAGES) + "   other")
    for preset in args.presets:
        for row in bench_inference(preset, args.size, args.k, args.repeats, device):
            r = row["render"]
            shares = [row["stages"].get(s, 0.0) / r for s in STAGES]
            other = 1.0 - sum(shares)
            print(f"{row['preset']:<7} {row['K']:>3} {row['encode'] * 1e3:>10.1f} {r * 1e3:>10.1f}   " +
                  "  ".join(f"{100 * x:>8.1f}%" for x in shares) + f"   {100 * other:.1f}%")
    if args.train:
        print(f"\ntraining step (encode + render + L1 + backward + AdamW), batch {args.train_batch}, "
              "2 context views + 1 target")
        print(f"{'preset':<7} {'size':>5} {'K':>3} {'forward s':>10} {'backward s':>11} {'step s':>8} {'steps/s':>8}")
        for preset in args.presets:
            for size in args.train_sizes:
                for k in args.train_k:
                    row = bench_train(preset, size, args.train_batch, args.repeats, device, k=k)
                    print(f"{preset:<7} {size:>5} {row['K']:>3} {row['forward']:>10.3f} {row['backward']:>11.3f} "
                          f"{row['step']:>8.3f} {1 / row['step']:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
