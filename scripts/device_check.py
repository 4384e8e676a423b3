#!/usr/bin/env python3
"""One short check of PointWeave on an accelerator, printing one JSON object (``scripts/device_check.sh``).

    scripts/device_check.sh                      # on a CUDA machine: the whole check (a few minutes)
    scripts/device_check.sh --device cpu --dry-run   # tiny sizes and steps: that the check itself runs

Builds nothing: it uses the installed tree as it is. Steps, each timed with the device synchronized:

1. ``pytest -m cuda``: the tests marked for CUDA (they skip without it);
2. ``bench_model`` at 256² (both presets' render at K = 5 and K = 20, the stage split, encode);
3. one 1920×1080 frame (cpu preset): time and peak memory (CUDA: ``max_memory_allocated``; CPU: peak RSS);
4. a 200-step training burst (cpu preset, 64², batch 4, AdamW): steps per second and the loss going down.

A failing step is reported in the JSON (``"error"``) and the others still run; the exit status is
non-zero when any step failed.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
import traceback
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def step_tests(device: torch.device, dry_run: bool) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider", str(REPO / "tests")]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=str(REPO), capture_output=True, text=True, timeout=1800)
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.strip()]
    ok = proc.returncode in (0, 5)  # 5: nothing selected
    return {"ok": ok, "returncode": proc.returncode, "summary": lines[-1] if lines else "", "seconds":
            round(time.perf_counter() - t0, 2), **({} if ok else {"error": "\n".join(lines[-15:])})}


def step_bench(device: torch.device, dry_run: bool) -> dict:
    import bench_model

    size, repeats = (32, 1) if dry_run else (256, 5)
    rows = []
    for preset in ("cpu",) if dry_run else ("cpu", "paper"):
        for row in bench_model.bench_inference(preset, size, [5, 20], repeats, device):
            rows.append({"preset": preset, "K": row["K"], "encode_ms": row["encode"] * 1e3,
                         "render_ms": row["render"] * 1e3,
                         "stages_ms": {k: v * 1e3 for k, v in row["stages"].items()}})
    out = {"size": size, "rows": rows}
    for preset in {r["preset"] for r in rows}:
        k = {r["K"]: r["render_ms"] for r in rows if r["preset"] == preset}
        out[f"{preset}_K20_over_K5"] = k[20] / k[5]
    return out


def step_frame(device: torch.device, dry_run: bool) -> dict:
    from pointweave.model import PointWeave
    from pointweave.model.synthetic import toy_views

    H, W = (36, 64) if dry_run else (1080, 1920)
    torch.manual_seed(0)
    model = PointWeave("cpu").to(device).eval()
    ctx, _ = toy_views(height=64 if dry_run else 256, width=64 if dry_run else 256, targets=1, seed=0)
    _, tgt = toy_views(height=H, width=W, targets=1, seed=0)
    with torch.inference_mode():
        pts = model.encode(ctx.to(device))
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
        _sync(device)
        t0 = time.perf_counter()
        img = model.render(pts, tgt.to(device)).image
        _sync(device)
        dt = time.perf_counter() - t0
    peak = ((torch.cuda.max_memory_allocated() - before) / 2**20 if device.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"size": [H, W], "seconds": dt, "peak_mb": peak, "peak_kind": "cuda allocated during the render"
            if device.type == "cuda" else "process peak RSS", "finite": bool(torch.isfinite(img).all())}


def step_train(device: torch.device, dry_run: bool) -> dict:
    from pointweave.model import PointWeave
    from pointweave.model.synthetic import toy_views

    steps, size, batch = (2, 32, 2) if dry_run else (200, 64, 4)
    torch.manual_seed(0)
    model = PointWeave("cpu").to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    ctx, tgt = toy_views(batch=batch, height=size, width=size, targets=1, seed=1)
    ctx, tgt = ctx.to(device), tgt.to(device)
    target_images = ctx.images[:, :1]
    losses = []
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, out = model(ctx, tgt)
        loss = (out.image - target_images).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    _sync(device)
    dt = time.perf_counter() - t0
    return {"steps": steps, "size": size, "batch": batch, "seconds": dt, "steps_per_s": steps / dt,
            "loss_first": losses[0], "loss_last": losses[-1], "finite": all(map(lambda v: v == v, losses))}


STEPS = {"tests": step_tests, "bench_model": step_bench, "frame_1080p": step_frame, "train_burst": step_train}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--dry-run", action="store_true", help="tiny sizes and steps (checks that the check runs)")
    ap.add_argument("--skip", nargs="*", default=[], choices=sorted(STEPS))
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(json.dumps({"ok": False, "error": "--device cuda but torch.cuda.is_available() is False"}))
        return 2
    report: dict = {"device": str(device), "dry_run": args.dry_run, "torch": torch.__version__,
                    "host": platform.node(), "gpu": torch.cuda.get_device_name(0) if device.type == "cuda" else None}
    ok = True
    for name, fn in STEPS.items():
        if name in args.skip:
            continue
        try:
            report[name] = fn(device, args.dry_run)
            ok &= report[name].get("ok", True) and report[name].get("finite", True)
        except Exception as err:  # report and go on: one JSON whatever happens
            report[name] = {"error": f"{type(err).__name__}: {err}", "trace": traceback.format_exc()[-2000:]}
            ok = False
    report["ok"] = ok
    print(json.dumps(report))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
