"""Fly-throughs on Ray (``--ray``): runs of frames rendered apart give the single-process frames bit for bit
(the refinement memo included), on a two-worker local Ray the PNG frames are identical, Ctrl-C leaves no
output and no worker, and without Ray ``--ray`` is one line naming the install."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
import torch

from pipelines.render.config import FlythroughConfig, FlythroughError
from pipelines.render.context_choice import PointSetCache
from pipelines.render.context_render import ContextRenderer
from pipelines.render.flythrough import plan_route, run_flythrough
from pipelines.render.frame_loop import render_settings
from pipelines.render.frame_ranges import RangeRenderer, frame_ranges, memo_holders
from pipelines.render.frame_sinks import read_png_frames
from pipelines.render.inputs import encode_input
from pipelines.render.report import new_stages
from pointweave.model.detail import detail_setting
from synth.scenes import ProceduralConfig, write_scene

try:
    import ray
except ImportError:
    ray = None

needs_ray = pytest.mark.skipif(ray is None, reason="ray is not installed: pip install -e '.[cluster]' (make test "
                                                   "installs it)")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray_scene")
    write_scene(11, root / "scene", ProceduralConfig(size=(48, 64), regime_weights={"orbit": 1.0}, supersample=1),
                num_views=6)
    return root / "scene"


def _cfg(**kw) -> FlythroughConfig:
    # refine is on (the commands' default): the memo is what could make a run's frames order-dependent
    base = dict(frames=10, size=(32, 40), untrained=True, progress=False, overwrite=True, output_format="images",
                trajectory="interpolate")
    base.update(kw)
    return FlythroughConfig(**base)


def _renderers(scene_dir, tmp_path, cfg):
    enc = encode_input(scene_dir, cfg, tmp_path / "unused_scene", new_stages(), encode=False)
    route = plan_route(enc, cfg, tmp_path / "support.png")
    knn_k, chunk = render_settings(enc.model, "cpu", route.path.size, cfg)

    def make(cls=ContextRenderer, **kw):
        return cls(enc.model, enc.scene, route.plan, enc.similarity, enc.encode_size,
                   PointSetCache(cfg.memory_budget_mb * 2**20), knn_k=knn_k, chunk=chunk,
                   options=enc.info.options, detail=detail_setting(cfg.detail), **kw)

    return route, make


@pytest.mark.slow
@pytest.mark.parametrize("kw", [{}, {"transition": "crossfade", "size": (48, 64), "encode_size": (24, 32)}],
                         ids=["union", "crossfade-detail"])
def test_runs_rendered_apart_are_the_whole_path_bit_for_bit(scene_dir, tmp_path, kw):
    cfg = _cfg(**kw)
    route, make = _renderers(scene_dir, tmp_path, cfg)
    path, plan = route.path, route.plan
    whole = list(make().frames(path.w2c, path.K, path.size))
    ranges = frame_ranges(plan, 3)
    assert ranges[0][0] == 0 and ranges[-1][1] == path.frames and len(ranges) == 3
    holders = memo_holders(plan)
    parts, warmups = [], []
    for start, stop in ranges:
        renderer = make(RangeRenderer, holders=holders)
        parts += list(renderer.frames(path.w2c[start:stop], path.K[start:stop], path.size,
                                      plan_frames=plan.frames[start:stop]))
        warmups.append(renderer.warmups)
    assert len(parts) == len(whole)
    assert all(torch.equal(a, b) for a, b in zip(parts, whole, strict=True))
    assert warmups[0] == 0 and max(warmups) >= 1  # a later run met photos an earlier set refined
    # a plain renderer on that run alone refines those photos in its own sets: its frames differ
    start, stop = ranges[int(np.argmax(warmups))]
    alone = list(make().frames(path.w2c[start:stop], path.K[start:stop], path.size,
                               plan_frames=plan.frames[start:stop]))
    assert not all(torch.equal(a, b) for a, b in zip(alone, whole[start:stop], strict=True))


def test_frame_ranges_cover_the_path_in_order():
    class Frame:
        def __init__(self, n):
            self.parts = [None] * n

    class Plan:
        frames = [Frame(1)] * 6 + [Frame(2)] * 3 + [Frame(1)]

    for parts in (1, 2, 3, 7, 10, 50):
        ranges = frame_ranges(Plan, parts)
        assert len(ranges) == min(parts, 10) and all(a < b for a, b in ranges)
        assert [a for a, _ in ranges] == [0] + [b for _, b in ranges[:-1]] and ranges[-1][1] == 10
    assert frame_ranges(Plan, 2) == [(0, 6), (6, 10)]  # 6 set renders either side


@pytest.fixture(scope="module")
def two_workers():
    import logging

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.ERROR, _node_ip_address="127.0.0.1")
    yield
    ray.shutdown()


@needs_ray
@pytest.mark.slow
def test_two_ray_workers_write_the_single_process_frames(scene_dir, tmp_path, two_workers):
    """The workers render with one torch thread each; so does the process they are compared with (torch's
    intra-op threading itself moves a colour by a few 1/255 between one and two threads)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = run_flythrough(scene_dir, tmp_path / "single", _cfg())
    finally:
        torch.set_num_threads(threads)
    on_ray = run_flythrough(scene_dir, tmp_path / "ray", _cfg(ray="auto"))
    a, b = read_png_frames(tmp_path / "single"), read_png_frames(tmp_path / "ray")
    assert a.shape == b.shape == (10, 32, 40, 3) and np.array_equal(a, b)
    assert on_ray["ray"]["workers"] == 2
    assert all(w["threads"] == 1 for w in on_ray["ray"]["per_worker"])
    assert on_ray["ray"]["per_worker"][0]["frames"][0] == 0 and on_ray["ray"]["per_worker"][-1]["frames"][1] == 10
    assert on_ray["frame_steps"]["per_frame"] == pytest.approx(single["frame_steps"]["per_frame"], abs=1e-6)
    assert len(on_ray["frame_steps"]["per_frame"]) == 9
    assert on_ray["estimate"]["estimate_s"] > 0 and on_ray["stages_s"]["workers"] > 0
    assert (tmp_path / "ray_contact.png").is_file() and (tmp_path / "ray_cameras.json").is_file()


@needs_ray
@pytest.mark.slow
def test_ctrl_c_on_ray_leaves_no_output_and_no_worker(scene_dir, tmp_path, two_workers):
    def interrupt(done, total):
        if done == 3:
            raise KeyboardInterrupt

    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(KeyboardInterrupt):
        run_flythrough(scene_dir, out / "cut", _cfg(ray="auto"), on_frame=interrupt)
    assert [p.name for p in out.iterdir()] == []
    deadline = time.time() + 30
    while ray.available_resources().get("CPU", 0) < 2 and time.time() < deadline:  # the killed workers' CPUs
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 2


def test_ray_flag_without_ray_is_one_line(scene_dir, tmp_path, monkeypatch, capsys):
    from pipelines.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(FlythroughError, match=r"pip install -e '\.\[cluster\]'"):
        run_flythrough(scene_dir, tmp_path / "x", _cfg(ray="auto"))
    assert main(["flythrough", str(scene_dir), "-o", str(tmp_path / "y.mp4"), "--untrained", "--quiet",
                 "--ray", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pointweave flythrough: error: --ray needs Ray, which is not installed; install it with "
                   "pip install -e '.[cluster]'"]
    assert list(tmp_path.iterdir()) == []  # refused before any stage: nothing ingested, nothing written
