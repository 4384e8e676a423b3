"""`pointweave bench`: the speed/accuracy trade of PointWeave on real scenes, measured.

For every scene, preset, output size, point budget and K the benchmark measures

* ``encode_ms``: encoding the context views (median of ``repeats``), plus the time of the point
  budget itself (it runs at the end of ``encode``);
* ``render_ms``: rendering one target frame, the median of ``repeats`` renders after a warm-up
  render per (preset, size, K); with ``clock="wall"`` ``time.perf_counter``, with ``"cpu"`` the
  process CPU time (use it with one thread on a busy machine: other processes do not inflate
  it). CUDA is synchronized around every timed call;
* ``peak_mem_mb``: the memory the render needs. On CUDA ``torch.cuda.max_memory_allocated``
  during the render minus what was allocated before it. On the CPU the resident set size
  (``/proc/self/statm``), sampled every 2 ms by a thread during the render, peak minus the RSS
  just before it; freed heap memory is handed back to the OS first (glibc ``malloc_trim``) so a
  render does not look free because earlier ones left memory behind. Peaks shorter than the
  sampling interval can be missed; None where ``/proc`` is absent;
* ``psnr`` / ``ssim``: the render against the held-out target, as ``pointweave eval`` scores
  it, averaged over the scene's triplets (views i, i + 2 as context, i + 1 as target). A preset
  without trained weights (``paper``) is timed with random weights only: its rows say
  ``"untrained": true`` and carry no PSNR/SSIM, and since the number of points the ``merge`` and
  ``merge+conf`` budgets keep depends on the predicted depth, it is timed at the budgets whose
  point count does not (``stride4``, ``stride8``).

Context views are encoded at the output size. Timing repeats run on a scene's first triplet;
its further triplets are rendered once, for the metrics.

Cost growth (first scene, first preset): render time against the number of points M (random
subsets of the stride-4 set), against the pixel count (one point set, target cameras resized),
and encode time against the number of context views, each with a least-squares line.

The settings table averages over scenes (``render_ms_max`` is the slowest scene's);
:func:`pick_within_budget` is ``--budget-ms``: the most accurate trained setting whose
``render_ms_max`` fits.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import platform
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.evaluation.bench_config import CLOCKS, QUICK, STAGES, UNTRAINED_BUDGETS, BenchConfig
from pipelines.evaluation.bench_report import (
    format_pick,
    format_table,
    k_ratios,
    pareto_front,
    per_scene,
    pick_within_budget,
    summarize_settings,
    write_growth_png,
    write_pareto_png,
)
from pipelines.evaluation.evaluate import spread_index
from pipelines.evaluation.metrics import psnr, ssim
from pointweave.errors import PointWeaveError
from pointweave.model.budget import apply_budget, budget_setting, take_points
from pointweave.options import RenderOptions
from pointweave.scene import Scene
from pointweave.views import prepare_views

# the config and the report functions are re-exported: callers import the whole bench from here
__all__ = ["BenchConfig", "QUICK", "PeakMemory", "run_bench", "summarize_settings", "pareto_front",
           "pick_within_budget", "format_table", "format_pick", "write_pareto_png", "write_growth_png",
           "UNTRAINED_BUDGETS", "CLOCKS", "bench_entries", "FULL_POINT_SET", "timed_call"]


# ----------------------------------------------------------------------------- measuring
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _trim_heap() -> None:
    """Hand freed heap memory back to the OS (glibc), so the RSS before a render is its true baseline."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class PeakMemory:
    """``with PeakMemory(device) as pm: ...`` then ``pm.mb``: the extra memory the block needed, in MiB.

    See the module docstring for the method (CUDA allocator peak, or sampled CPU RSS).
    """

    def __init__(self, device: torch.device, interval_s: float = 0.002):
        self.device = torch.device(device)
        self.interval_s = interval_s
        self.mb: float | None = None
        self._stop = threading.Event()

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self._base = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            return self
        _trim_heap()
        self._base = _rss_bytes()
        self._peak = self._base
        if self._base is not None:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(self.interval_s):
            rss = _rss_bytes()
            if rss is not None and rss > self._peak:
                self._peak = rss

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.mb = (torch.cuda.max_memory_allocated(self.device) - self._base) / 2**20
            return
        if self._base is None:
            return
        self._stop.set()
        self._thread.join()
        rss = _rss_bytes()
        self._peak = max(self._peak, rss or 0)
        self.mb = max(0, self._peak - self._base) / 2**20


@contextlib.contextmanager
def _stage_clock(clock: str) -> Iterator[None]:
    """The per-stage render timer uses the same clock as the benchmark."""
    import pointweave.model.pointweave as pw

    previous = pw.STAGE_CLOCK
    pw.STAGE_CLOCK = CLOCKS[clock]
    try:
        yield
    finally:
        pw.STAGE_CLOCK = previous


def timed_call(fn: Callable[[], Any], clock: Callable[[], float], device: torch.device) -> tuple[Any, float]:
    """``(fn(), seconds)`` by ``clock``, with the device synchronized before and after."""
    _sync(device)
    t0 = clock()
    out = fn()
    _sync(device)
    return out, clock() - t0


def _median_time(fn: Callable[[], Any], repeats: int, clock, device) -> tuple[Any, float]:
    out, times = None, []
    for _ in range(repeats):
        out, dt = timed_call(fn, clock, device)
        times.append(dt)
    return out, statistics.median(times)


#: Encode options without the model's own budget, so every budget starts from the same full set.
FULL_POINT_SET = RenderOptions(point_budget=budget_setting("stride4"))


def bench_entries(scene: Scene, gap: int, triplets: int) -> list[tuple[str, dict[str, list[int]]]]:
    """``triplets`` neighbour triplets spread over the scene (as ``pointweave eval`` spreads them)."""
    return list(spread_index(scene, gap, triplets).items())


def _linear_fit(xs: list[float], ys: list[float]) -> dict[str, float | None]:
    """Least squares ``y ≈ a + b x`` and its R² (None with fewer than 2 distinct x)."""
    if len(set(xs)) < 2:
        return {"intercept": None, "slope": None, "r2": None}
    x, y = np.asarray(xs, float), np.asarray(ys, float)
    b, a = np.polyfit(x, y, 1)
    resid = y - (a + b * x)
    ss = float(((y - y.mean()) ** 2).sum())
    return {"intercept": float(a), "slope": float(b), "r2": float(1 - (resid ** 2).sum() / ss) if ss > 0 else 1.0}


# ----------------------------------------------------------------------------- the grid
def _load_models(cfg: BenchConfig) -> dict[str, tuple[Any, Any]]:
    """``{preset: (model, ModelInfo)}``: trained weights where shipped (or ``cfg.checkpoint``), else random."""
    from pointweave.checkpoint import load_checkpoint
    from pointweave.pretrained import load_model, shipped_weights_path

    ckpt_preset = None
    if cfg.checkpoint:
        ckpt_preset = str(load_checkpoint(cfg.checkpoint)["preset"])
        if ckpt_preset not in cfg.presets:
            raise PointWeaveError(f"{cfg.checkpoint}: trained for preset {ckpt_preset!r}, which is not among "
                                  f"--presets {' '.join(cfg.presets)}")
    models = {}
    for preset in cfg.presets:
        if preset == ckpt_preset:
            models[preset] = load_model(preset, cfg.checkpoint, device=cfg.device)
        elif shipped_weights_path(preset).is_file():
            models[preset] = load_model(preset, device=cfg.device)
        else:
            models[preset] = load_model(preset, device=cfg.device, allow_untrained=True, seed=cfg.seed)
    return models


def _bench_triplet(model, trained: bool, scene: Scene, scene_name: str, key: str, entry: dict, size: int,
                   budgets: list[str], cfg: BenchConfig, timed: bool, warmed: set, bar) -> list[dict[str, Any]]:
    """Rows for one triplet at one size: every budget × K (timed with repeats when ``timed``)."""
    device = torch.device(cfg.device)
    clock = CLOCKS[cfg.clock]
    repeats = cfg.repeats if timed else 1
    ctx, tgt, _ = prepare_views(scene, entry["context"], entry["target"], size=(size, size))
    ctx, tgt = ctx.to(device), tgt.to(device)
    gt = tgt.images[0]  # (T, 3, H, W)
    T = gt.shape[0]
    if timed and (size, 0) not in warmed:  # warm-up encode per size
        model.encode(ctx, FULL_POINT_SET)
        warmed.add((size, 0))
    full, encode_s = _median_time(lambda: model.encode(ctx, FULL_POINT_SET), repeats, clock, device)
    rows = []
    for name in budgets:
        budget = budget_setting(name)
        points, budget_s = timed_call(lambda b=budget: apply_budget(full, b, stride=model.cfg.stride), clock, device)
        for K, precision in [(K, p) for K in cfg.Ks for p in cfg.precisions]:
            opts = RenderOptions(K=K, decoder_precision=precision)
            if timed and (size, K, precision) not in warmed:  # warm-up render per setting: allocator, kernel choice
                model.render(points, tgt.cameras, opts)
                warmed.add((size, K, precision))
            stages: dict[str, float] = {}
            with PeakMemory(device) as mem:
                out, first = timed_call(lambda o=opts, p=points, st=stages: model.render(p, tgt.cameras, o, timings=st),
                                        clock, device)
            times = [first]
            for _ in range(repeats - 1):
                times.append(timed_call(lambda o=opts, p=points: model.render(p, tgt.cameras, o), clock, device)[1])
            image = out.image[0].clamp(0, 1).float()
            row: dict[str, Any] = {
                "scene": scene_name, "entry": key, "preset": model.cfg.name, "size": size, "budget": name, "K": K,
                "precision": precision,
                "points": int(points.num_points), "points_full": int(full.num_points),
                "encode_ms": 1e3 * (encode_s + budget_s) if timed else None,
                "budget_ms": 1e3 * budget_s if timed else None,
                "render_ms": 1e3 * statistics.median(times) / T if timed else None,
                "stage_ms": {s: 1e3 * stages.get(s, 0.0) / T for s in STAGES} if timed else None,
                "peak_mem_mb": mem.mb if timed else None,
                "psnr": float(psnr(image, gt).mean()) if trained else None,
                "ssim": float(ssim(image, gt).mean()) if trained else None,
                "untrained": not trained, "timed": timed, "targets": T,
            }
            rows.append(row)
            bar.update(1)
    return rows


def _growth(model, scene: Scene, cfg: BenchConfig, bar) -> dict[str, Any]:
    """Render time vs M and vs pixels, encode time vs context views (one scene, one preset)."""
    device = torch.device(cfg.device)
    clock = CLOCKS[cfg.clock]
    key, entry = bench_entries(scene, cfg.gap, 1)[0]
    S, K = cfg.growth_size, cfg.growth_K
    ctx, tgt, _ = prepare_views(scene, entry["context"], entry["target"][:1], size=(S, S))
    ctx, tgt = ctx.to(device), tgt.to(device)
    full = model.encode(ctx, FULL_POINT_SET)
    model.render(full, tgt.cameras, K=K)  # warm-up
    gen = torch.Generator().manual_seed(cfg.seed)
    vs_points = []
    for f in cfg.growth_fractions:
        m = max(1, int(round(f * full.num_points)))
        index = torch.sort(torch.randperm(full.num_points, generator=gen)[:m]).values.to(device)
        pts = take_points(full, index.unsqueeze(0))
        stages: dict[str, float] = {}
        _, t = _median_time(lambda p=pts, st=stages: model.render(p, tgt.cameras, K=K, timings=st), cfg.repeats,
                            clock, device)
        vs_points.append({"points": m, "render_ms": 1e3 * t,
                          "knn_ms": 1e3 * stages.get("knn", 0.0) / cfg.repeats,
                          "other_ms": 1e3 * (sum(stages.values()) - stages.get("knn", 0.0)) / cfg.repeats})
        bar.update(1)
    vs_pixels = []
    for s in cfg.growth_sizes:
        cams = tgt.cameras.resized(s, s)
        _, t = _median_time(lambda c=cams: model.render(full, c, K=K), cfg.repeats, clock, device)
        vs_pixels.append({"size": s, "pixels": s * s, "render_ms": 1e3 * t})
        bar.update(1)
    vs_views = []
    first, step = entry["context"][0], max(1, cfg.gap)
    for n in cfg.growth_views:
        views = [first + i * step for i in range(n)]
        if views[-1] >= len(scene.views):
            views = list(range(max(0, len(scene.views) - n), len(scene.views)))
        if len(views) < n or len(set(views)) < n:
            bar.update(1)
            continue  # the scene has fewer views
        c, _, _ = prepare_views(scene, views, None, size=(S, S))
        c = c.to(device)
        model.encode(c, FULL_POINT_SET)  # warm-up for this V
        pts, t = _median_time(lambda c=c: model.encode(c, FULL_POINT_SET), cfg.repeats, clock, device)
        vs_views.append({"views": n, "points": int(pts.num_points), "encode_ms": 1e3 * t})
        bar.update(1)
    return {
        "preset": model.cfg.name, "size": S, "K": K, "entry": key,
        "render_vs_points": vs_points,
        "render_vs_points_fit": _linear_fit([r["points"] for r in vs_points], [r["render_ms"] for r in vs_points]),
        "render_vs_pixels": vs_pixels,
        "render_vs_pixels_fit": _linear_fit([r["pixels"] for r in vs_pixels], [r["render_ms"] for r in vs_pixels]),
        "encode_vs_views": vs_views,
        "encode_vs_views_fit": _linear_fit([r["views"] for r in vs_views], [r["encode_ms"] for r in vs_views]),
    }


def _machine(cfg: BenchConfig) -> dict[str, Any]:
    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "device": cfg.device,
            "clock": cfg.clock}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    if torch.device(cfg.device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(torch.device(cfg.device))
    return info


@torch.inference_mode()
def run_bench(scenes: list[tuple[str, Scene]], cfg: BenchConfig) -> dict[str, Any]:
    """Measure the grid on ``[(name, scene), ...]``; returns the JSON-able result (see the module docstring)."""
    from tqdm import tqdm

    cfg.check()
    if not scenes:
        raise PointWeaveError("bench needs at least one scene")
    models = _load_models(cfg)
    entries = {name: bench_entries(scene, cfg.gap, cfg.triplets) for name, scene in scenes}
    plan = 0
    for _, info in models.values():
        budgets = _budgets_for(cfg, info.trained)
        for name, _ in scenes:
            n = len(entries[name]) if info.trained else 1
            plan += n * len(cfg.sizes) * len(budgets) * len(cfg.Ks)
    if cfg.growth:
        plan += len(cfg.growth_fractions) + len(cfg.growth_sizes) + len(cfg.growth_views)
    rows: list[dict[str, Any]] = []
    growth = None
    t0 = time.perf_counter()
    with _stage_clock(cfg.clock), tqdm(total=plan, desc="bench", unit="setting", disable=not cfg.progress,
                                       leave=False) as bar:
        for model, info in models.values():
            budgets = _budgets_for(cfg, info.trained)
            warmed: set[tuple[int, int]] = set()  # (size, K) this model has rendered once; (size, 0): encoded
            for size in cfg.sizes:
                for name, scene in scenes:
                    for e, (key, entry) in enumerate(entries[name]):
                        if e > 0 and not info.trained:
                            break  # untrained: timing only, on the first triplet
                        rows += _bench_triplet(model, info.trained, scene, name, key, entry, size, budgets, cfg,
                                               timed=e == 0, warmed=warmed, bar=bar)
        if cfg.growth:
            preset = cfg.presets[0]
            growth = _growth(models[preset][0], scenes[0][1], cfg, bar)
    scene_rows = per_scene(rows)
    settings = summarize_settings(scene_rows)
    return {
        "meta": {
            "machine": _machine(cfg), "config": asdict(cfg), "scenes": [n for n, _ in scenes],
            "models": {p: {**info.to_dict(), "untrained": not info.trained} for p, (_, info) in models.items()},
            "seconds": time.perf_counter() - t0,
            "notes": [
                "render_ms: one target frame, median of `repeats` renders after a warm-up, on the first triplet",
                "peak_mem_mb: " + ("CUDA max_memory_allocated during the render minus before it"
                                   if torch.device(cfg.device).type == "cuda" else
                                   "CPU RSS sampled every 2 ms during the render minus the RSS before it "
                                   "(heap trimmed first)"),
                "untrained presets (no shipped weights) are timed with random weights: psnr/ssim null, and only "
                f"at the budgets {', '.join(UNTRAINED_BUDGETS)} whose point count does not depend on the depth",
                "encode_ms includes the point budget's own time; context views are encoded at the output size",
            ],
        },
        "rows": scene_rows,
        "settings": settings,
        "k20_over_k5": k_ratios(settings),
        "growth": growth,
    }


def _budgets_for(cfg: BenchConfig, trained: bool) -> list[str]:
    return list(cfg.budgets) if trained else [b for b in cfg.budgets if b in UNTRAINED_BUDGETS]

