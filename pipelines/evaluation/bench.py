"""`pointweave bench`: the speed/accuracy trade of PointWeave on real scenes (issue #7).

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
import math
import os
import platform
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.evaluation.evaluate import spread_index
from pipelines.evaluation.metrics import psnr, ssim
from pointweave.errors import PointWeaveError
from pointweave.model.budget import apply_budget, budget_setting, take_points
from pointweave.options import DECODER_PRECISIONS, RenderOptions
from pointweave.scene import Scene
from pointweave.views import prepare_views

__all__ = ["BenchConfig", "QUICK", "PeakMemory", "run_bench", "summarize_settings", "pareto_front",
           "pick_within_budget", "format_table", "format_pick", "write_pareto_png", "write_growth_png",
           "UNTRAINED_BUDGETS", "CLOCKS", "bench_entries", "FULL_POINT_SET", "timed_call"]

CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}
#: budgets whose point count does not depend on the predicted depth (the only ones timed untrained;
#: the adaptive stride tests the photos' colours)
UNTRAINED_BUDGETS = ("stride4", "stride8", "adaptive")
STAGES = ("knn", "attention", "retrieval", "decoder")


@dataclass
class BenchConfig:
    """What ``pointweave bench`` measures; the defaults are the issue's grid.

    ``triplets`` triplets per scene (the first is timed, all are scored); ``growth_*`` the cost
    growth sweeps (``growth=False`` skips them).
    """

    sizes: tuple[int, ...] = (128, 256, 512)
    Ks: tuple[int, ...] = (1, 2, 5, 10, 20, 40)
    budgets: tuple[str, ...] = ("stride4", "stride8", "adaptive", "merge", "merge+conf")
    presets: tuple[str, ...] = ("cpu", "paper")
    # the decoder's precision (RenderOptions.decoder_precision): bfloat16 is the speed end on AMX CPUs and GPUs
    precisions: tuple[str, ...] = ("float32",)
    repeats: int = 3
    triplets: int = 2
    gap: int = 2
    clock: str = "wall"
    device: str = "cpu"
    checkpoint: str | None = None
    seed: int = 0
    growth: bool = True
    growth_size: int = 256
    growth_K: int = 20
    growth_fractions: tuple[float, ...] = (0.0625, 0.125, 0.25, 0.5, 1.0)
    growth_sizes: tuple[int, ...] = (128, 256, 384, 512)
    growth_views: tuple[int, ...] = (2, 3, 4, 6)
    progress: bool = True

    def check(self) -> None:
        if not self.sizes or not self.Ks or not self.budgets or not self.presets:
            raise PointWeaveError("bench needs at least one size, K, budget and preset")
        for name in self.budgets:
            budget_setting(name)  # raises naming the valid ones
        if any(s < 16 or s % 4 for s in (*self.sizes, *self.growth_sizes, self.growth_size)):
            raise PointWeaveError("bench sizes must be multiples of 4 and at least 16")
        if any(k < 1 for k in (*self.Ks, self.growth_K)) or self.repeats < 1 or self.triplets < 1:
            raise PointWeaveError("bench needs K >= 1, --repeats >= 1 and --triplets >= 1")
        if self.clock not in CLOCKS:
            raise PointWeaveError(f"unknown clock {self.clock!r}; valid: {', '.join(CLOCKS)}")
        if not self.precisions or any(p not in DECODER_PRECISIONS for p in self.precisions):
            raise PointWeaveError(f"bench decoder precisions must be among {', '.join(DECODER_PRECISIONS)}, got "
                                  f"{', '.join(self.precisions) or 'none'}")
        if any(v < 2 for v in self.growth_views):
            raise PointWeaveError("encode growth needs >= 2 context views")


#: ``--quick``: seconds on a small scene (tests, a smoke check).
QUICK = BenchConfig(sizes=(64,), Ks=(5, 20), budgets=("stride4", "stride8", "merge", "merge+conf"), presets=("cpu",),
                    repeats=1, triplets=1, growth_size=64, growth_fractions=(0.25, 1.0), growth_sizes=(32, 64),
                    growth_views=(2, 3))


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
    per_scene = _per_scene(rows)
    settings = summarize_settings(per_scene)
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
        "rows": per_scene,
        "settings": settings,
        "k20_over_k5": _k_ratios(settings),
        "growth": growth,
    }


def _budgets_for(cfg: BenchConfig, trained: bool) -> list[str]:
    return list(cfg.budgets) if trained else [b for b in cfg.budgets if b in UNTRAINED_BUDGETS]


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def _per_scene(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (scene, preset, size, budget, K, precision): times from the timed triplet, metrics over all
    triplets."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["preset"], r["size"], r["budget"], r["K"], _precision(r)), []).append(r)
    out = []
    for (scene, preset, size, budget, K, precision), rs in groups.items():
        timed = next(r for r in rs if r["timed"])
        out.append({
            "scene": scene, "preset": preset, "size": size, "budget": budget, "K": K, "precision": precision,
            "points": timed["points"], "points_full": timed["points_full"],
            "points_kept": timed["points"] / max(1, timed["points_full"]),
            "encode_ms": timed["encode_ms"], "budget_ms": timed["budget_ms"], "render_ms": timed["render_ms"],
            "stage_ms": timed["stage_ms"], "peak_mem_mb": timed["peak_mem_mb"],
            "psnr": _mean([r["psnr"] for r in rs]), "ssim": _mean([r["ssim"] for r in rs]),
            "triplets": len(rs), "untrained": timed["untrained"],
        })
    return out


def summarize_settings(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (preset, size, budget, K, precision): means over scenes, ``render_ms_max`` the slowest scene, and
    ``pareto``."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["preset"], r["size"], r["budget"], r["K"], _precision(r)), []).append(r)
    out = []
    for (preset, size, budget, K, precision), rs in groups.items():
        out.append({
            "preset": preset, "size": size, "budget": budget, "K": K, "precision": precision,
            "points": _mean([r["points"] for r in rs]), "points_kept": _mean([r["points_kept"] for r in rs]),
            "encode_ms": _mean([r["encode_ms"] for r in rs]), "render_ms": _mean([r["render_ms"] for r in rs]),
            "render_ms_max": max(r["render_ms"] for r in rs),
            "peak_mem_mb": _mean([r["peak_mem_mb"] for r in rs]),
            "psnr": _mean([r["psnr"] for r in rs]), "ssim": _mean([r["ssim"] for r in rs]),
            "scenes": len(rs), "untrained": any(r["untrained"] for r in rs),
        })
    front = set(map(id, pareto_front(out)))
    for s in out:
        s["pareto"] = id(s) in front
    return out


def pareto_front(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The settings with a PSNR that no faster-or-equal setting beats (trained settings only), fastest first."""
    scored = sorted((s for s in settings if s.get("psnr") is not None and s.get("render_ms") is not None),
                    key=lambda s: (s["render_ms"], -s["psnr"]))
    front, best = [], -math.inf
    for s in scored:
        if s["psnr"] > best:
            front.append(s)
            best = s["psnr"]
    return front


def _k_ratios(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """render_ms(K = 20) / render_ms(K = 5) per (preset, size, budget) (the paper's is 1.54x)."""
    by = {(s["preset"], s["size"], s["budget"], _precision(s), s["K"]): s for s in settings}
    out = []
    for (preset, size, budget, precision, K), s in sorted(by.items()):
        other = by.get((preset, size, budget, precision, 5))
        if K == 20 and other and other["render_ms"]:
            out.append({"preset": preset, "size": size, "budget": budget, "precision": precision,
                        "render_ms_k5": other["render_ms"],
                        "render_ms_k20": s["render_ms"], "ratio": s["render_ms"] / other["render_ms"]})
    return out


def _precision(s: dict[str, Any]) -> str:
    return s.get("precision") or "float32"  # results from before the precision axis were all float32


def _describe(s: dict[str, Any]) -> str:
    text = f"{s['preset']} {s['size']}x{s['size']} K={s['K']} budget={s['budget']}"
    return text if _precision(s) == "float32" else f"{text} decoder={_precision(s)}"


def pick_within_budget(result: dict[str, Any], budget_ms: float) -> dict[str, Any]:
    """The most accurate trained setting whose slowest-scene render time is ≤ ``budget_ms``.

    Ties in PSNR go to the faster setting. Raises :class:`PointWeaveError` (one line) when none fits.
    """
    settings = result.get("settings")
    if not isinstance(settings, list) or not settings:
        raise PointWeaveError("the bench results hold no settings")
    scored = [s for s in settings if s.get("psnr") is not None and s.get("render_ms_max") is not None]
    if not scored:
        raise PointWeaveError("no setting in the bench results has a PSNR (only untrained presets were measured)")
    fits = [s for s in scored if s["render_ms_max"] <= budget_ms]
    if not fits:
        fastest = min(scored, key=lambda s: s["render_ms_max"])
        raise PointWeaveError(f"no measured setting renders within {budget_ms:g} ms per frame; the fastest is "
                              f"{_describe(fastest)} at {fastest['render_ms_max']:.1f} ms")
    return max(fits, key=lambda s: (s["psnr"], -s["render_ms_max"]))


def format_pick(s: dict[str, Any], budget_ms: float) -> str:
    return (f"within {budget_ms:g} ms: {_describe(s)}: PSNR {s['psnr']:.2f} dB, SSIM {s['ssim']:.3f}, "
            f"render {s['render_ms_max']:.1f} ms/frame (slowest scene), encode {s['encode_ms']:.0f} ms, "
            f"{s['points']:.0f} points")


def format_table(result: dict[str, Any]) -> str:
    """The settings table (means over scenes), the K = 20 / K = 5 ratios and the cost growth fits."""
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    lines = [f"{'preset':<6} {'size':>4} {'budget':<10} {'K':>3} {'dec':<4} {'points':>7} {'kept':>5} {'enc ms':>8} "
             f"{'rend ms':>8} {'peak MB':>8} {'PSNR':>6} {'SSIM':>6}  pareto"]
    for s in sorted(result["settings"], key=lambda s: (s["preset"], s["size"], s["budget"], s["K"], _precision(s))):
        dec = "bf16" if _precision(s) == "bfloat16" else "fp32"
        lines.append(f"{s['preset']:<6} {s['size']:>4} {s['budget']:<10} {s['K']:>3} {dec:<4} {s['points']:>7.0f} "
                     f"{s['points_kept']:>5.2f} {f(s['encode_ms'], '8.1f')} {s['render_ms']:>8.1f} "
                     f"{f(s['peak_mem_mb'], '8.1f')} {f(s['psnr'], '6.2f')} {f(s['ssim'], '6.3f')}  "
                     f"{'*' if s['pareto'] else ''}{'  (untrained: timing only)' if s['untrained'] else ''}")
    for r in result.get("k20_over_k5") or []:
        lines.append(f"K=20 / K=5 render time: {r['preset']} {r['size']}x{r['size']} {r['budget']} "
                     f"{_precision(r)}: "
                     f"{r['ratio']:.2f}x ({r['render_ms_k20']:.1f} / {r['render_ms_k5']:.1f} ms; paper: 1.54x)")
    g = result.get("growth")
    if g:
        for name, unit in (("render_vs_points", "ms per 1k points"), ("render_vs_pixels", "ms per megapixel"),
                           ("encode_vs_views", "ms per view")):
            fit = g[f"{name}_fit"]
            if fit["slope"] is None:
                continue
            scale = {"render_vs_points": 1e3, "render_vs_pixels": 1e6, "encode_vs_views": 1.0}[name]
            lines.append(f"growth {name} ({g['preset']}, {g['size']}², K={g['K']}): {fit['intercept']:.1f} ms + "
                         f"{fit['slope'] * scale:.2f} {unit}, R² {fit['r2']:.3f}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- plots (pipelines/evaluation/plots.py)
def write_pareto_png(path: Path, result: dict[str, Any]) -> None:
    """Render ms (log) vs PSNR of every trained setting, one colour per (preset, size); the Pareto front
    drawn over them in its own colour, each of its points labelled with its setting."""
    from pipelines.evaluation.plots import PlotStyle, save_png, scatter_plot_image

    scored = [s for s in result["settings"] if s["psnr"] is not None]
    series: dict[str, tuple[list[float], list[float]]] = {}
    for key in sorted({(s["preset"], s["size"], _precision(s)) for s in scored}):
        group = [s for s in scored if (s["preset"], s["size"], _precision(s)) == key]
        name = f"{key[0]} {key[1]}px" + ("" if key[2] == "float32" else " bf16")
        series[name] = ([s["render_ms"] for s in group], [s["psnr"] for s in group])
    front = pareto_front(result["settings"])
    series["Pareto front"] = ([s["render_ms"] for s in front], [s["psnr"] for s in front])
    labels = {"Pareto front": [f"{s['size']} K{s['K']} {s['budget']}" + ("" if _precision(s) == "float32" else " bf16")
                               for s in front]}
    title = "speed vs accuracy (mean over scenes)" + ("" if scored else ": no trained preset measured")
    save_png(path, scatter_plot_image(series, title, "render ms per frame", "PSNR (dB)", log_x=True, labels=labels,
                                      style=PlotStyle(width=900, height=560)))


def write_growth_png(path: Path, growth: dict[str, Any]) -> None:
    """Three panels: render ms vs points M, render ms vs pixels, encode ms vs context views."""
    from pipelines.evaluation.plots import line_plot_image, panel_grid, save_png

    where = f"{growth['preset']}, {growth['size']}px, K={growth['K']}"
    panels = []
    for name, x, y, title, xlabel in (
            ("render_vs_points", "points", "render_ms", f"render vs points ({where})", "points M"),
            ("render_vs_pixels", "pixels", "render_ms", f"render vs pixels ({growth['preset']}, K={growth['K']})",
             "pixels"),
            ("encode_vs_views", "views", "encode_ms", f"encode vs views ({growth['preset']}, {growth['size']}px)",
             "context views")):
        rows = growth[name]
        series = {"measured": ([r[x] for r in rows], [r[y] for r in rows])}
        if name == "render_vs_points" and rows:
            series["of which KNN"] = ([r[x] for r in rows], [r["knn_ms"] for r in rows])
        panels.append(line_plot_image(series, title, xlabel, y.replace("_", " "),
                                      y_range=(0.0, 1.1 * max([r[y] for r in rows], default=1.0))))
    save_png(path, panel_grid(panels, cols=3))
