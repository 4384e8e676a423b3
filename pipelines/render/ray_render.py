"""A fly-through's frames rendered on Ray workers (``--ray auto|ADDRESS``), written by the one local writer.

The plan is made once, here (:func:`pipelines.render.flythrough.plan_route`); the path is cut into one
contiguous run of frames per worker (:func:`~pipelines.render.frame_ranges.frame_ranges`). Each worker is a
Ray actor that gets the model, the Scene and the render settings (K, chunk, options, detail, the plan) once
and renders its run with a :class:`~pipelines.render.frame_ranges.RangeRenderer` and its own encode cache, so
its frames are the single-process frames bit for bit (the depth memo included, see
:mod:`pipelines.render.frame_ranges`). A run streams back frame by frame (a Ray generator); the runs are read
in path order into :func:`~pipelines.render.frame_sinks.stream_frames`, so the progress bar, ``on_frame``,
the contact sheet and the temporary-then-renamed outputs are those of a single process. Ctrl-C (or an
error) cancels the runs, ends the workers and, when this job started Ray, stops it; the writer removes the
partial output.

``auto`` joins ``RAY_ADDRESS`` when it is set, else starts a local Ray on this machine's cores (no dashboard,
the workers' output not forwarded); an address joins that cluster, whose nodes need this package installed
and the Scene folder at the same path. One worker per CPU (per GPU with ``--device cuda``), one thread each;
each holds its own cache of encoded sets within ``--memory-budget``.
"""

from __future__ import annotations

import contextlib
import copy
import os
import signal
import threading
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pipelines.render.config import FlythroughConfig, FlythroughError
from pipelines.render.context_choice import PointSetCache
from pipelines.render.frame_loop import counted, render_settings
from pipelines.render.frame_ranges import (
    RangeFrame,
    RangeRenderer,
    frame_ranges,
    memo_holders,
    range_sets,
    render_range,
)
from pipelines.render.frame_sinks import open_sink, stream_frames
from pipelines.render.inputs import resolve_device
from pipelines.render.report import say
from pointweave.model.detail import detail_setting

__all__ = ["FrameWorker", "WorkerSetup", "WorkerTotals", "ray_session", "render_video_on_ray", "require_ray"]

INSTALL_HINT = "pip install -e '.[cluster]'"


def require_ray():
    """The ``ray`` module, or a one-line :class:`~pipelines.render.config.FlythroughError` naming the install."""
    try:
        import ray
    except ImportError:
        raise FlythroughError(f"--ray needs Ray, which is not installed; install it with {INSTALL_HINT}") from None
    return ray


@dataclass
class WorkerSetup:
    """What every worker renders with: the whole path and plan, and the single process's settings."""

    w2c: torch.Tensor  # (F, 4, 4) path frame
    K: torch.Tensor  # (F, 3, 3)
    size: tuple[int, int]
    plan: Any  # ContextPlan
    path_similarity: Any  # Similarity
    encode_size: tuple[int, int]
    budget_bytes: float
    knn_k: int | None
    chunk: int | None
    device: str
    options: Any  # RenderOptions
    detail: Any  # DetailConfig
    preset: dict | None  # {set key: (PointSet, Similarity)} on the CPU, or None
    threads: int


class FrameWorker:
    """The Ray actor (made remote by :func:`start_workers`): the model, the Scene and the :class:`WorkerSetup`
    (each copied out of the object store) loaded once, runs of frames rendered on request, warnings kept for
    the driver."""

    def __init__(self, model, scene, setup: WorkerSetup) -> None:
        # copies out of Ray's zero-copy (read-only) store: the worker's arrays and weights are its own, writable
        model, scene, setup = copy.deepcopy((model, scene, setup))
        torch.set_num_threads(setup.threads)
        self.setup = setup
        device = torch.device(setup.device)
        preset = None if setup.preset is None else {k: (p.to(device), sim) for k, (p, sim) in setup.preset.items()}
        self.renderer = RangeRenderer(model.to(device), scene, setup.plan, setup.path_similarity, setup.encode_size,
                                      PointSetCache(setup.budget_bytes), knn_k=setup.knn_k, chunk=setup.chunk,
                                      device=device, preset_points=preset, options=setup.options,
                                      detail=setup.detail, holders=memo_holders(setup.plan, list(preset or ())))
        self.frames = 0
        self.busy_s = 0.0
        self.warned: list[str] = []

    def ready(self) -> bool:
        return True

    def render(self, start: int, stop: int) -> Iterator[RangeFrame]:
        """Frames ``start:stop`` in order, one per yield; stops early when the driver cancels."""
        import ray

        s = self.setup
        context = ray.get_runtime_context()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for frame in render_range(self.renderer, s.w2c, s.K, s.size, start, stop):
                self.frames += 1
                self.busy_s += frame.seconds
                yield frame
                if context.is_canceled():
                    break
        self.warned += [str(w.message) for w in caught]

    def stats(self) -> dict:
        r = self.renderer
        return {"frames": self.frames, "busy_s": self.busy_s, "encode_s": r.encode_s, "warmups": r.warmups,
                "cache": r.cache.stats(), "model_timings": dict(r.model_timings), "warnings": self.warned,
                "threads": torch.get_num_threads()}


class WorkerTotals:
    """The workers' figures where the summary reads a renderer's: ``cache.stats()``, ``knn_k``, ``chunk``,
    ``model_timings``, ``encode_s``; :meth:`summary` is the summary's ``ray`` entry."""

    def __init__(self, stats: list[dict], ranges: list[tuple[int, int]], knn_k, chunk, address: str) -> None:
        self.workers, self.ranges, self.knn_k, self.chunk, self.address = stats, ranges, knn_k, chunk, address
        self.encode_s = sum(w["encode_s"] for w in stats)
        self.model_timings: dict[str, float] = {}
        for w in stats:
            for name, sec in w["model_timings"].items():
                self.model_timings[name] = self.model_timings.get(name, 0.0) + sec
        self.cache = self

    def stats(self) -> dict:
        caches = [w["cache"] for w in self.workers]
        out = {name: sum(c[name] for c in caches) for name in ("sets_encoded", "cache_hits", "evicted")}
        return out | {"cache_budget_mb": caches[0]["cache_budget_mb"],
                      "cache_peak_items": max(c["cache_peak_items"] for c in caches),
                      "cache_peak_mb": max(c["cache_peak_mb"] for c in caches)}

    def summary(self) -> dict:
        return {"address": self.address, "workers": len(self.workers), "memo_warmups": sum(w["warmups"] for w in
                                                                                           self.workers),
                "per_worker": [{"frames": [a, b], "busy_s": w["busy_s"], "encode_s": w["encode_s"],
                                "sets_encoded": w["cache"]["sets_encoded"], "memo_warmups": w["warmups"],
                                "threads": w["threads"]} for (a, b), w in zip(self.ranges, self.workers, strict=True)]}


def _machine_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def ray_session(address: str) -> Iterator[str]:
    """Ray connected for the body (``auto``: ``RAY_ADDRESS`` if set, else a new local Ray on this machine's
    cores; else that address); a Ray this process already runs is used as it is and left running. Yields what
    it connected to; stops (or disconnects) only what it started."""
    ray = require_ray()
    if ray.is_initialized():
        yield "this process's Ray"
        return
    import logging

    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    quiet = {"log_to_driver": False, "logging_level": logging.ERROR}
    joined = os.environ.get("RAY_ADDRESS") if address == "auto" else address
    try:
        if joined:
            ray.init(address=joined, **quiet)
        else:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            ray.init(address="local", num_cpus=_machine_cpus(), include_dashboard=False, **quiet)
    except (ConnectionError, ValueError, RuntimeError) as err:
        raise FlythroughError(f"--ray {address}: could not {'join ' + joined if joined else 'start Ray'}: "
                              f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    finally:
        if main and previous is not None:  # ray.init replaces it; Ctrl-C's cleanup on SIGTERM stays ours
            signal.signal(signal.SIGTERM, previous)
    try:
        yield joined or "local"
    finally:
        ray.shutdown()


def _unwrap(ray, call):
    """``call()``, a worker's error raised as itself (a PointWeaveError stays one line)."""
    try:
        return call()
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        raise (cause if isinstance(cause, BaseException) else err) from None
    except ray.exceptions.RayActorError as err:
        raise FlythroughError(f"a Ray worker stopped: {str(err).splitlines()[0]}") from None


def start_workers(ray, enc, path, plan, cfg: FlythroughConfig, knn_k, chunk, device: str) -> tuple[list, list]:
    """The actors, ready, and the runs ``[(start, stop), ...]`` they render (one each)."""
    gpu = torch.device(device).type == "cuda"
    resources = ray.cluster_resources()
    count = int(resources.get("GPU" if gpu else "CPU", 0))
    if count < 1:
        raise FlythroughError(f"--ray: the cluster has no {'GPU' if gpu else 'CPU'} to render on")
    ranges = frame_ranges(plan, count)
    preset = None
    if enc.points is not None:  # the fixed set (or the PLY export's), encoded once here
        preset = {frozenset(enc.context): (enc.points.to("cpu"), enc.similarity)}
    setup = WorkerSetup(path.w2c, path.K, tuple(path.size), plan, enc.similarity, enc.encode_size,
                        cfg.memory_budget_mb * 2**20, knn_k, chunk, "cuda" if gpu else device, enc.info.options,
                        detail_setting(cfg.detail), preset, threads=1)
    model = enc.model.to("cpu")  # shipped on the CPU: a worker puts it on its own device
    try:
        refs = [ray.put(model), ray.put(enc.scene), ray.put(setup)]
    finally:
        enc.model.to(device)
    actor = ray.remote(num_cpus=1, num_gpus=1 if gpu else 0, max_restarts=0)(FrameWorker)
    workers = [actor.remote(*refs) for _ in ranges]
    _unwrap(ray, lambda: ray.get([w.ready.remote() for w in workers]))
    return workers, ranges


def _ordered(ray, workers, ranges, steps: list[float]) -> Iterator[RangeFrame]:
    """The runs' frames in path order; appends each frame's step (across runs too) to ``steps``."""
    runs = [w.render.options(num_returns="streaming").remote(a, b) for w, (a, b) in zip(workers, ranges, strict=True)]
    try:
        last = None
        for run in runs:
            for ref in run:
                with warnings.catch_warnings():  # the frame comes back read-only (zero-copy): it is only read
                    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
                    frame = _unwrap(ray, lambda ref=ref: ray.get(ref))
                if frame.step is not None:
                    steps.append(frame.step)
                elif last is not None:  # a run's first frame: its step from the previous run's last
                    steps.append(float((frame.edge - last).abs().mean()))
                if frame.edge is not None:
                    last = frame.edge
                yield frame
    finally:
        for run in runs:
            with contextlib.suppress(Exception):
                ray.cancel(run)


def _estimate(first: RangeFrame, plan, ranges, size, progress: bool) -> dict:
    """The probe line of a single process, from the first worker's first frame, for the workers together."""
    render_part = max(first.seconds - first.encode_s, 1e-6) / len(plan.frames[0].parts)
    per_encode = first.encode_s / max(first.encodes, 1)
    encodes = sum(range_sets(plan, a, b) for a, b in ranges)
    parts = sum(len(f.parts) for f in plan.frames)
    estimate = (render_part * parts + per_encode * max(0, encodes - first.encodes)) / len(ranges)
    say(progress, f"{len(plan.frames)} frames at {size[1]}x{size[0]} from {plan.distinct_sets} context set(s) of "
        f"{plan.num_views} views ({plan.blended_frames} {plan.transition} frames round a switch) on {len(ranges)} "
        f"Ray worker(s): about {estimate:.0f} s (probe: {1000 * render_part:.0f} ms per render, "
        f"{per_encode:.2f} s per encode)")
    return {"probe_s": first.seconds, "render_s_per_set_frame": render_part, "encode_s_per_set": per_encode,
            "estimate_s": estimate, "workers": len(ranges)}


def render_video_on_ray(enc, path, plan, cfg: FlythroughConfig, video: Path, stages: dict[str, float],
                        on_frame=None) -> tuple[list, list, WorkerTotals, dict, list[float]]:
    """:func:`pipelines.render.flythrough.render_video` on Ray workers (module docstring). Returns the fields of
    its FrameRun: the contact-sheet frames and indices, the workers' totals, the estimate, the frame steps."""
    ray = require_ray()
    device = resolve_device(cfg.device)
    knn_k, chunk = render_settings(enc.model, torch.device(device).type, path.size, cfg)
    t0 = time.perf_counter()
    with ray_session(cfg.ray) as address:
        workers, ranges = start_workers(ray, enc, path, plan, cfg, knn_k, chunk, device)
        steps: list[float] = []
        items = _ordered(ray, workers, ranges, steps)
        try:
            stages["workers"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            first = next(items)
            probe_s = time.perf_counter() - t0
            estimate = _estimate(first, plan, ranges, path.size, cfg.progress)

            def images():
                yield first.image
                for frame in items:
                    yield frame.image

            sink = open_sink(video, cfg.output_format, cfg.fps, cfg.crf, cfg.overwrite)
            kept, kept_idx = stream_frames(counted(images(), on_frame, path.frames), path.frames, sink,
                                           cfg.contact_frames, cfg.progress, stages)
            stats = _unwrap(ray, lambda: ray.get([w.stats.remote() for w in workers]))
        finally:
            items.close()  # cancels what is still running
            for worker in workers:
                with contextlib.suppress(Exception):
                    ray.kill(worker)
    for message in dict.fromkeys(m for w in stats for m in w["warnings"]):
        warnings.warn(message, stacklevel=2)
    totals = WorkerTotals(stats, ranges, knn_k, chunk, address)
    # the workers ran side by side: the wait is split between encoding and rendering as their busy time was
    wait = stages["render"] + probe_s
    share = totals.encode_s / max(sum(w["busy_s"] for w in stats), 1e-9)
    stages["render"] = (1.0 - min(share, 1.0)) * wait
    stages["encode"] += min(share, 1.0) * wait
    return kept, kept_idx, totals, estimate, steps
