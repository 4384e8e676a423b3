"""Per-frame context: the views that serve each frame, the encode cache, cross-fades without popping,
PNG frames, `_cameras.json` round trips and the support warning."""

from __future__ import annotations

import json
import warnings

import imageio_ffmpeg
import numpy as np
import pytest
import torch
from conftest import shared_set
from hypothesis import given
from hypothesis import strategies as st

from pipelines.render.camera_files import load_cameras_json, save_camera_path
from pipelines.render.config import FlythroughConfig, FlythroughError
from pipelines.render.context_choice import PointSetCache, plan_context, point_set_bytes, view_costs
from pipelines.render.flythrough import run_flythrough
from pipelines.render.frame_sinks import read_png_frames
from pipelines.render.outputs import output_paths
from pointweave.poses import look_at_w2c
from pointweave.scene import Scene
from synth.scenes import ProceduralConfig, write_scene

UP = np.array([0.0, -1.0, 0.0])


def ring(n: int, radius: float = 4.0, arc: float = 2 * np.pi, jitter: float = 0.0, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, arc, n, endpoint=arc < 2 * np.pi)
    eyes = np.stack([radius * np.cos(theta), 0.5 + jitter * rng.standard_normal(n), radius * np.sin(theta)], -1)
    return torch.from_numpy(look_at_w2c(eyes, np.zeros_like(eyes), UP))


@given(st.integers(3, 30), st.integers(2, 4), st.floats(0.0, 0.3), st.integers(0, 1000))
def test_a_frame_at_a_capture_camera_gets_that_camera(n, views, jitter, seed):
    capture = ring(n, jitter=jitter, seed=seed)
    views = min(views, n)
    plan = plan_context(capture, capture, views)
    for i, frame in enumerate(plan.frames):
        for key, weight in frame.parts:
            assert i in key and len(key) in (views, views + 1)  # a union transition renders N + 1 views
            assert 0.0 < weight <= 1.0
        if len(frame.parts) == 2:  # union transition: the frame's own set and its union with the next
            (a, _), (b, _) = frame.parts
            assert a < b or b < a
        assert sum(w for _, w in frame.parts) == pytest.approx(1.0)
        assert plan.orders[frame.parts[0][0]][0] == i or len(frame.parts) > 1 or plan.orders[frame.parts[0][0]]


@given(st.floats(1e-6, 1e6), st.floats(-1e4, 1e4))
def test_view_costs_rank_the_same_in_any_units(scale, shift_in_scene_units):
    shift = shift_in_scene_units * scale  # float64 keeps ~1e-16 of the offset: stay within what it can hold
    capture = ring(12, jitter=0.1)
    path = ring(40, radius=4.2, arc=np.pi)

    def moved(m: torch.Tensor) -> torch.Tensor:
        out = m.clone()
        R, t = m[:, :3, :3], m[:, :3, 3]
        centres = -torch.einsum("nji,nj->ni", R, t) * scale + shift
        out[:, :3, 3] = -torch.einsum("nij,nj->ni", R, centres)
        return out

    a = view_costs(path, capture, depth=4.0)
    b = view_costs(moved(path), moved(capture), depth=4.0 * scale)
    assert np.allclose(a, b, rtol=1e-6, atol=1e-6)
    assert np.all(np.isfinite(a))


def test_cross_fade_weights_are_continuous_along_a_path():
    capture = ring(16)
    path = ring(400, radius=4.0, arc=2 * np.pi * 0.999)
    plan = plan_context(path, capture, 2, margin_spacings=1.0, transition="crossfade")
    # the weight of every set along the path, frame by frame
    keys = sorted(plan.orders, key=sorted)
    weights = np.array([[dict(f.parts).get(k, 0.0) for k in keys] for f in plan.frames])
    assert np.abs(np.diff(weights, axis=0)).max() < 0.05  # 400 frames: no set appears or leaves at once
    assert plan.blended_frames > 0 and len(plan.switches()) >= 15
    hard = plan_context(path, capture, 2, margin_spacings=0.0)
    assert hard.blended_frames == 0


@pytest.mark.parametrize("transition", ["union", "crossfade"])
def test_transitions_are_continuous_and_union_renders_the_swap_once(transition):
    capture = ring(16)
    path = ring(400, radius=4.0, arc=2 * np.pi * 0.999)
    plan = plan_context(path, capture, 3, margin_spacings=1.0, transition=transition)
    assert plan.transition == transition
    keys = sorted(plan.orders, key=sorted)
    weights = np.array([[dict(f.parts).get(k, 0.0) for k in keys] for f in plan.frames])
    assert np.abs(np.diff(weights, axis=0)).max() < 0.1  # nothing appears or leaves at once
    assert np.allclose(weights.sum(1), 1.0)
    for frame in plan.frames:
        sizes = sorted(len(k) for k, _ in frame.parts)
        if transition == "crossfade":
            assert sizes in ([3], [3, 3])
        else:  # never two different 3-view sets blended: the frame's set, or it with its union, or the union alone
            assert sizes in ([3], [4], [3, 4])
    if transition == "union":
        assert any(len(f.parts) == 1 and len(f.parts[0][0]) == 4 for f in plan.frames)  # the swap: one render
    with pytest.raises(ValueError, match="transition"):
        plan_context(path, capture, 3, transition="dissolve")


def test_auto_transition_is_union_except_around_an_object():
    from pipelines.render.frame_context import resolve_transition

    around = ring(12)  # cameras round a point, all looking at it
    eyes = np.stack([np.linspace(-1.0, 1.0, 8), np.zeros(8), np.full(8, -4.0)], -1)
    forward = look_at_w2c(eyes, eyes + np.array([0.0, 0.0, 4.0]), UP)  # a sideways sweep, all looking ahead
    assert resolve_transition("auto", around) == "crossfade"
    assert resolve_transition("auto", forward) == "union"
    assert resolve_transition("crossfade", forward) == "crossfade"
    assert resolve_transition("union", around) == "union"


def test_near_duplicate_views_are_not_both_chosen():
    capture = ring(8)
    doubled = torch.cat([capture, capture.clone()])  # every photo twice, at the same place
    doubled[8:, :3, 3] += 1e-9
    plan = plan_context(capture[:1], doubled, 2)
    for key, _ in plan.frames[0].parts:  # the set and, at a switch, its union with the next: no photo twice
        assert len({m % 8 for m in key}) == len(key) >= 2


class _Points:  # what point_set_bytes measures: the tensors of a PointSet
    def __init__(self, numel: int):
        self.positions = torch.zeros(numel)


def test_cache_is_lru_and_bounded():
    cache = PointSetCache(budget_bytes=3 * 4000)
    calls = []

    def enc(name):
        def f():
            calls.append(name)
            return _Points(1000), name
        return f

    for name in ["a", "b", "a", "c", "d", "a", "b"]:
        cache.get(name, enc(name))
    assert point_set_bytes(_Points(1000)) == 4000
    # a, b, c fit; d evicts the least recently used (b); a is then a hit; b is encoded again
    assert calls == ["a", "b", "c", "d", "b"]
    assert cache.hits == 2 and cache.encoded == 5 and cache.evicted == 2
    assert cache.bytes <= 3 * 4000 and cache.peak_items == 3
    tiny = PointSetCache(budget_bytes=1)
    tiny.get("x", enc("x"))
    assert list(tiny.items) == ["x"]  # always keeps the newest, whatever its size


# ------------------------------------------------------------------------------ end to end (small)

@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    cfg = ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1)
    write_scene(11, root / "scene", cfg, num_views=6)
    return root / "scene"


def _cfg(**kw) -> FlythroughConfig:
    base = dict(frames=8, size=(32, 40), untrained=True, progress=False, overwrite=True)
    base.update(kw)
    return FlythroughConfig(**base)


def _decode(path) -> np.ndarray:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])


@pytest.fixture(scope="module")
def png_run(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("png")
    summary = run_flythrough(scene_dir, out / "frames", _cfg(output_format="images", trajectory="interpolate"))
    return out, summary


def test_png_frames_run(png_run):
    out, summary = png_run
    files = sorted((out / "frames").iterdir())
    assert [f.name for f in files] == [f"frame_{i:05d}.png" for i in range(8)]
    frames = read_png_frames(out / "frames")
    assert frames.shape == (8, 32, 40, 3)
    for side in ("contact", "cameras", "timings", "support"):
        assert output_paths(out / "frames", "images")[side].is_file()
    ctx = summary["context"]
    assert ctx["mode"] == "per-frame" and ctx["views_per_set"] == 2
    assert ctx["transition"] in ("union", "crossfade")  # auto resolved to one of them, and said
    assert ctx["sets_encoded"] == ctx["distinct_sets"] >= 2  # each set once
    parts = sum(len(c["context"]) for c in json.loads((out / "frames_cameras.json").read_text())["cameras"])
    assert ctx["sets_encoded"] + ctx["cache_hits"] == parts  # every other use was a cache hit
    timings = json.loads((out / "frames_timings.json").read_text())
    assert timings["context"]["cache_hits"] == ctx["cache_hits"] and timings["estimate"]["estimate_s"] > 0


def test_mp4_and_png_give_the_same_frames(png_run, scene_dir, tmp_path):
    out, _ = png_run
    run_flythrough(scene_dir, tmp_path / "fly.mp4", _cfg(trajectory="interpolate", crf=1))
    video = _decode(tmp_path / "fly.mp4").astype(np.float64)
    frames = read_png_frames(out / "frames").astype(np.float64)
    assert video.shape == frames.shape
    # luma: yuv420p halves the chroma resolution, which random-weight renders are full of
    luma = np.array([0.299, 0.587, 0.114])
    mse = (((video - frames) @ luma) ** 2).mean(axis=(1, 2))
    assert (10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12))).min() > 35  # same frames, up to H.264
    other = np.roll(frames, 1, axis=0)  # and a different frame is far from it
    assert (((video - other) @ luma) ** 2).mean() > 10 * mse.max()


def test_cameras_json_round_trip_renders_identical_frames(png_run, scene_dir, tmp_path):
    out, _ = png_run
    cameras = out / "frames_cameras.json"
    data = json.loads(cameras.read_text())
    assert data["schema"] == "pointweave.cameras" and data["frame"] == "world"
    assert {"support", "context"} <= set(data["cameras"][0])
    run_flythrough(scene_dir, tmp_path / "again", _cfg(output_format="images", trajectory=str(cameras)))
    a = read_png_frames(out / "frames").astype(np.int16)
    b = read_png_frames(tmp_path / "again").astype(np.int16)
    assert a.shape == b.shape and np.abs(a - b).max() <= 1
    w2c_a, _, _, _ = load_cameras_json(cameras)
    w2c_b, _, _, _ = load_cameras_json(tmp_path / "again_cameras.json")
    assert torch.allclose(w2c_a, w2c_b, atol=1e-9)


def test_fixed_context_encodes_once(scene_dir, tmp_path):
    summary = run_flythrough(scene_dir, tmp_path / "fixed.mp4", _cfg(fixed_context=True, context=3))
    assert summary["context"]["mode"] == "fixed" and summary["context"]["sets_encoded"] == 0  # encoded up front
    assert summary["context"]["distinct_sets"] == 1 and summary["context"]["cache_hits"] == 8
    assert summary["points"] > 0


def test_a_path_off_the_photos_warns(scene_dir, tmp_path):
    scene = Scene.load(scene_dir)
    centres = scene.centers()
    far = centres.mean(0) + 50 * (centres.max(0) - centres.min(0) + 1)
    w2c = look_at_w2c(np.stack([far, far + 0.1]), np.stack([centres.mean(0)] * 2), UP)
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 16], [0, 0, 1]], dtype=torch.float64)
    path = save_camera_path(tmp_path / "camera_path.json", w2c, K.expand(2, 3, 3), (32, 40))
    with pytest.warns(UserWarning, match="leaves the photos' support"):
        run_flythrough(scene_dir, tmp_path / "off.mp4", _cfg(trajectory=str(path), frames=2))
    # a path through the photos themselves does not warn
    on = save_camera_path(tmp_path / "on.json", torch.from_numpy(scene.w2c_array()),
                          torch.from_numpy(scene.K_array()), (scene.views[0].height, scene.views[0].width))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        try:
            run_flythrough(scene_dir, tmp_path / "on.mp4", _cfg(trajectory=str(on), size=None))
        except UserWarning as w:
            assert "support" not in str(w), w  # only the untrained-model warning may appear


def test_interrupt_leaves_no_png_folder(scene_dir, tmp_path, monkeypatch):
    import pipelines.render.flythrough as fly

    real = fly.ContextRenderer.frames

    def interrupted(self, *args, **kwargs):
        for i, frame in enumerate(real(self, *args, **kwargs)):
            if i == 3:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(fly.ContextRenderer, "frames", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_flythrough(scene_dir, tmp_path / "cut", _cfg(output_format="images"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kw, message", [({"output_format": "gif"}, "--output-format"),
                                         ({"blend": -1.0}, "--blend"), ({"context": 9}, "--context")])
def test_bad_context_options_fail_in_one_line(scene_dir, tmp_path, kw, message):
    with pytest.raises(FlythroughError, match=message):
        run_flythrough(scene_dir, tmp_path / "x.mp4", _cfg(**kw))
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ a real capture

@pytest.fixture(scope="module")
def real_ring(tmp_path_factory):
    from ingest import ingest_any

    if not shared_set("middlebury_templeSparseRing").exists():
        pytest.skip("../shared/data/middlebury_templeSparseRing not found")
    root = tmp_path_factory.mktemp("ring")
    ingest_any(shared_set("middlebury_templeSparseRing"), root / "scene", overwrite=True)
    return root / "scene"


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("size, encode_size, blend", [((48, 64), None, "each"), ((96, 128), (48, 64), "each"),
                                                      ((96, 128), (48, 64), "dominant")])
def test_no_popping_at_context_switches_on_a_real_ring(real_ring, tmp_path, monkeypatch, size, encode_size, blend):
    """At the encode size, and above it with the photos' detail (every set lifted, or the heavier one)."""
    import dataclasses

    from pointweave.model import detail

    monkeypatch.setitem(detail.DETAIL_LEVELS, "transfer", dataclasses.replace(detail.DETAIL_LEVELS["transfer"],
                                                                             blend=blend))
    summary = run_flythrough(real_ring, tmp_path / "ring.mp4",
                             FlythroughConfig(frames=40, size=size, encode_size=encode_size, progress=False,
                                              trajectory="auto"))
    steps = summary["frame_steps"]
    assert summary["context"]["switches"] >= 8 and summary["context"]["blended_frames"] > 0
    assert summary["support"]["supported"]
    assert ("detail" in summary["model_render_stages_s"]) == (encode_size is not None)
    assert steps["max_at_switch"] <= steps["max_elsewhere"], steps


@pytest.mark.parametrize("fixed", [False, True])
def test_context_above_the_scenes_views_is_one_line_naming_the_fix(scene_dir, tmp_path, fixed):
    with pytest.raises(FlythroughError) as err:
        run_flythrough(scene_dir, tmp_path / "v.mp4", _cfg(context=7, fixed_context=fixed))
    text = str(err.value)
    assert "\n" not in text and "6 views" in text and "--context 7" in text and "lower --context" in text
    assert not (tmp_path / "v.mp4").exists()
