"""`pointweave view`: path editor, camera_path.json in both nerfstudio formats, the progressive loop,
the live renderer, the local-only default, and one end-to-end run in headless Chromium."""

from __future__ import annotations

import json
import math
import shutil
import socket
import subprocess
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.render.camera_files import CameraPathError, camera_path_fps, load_cameras_json, read_camera_path
from pipelines.render.config import FlythroughConfig
from pipelines.render.flythrough import run_flythrough
from pipelines.viewer.headless import DevTools, free_port, wait_for
from pipelines.viewer.live import LiveRenderer, RenderCancelled, view_size
from pipelines.viewer.overlay import SupportReading, tint
from pipelines.viewer.path_editor import PathModel
from pipelines.viewer.progressive import ProgressiveLoop, refine_widths
from pointweave.normalize import Similarity
from pointweave.poses import look_at_w2c
from synth.scenes import ProceduralConfig, write_scene

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def ring_w2c(n: int, radius: float = 3.0, height: float = 0.5) -> np.ndarray:
    angles = np.linspace(0, 1.5 * math.pi, n)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, height)], -1)
    return look_at_w2c(eyes, np.zeros_like(eyes), np.array([0.0, 0.0, 1.0]))


def c2w_gl(w2c: np.ndarray) -> np.ndarray:
    return np.linalg.inv(w2c) @ GL_TO_CV


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("viewer")
    cfg = ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1)
    write_scene(7, root / "scene", cfg, num_views=5)
    return root / "scene"


@pytest.fixture(scope="module")
def source(scene_dir, tmp_path_factory):
    from pipelines.viewer.source import load_source

    with warnings.catch_warnings():  # the untrained model's warning (once per process)
        warnings.simplefilter("ignore", UserWarning)
        return load_source(scene_dir, FlythroughConfig(untrained=True, progress=False),
                           tmp_path_factory.mktemp("ingest"))


# ---------------------------------------------------------------------------------------------- path editor

def test_path_editor_edits():
    path = PathModel(size=(48, 64), fps=10, seconds=1.0)
    keys = ring_w2c(4)
    for M in keys[:3]:
        path.add(M, fov=40)
    assert path.add(keys[3], fov=60, index=1) == 1
    assert [k.fov for k in path.keyframes] == [40, 60, 40, 40]
    assert path.move(1, 5) == 3 and path.keyframes[3].fov == 60
    assert path.move(3, -1) == 2
    path.remove(2)
    assert len(path.keyframes) == 3 and all(k.fov == 40 for k in path.keyframes)
    path.set_fov(0, 30)
    with pytest.raises(IndexError):
        path.remove(7)
    with pytest.raises(ValueError):
        path.set_fov(0, 180)
    with pytest.raises(ValueError):
        path.set_timing(seconds=0)
    with pytest.raises(ValueError):
        path.add(np.full((4, 4), np.nan))
    assert path.num_frames == 10
    w2c, K = path.cameras()
    assert w2c.shape == (10, 4, 4) and K.shape == (10, 3, 3)
    # the ends are the first and last keyframes exactly; FOV follows the keys
    assert np.allclose(w2c[0].numpy(), path.keyframes[0].w2c) and np.allclose(w2c[-1].numpy(), path.keyframes[-1].w2c)
    fov = path.fov_deg(K)
    assert fov[0] == pytest.approx(30) and fov[-1] == pytest.approx(40)
    assert np.allclose(path.at(0.0)[0], path.keyframes[0].w2c) and path.curve(50).shape == (10, 3)
    path.loop = True
    w2c_loop, _ = path.cameras()
    assert w2c_loop.shape[0] == 10 and not np.allclose(w2c_loop[-1].numpy(), path.keyframes[0].w2c)
    path.clear()
    with pytest.raises(ValueError, match="no keyframes"):
        path.cameras()


def test_editor_camera_path_round_trip(tmp_path):
    from scipy.spatial.transform import Rotation

    R = torch.from_numpy(Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix())
    sim = Similarity(R, torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64), 2.5)
    path = PathModel(size=(30, 40), fps=12, seconds=1.5, extra={"crop": None, "smoothness_value": 0.5})
    for i, M in enumerate(ring_w2c(3)):
        path.add(M, fov=45 + 5 * i, aspect=4 / 3)
    out = path.save(tmp_path / "camera_path.json", similarity=sim)
    data = json.loads(out.read_text())
    assert data["fps"] == 12 and data["seconds"] == 1.5 and len(data["camera_path"]) == 18
    assert (data["render_width"], data["render_height"]) == (40, 30) and data["smoothness_value"] == 0.5
    assert all(isinstance(k["matrix"], list) and len(k["matrix"]) == 16 for k in data["keyframes"])
    cp = read_camera_path(out, similarity=sim)
    w2c, K = path.cameras()
    assert torch.allclose(cp.w2c, w2c, atol=1e-9) and torch.allclose(cp.K, K, atol=1e-9)
    assert cp.layout == "viser" and camera_path_fps(cp, 30.0) == (12.0, None)
    back = PathModel.load(out, similarity=sim)
    assert len(back.keyframes) == 3 and back.fps == 12 and back.seconds == 1.5 and back.size == (30, 40)
    for a, b in zip(path.keyframes, back.keyframes, strict=True):
        assert np.allclose(a.w2c, b.w2c, atol=1e-9) and a.fov == pytest.approx(b.fov)
    assert back.extra["smoothness_value"] == 0.5


def _viser_fixture(keys: np.ndarray) -> dict:
    """A camera_path.json as nerfstudio's viser viewer writes it (written by hand from its export code)."""
    frames = []
    for t in np.linspace(0, 1, 8):
        M = keys[0] if t < 0.5 else keys[1]
        frames.append({"camera_to_world": c2w_gl(M).reshape(-1).tolist(), "fov": 55.0, "aspect": 1.5})
    return {"default_fov": 55.0, "default_transition_sec": 2.0,
            "keyframes": [{"matrix": c2w_gl(M).reshape(-1).tolist(), "fov": 55.0, "aspect": 1.5,
                           "override_transition_enabled": False, "override_transition_sec": None} for M in keys],
            "camera_type": "perspective", "render_height": 32, "render_width": 48, "fps": 4, "seconds": 2.0,
            "is_cycle": False, "smoothness_value": 0.5, "camera_path": frames}


def _legacy_fixture(keys: np.ndarray) -> dict:
    """The legacy (three.js) viewer's file: keyframe matrices as JSON text of Matrix4.toArray() (column-major),
    ``properties`` strings, ``crop`` and a row-major ``camera_path``."""
    return {"keyframes": [{"matrix": json.dumps(c2w_gl(M).T.reshape(-1).tolist()), "fov": 50, "aspect": 1.0,
                           "properties": json.dumps([["FOV", 50], ["NAME", f"Camera {i}"], ["TIME", i / 2]])}
                          for i, M in enumerate(keys)],
            "camera_type": "perspective", "render_height": 24, "render_width": 24,
            "camera_path": [{"camera_to_world": c2w_gl(M).reshape(-1).tolist(), "fov": 50, "aspect": 1.0}
                            for M in keys],
            "fps": 2, "seconds": 1.5, "smoothness_value": 0.5, "is_cycle": False,
            "crop": {"crop_bg_color": {"r": 10, "g": 20, "b": 30}, "crop_center": [0, 0, 0],
                     "crop_scale": [2, 2, 2]}}


def test_nerfstudio_viser_file_loads(tmp_path):
    keys = ring_w2c(2)
    f = tmp_path / "viser.json"
    f.write_text(json.dumps(_viser_fixture(keys)))
    cp = read_camera_path(f)
    assert cp.size == (32, 48) and cp.w2c.shape[0] == 8 and cp.layout == "viser"
    assert np.allclose(cp.w2c[0].numpy(), keys[0], atol=1e-9) and np.allclose(cp.fov_deg, 55.0)
    assert cp.K[0, 1, 1].item() == pytest.approx(32 / (2 * math.tan(math.radians(27.5))))
    path = PathModel.load(f)
    assert len(path.keyframes) == 2 and path.fps == 4 and path.seconds == 2.0
    assert np.allclose(path.keyframes[1].w2c, keys[1], atol=1e-9) and path.keyframes[0].aspect == 1.5


def test_nerfstudio_legacy_file_loads_and_keeps_crop(tmp_path):
    keys = ring_w2c(3)
    f = tmp_path / "legacy.json"
    f.write_text(json.dumps(_legacy_fixture(keys)))
    cp = read_camera_path(f)
    assert cp.layout == "legacy" and cp.w2c.shape[0] == 3
    for key, M in zip(cp.keyframes, keys, strict=True):  # column-major text read the right way round
        assert np.allclose(key["w2c"].numpy(), M, atol=1e-9)
    fps, note = camera_path_fps(cp, 30.0)  # 3 cameras but fps x seconds = 3: agrees
    assert fps == 2 and note is None
    path = PathModel.load(f)
    assert len(path.keyframes) == 3 and path.extra["crop"]["crop_bg_color"]["b"] == 30
    out = path.save(tmp_path / "again.json")
    assert json.loads(out.read_text())["crop"]["crop_scale"] == [2, 2, 2]


def test_keyframes_only_file_is_interpolated_over_its_duration(tmp_path):
    data = _viser_fixture(ring_w2c(3))
    del data["camera_path"]
    data["fps"], data["seconds"] = 5, 2.0
    f = tmp_path / "keys.json"
    f.write_text(json.dumps(data))
    cp = read_camera_path(f)
    assert cp.w2c.shape[0] == 10 and camera_path_fps(cp, 30.0)[0] == 5


def test_camera_path_fps_rules(tmp_path):
    keys = ring_w2c(2)
    data = _viser_fixture(keys)  # 8 cameras
    f = tmp_path / "p.json"
    for fps, seconds, want in [(4, 2.0, 4.0), (24, 10.0, 0.8), (None, 4.0, 2.0), (6, None, 6.0), (None, None, 30.0)]:
        data["fps"], data["seconds"] = fps, seconds
        f.write_text(json.dumps(data))
        got, note = camera_path_fps(read_camera_path(f), 30.0)
        assert got == pytest.approx(want)
        assert (note is not None) == (fps == 24)
    data["render_width"] = None  # width from the frames' aspect
    data["fps"], data["seconds"] = 4, 2.0
    f.write_text(json.dumps(data))
    assert read_camera_path(f).size == (32, 48)
    data["fps"] = -1
    f.write_text(json.dumps(data))
    with pytest.raises(CameraPathError, match="fps must be positive"):
        read_camera_path(f)
    bad = _legacy_fixture(keys)
    bad["keyframes"][0]["matrix"] = "[1, 2"
    f.write_text(json.dumps(bad))  # nerfstudio renders camera_path only: so does the fly-through
    cp = read_camera_path(f)
    assert cp.w2c.shape[0] == 2 and not cp.keyframes and "keyframes[0]" in cp.notes[0]
    assert len(PathModel.load(f).keyframes) == 2
    del bad["camera_path"]
    f.write_text(json.dumps(bad))
    with pytest.raises(CameraPathError, match=r"keyframes\[0\]"):
        read_camera_path(f)


def test_editor_path_renders_through_flythrough_with_its_fps_and_size(scene_dir, source, tmp_path):
    """A camera_path.json written by the editor renders through `flythrough --trajectory` to the same
    cameras, at the file's fps, duration and render size."""
    import imageio_ffmpeg

    path = PathModel(size=(24, 32), fps=8, seconds=0.75)
    w2c = source.capture_w2c.numpy()
    for i in (0, 2, 4):
        path.add(w2c[i], fov=50)
    saved = path.save(tmp_path / "camera_path.json", similarity=source.similarity)
    cfg = FlythroughConfig(trajectory=str(saved), untrained=True, progress=False)  # no --fps: the file's
    summary = run_flythrough(scene_dir, tmp_path / "out.mp4", cfg)
    assert summary["fps"] == 8 and summary["frames"] == 6 and summary["video_size"] == [24, 32]
    given = run_flythrough(scene_dir, tmp_path / "given.mp4",
                           FlythroughConfig(trajectory=str(saved), untrained=True, progress=False, fps=12.0))
    assert given["fps"] == 12 and given["frames"] == 6  # an --fps the user typed wins, the cameras stay
    frames, secs = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "out.mp4"))
    assert frames == 6 and secs == pytest.approx(0.75, abs=0.01)
    cams, K, size, frame = load_cameras_json(tmp_path / "out_cameras.json")
    assert frame == "world" and size == (24, 32)
    want_w2c, want_K = path.cameras()
    world = source.similarity.w2c_to_world(want_w2c)
    assert torch.allclose(cams, world, atol=1e-6) and torch.allclose(K, want_K, atol=1e-6)


# ---------------------------------------------------------------------------------------------- progressive loop

def test_refine_widths():
    assert refine_widths(80, 256) == [80, 144, 256]
    assert refine_widths(64, 64) == [64] and refine_widths(128, 96) == [96]
    w = refine_widths(64, 512, steps=3)
    assert w[0] == 64 and w[-1] == 512 and all(a < b for a, b in zip(w, w[1:], strict=False))


def test_progressive_loop_refines_when_still_and_cancels_on_move():
    log: list[tuple] = []
    started = threading.Event()

    def render(view, width, cancelled):
        started.set()
        for _ in range(int(width / 4)):  # 10 ms per 4 px: a cancellable render (160 ms at 64 px, room
            if cancelled():              # for a loaded machine between the test's steps)
                log.append(("cancelled", view, width))
                raise RenderCancelled
            time.sleep(0.01)
        return (view, width)

    published = []
    loop = ProgressiveLoop(render, lambda v, w, r, final: published.append((v, w, final)),
                           lambda: [16, 32, 64], settle_s=0.3)
    try:
        loop.request("A")
        assert loop.idle(5.0)
        assert published == [("A", 16, False), ("A", 32, False), ("A", 64, True)]
        published.clear()
        loop.request("B")
        deadline = time.monotonic() + 5
        while not any(p[1] == 32 for p in published) and time.monotonic() < deadline:
            time.sleep(0.005)
        loop.request("C")  # B is refining to 64 now: it must stop and never show
        assert loop.idle(5.0)
        assert ("B", 64, True) not in published and ("cancelled", "B", 64) in log
        assert published[-3:] == [("C", 16, False), ("C", 32, False), ("C", 64, True)]
        # while moving (requests far faster than the settle time) only previews are shown, and each finishes
        published.clear()
        for i in range(6):
            loop.request(f"m{i}")
            time.sleep(0.03)
        assert loop.idle(5.0)
        assert all(w == 16 for _, w, _ in published[:-2]) and published[-1] == ("m5", 64, True)
        assert loop.cancelled_count >= 1
    finally:
        loop.stop()


def test_progressive_loop_reports_errors_and_keeps_going():
    errors = []

    def render(view, width, cancelled):
        if view == "bad":
            raise ValueError("camera is behind every photo\nsecond line")
        return width

    published = []
    loop = ProgressiveLoop(render, lambda v, w, r, f: published.append((v, w)), lambda: [8, 16], settle_s=0.0,
                           on_error=errors.append)
    try:
        loop.request("bad")
        assert loop.idle(5.0)
        loop.request("good")
        assert loop.idle(5.0)
        assert errors == ["render failed: ValueError: camera is behind every photo"]
        assert published == [("good", 8), ("good", 16)]
    finally:
        loop.stop()


# ---------------------------------------------------------------------------------------------- live render

def test_live_renderer_per_camera_context_cache_and_cancel(source):
    live = LiveRenderer(source.model, source.scene, source.similarity, source.encode_size, source.capture_w2c,
                        source.names, source.depth, source.cache, preset_points=source.preset_points)
    w2c = source.capture_w2c.numpy()
    fov, aspect = float(source.capture_fov[0]), 4 / 3
    first = live.render(w2c[0], fov, aspect, 32)
    assert first.image.shape == (24, 32, 3) and first.image.dtype == np.uint8 and first.ms > 0
    assert source.names[0] in first.views and len(first.views) == 2
    assert first.support.nearest == 0 and first.support.distance_spacings < 1e-6 and first.support.supported
    encoded = source.cache.encoded
    again = live.render(w2c[0], fov, aspect, 16)
    assert source.cache.encoded == encoded and again.views == first.views  # the cache is shared
    other = live.render(w2c[3], fov, aspect, 16)
    assert source.names[3] in other.views
    with pytest.raises(RenderCancelled):
        live.render(w2c[0], fov, aspect, 32, cancelled=lambda: True)
    calls = []
    with pytest.raises(RenderCancelled):  # cancelled mid-render, between chunks
        live.render(w2c[0], fov, aspect, 128, cancelled=lambda: calls.append(1) or len(calls) > 2)
    assert view_size(80, 16 / 9) == (45, 80)


def test_live_view_cross_fades_where_the_set_changes(source):
    """Between two photos the live view blends the two sets the fly-through would, so moving the camera
    across a switch changes the picture a little at a time."""
    live = LiveRenderer(source.model, source.scene, source.similarity, source.encode_size, source.capture_w2c,
                        source.names, source.depth, source.cache, preset_points=source.preset_points)
    from pipelines.render.trajectories import interpolate
    from pipelines.viewer.live import intrinsics_for

    path, _ = interpolate(source.capture_w2c, torch.eye(3, dtype=torch.float64), 60)  # through every photo
    blended_at = [i for i in range(len(path)) if len(live.context_parts(path[i])) == 2]
    assert blended_at, "no camera along the path is near a change of set"
    camera = path[blended_at[0]]
    parts = live.context_parts(camera)
    assert sum(w for _, w in parts) == pytest.approx(1.0) and all(0 < w < 1 for _, w in parts)
    fov, aspect = float(source.capture_fov[0]), 4 / 3
    blended = live.render(camera.numpy(), fov, aspect, 16).image.astype(np.float32)
    K = intrinsics_for(fov, (12, 16))
    renders = [live._render_set(key, camera, K, (12, 16), {}) for key, _ in parts]
    mix = sum(w * r for (_, w), r in zip(parts, renders, strict=True)).permute(1, 2, 0).numpy() * 255
    assert np.abs(blended - mix).max() <= 1.0


def test_the_live_point_budget_is_a_render_option_not_a_model_change(source):
    from pointweave.model.budget import budget_setting
    from pointweave.options import RenderOptions

    before = source.model.cfg
    live = LiveRenderer(source.model, source.scene, source.similarity, source.encode_size, source.capture_w2c,
                        source.names, source.depth, source.cache, preset_points=source.preset_points,
                        options=RenderOptions(K=7))
    live.set_point_budget("stride8")
    assert live.renderer.options == RenderOptions(K=7, point_budget=budget_setting("stride8"))
    assert len(source.cache.items) == 0  # sets encoded with the old budget are dropped
    live.set_point_budget(None)  # "preset": the options the model was loaded with
    assert live.renderer.options == RenderOptions(K=7) and source.model.cfg is before


def test_featured_ply_renders_live_and_through_the_render_button_path(scene_dir, tmp_path):
    from pipelines.cli import main
    from pipelines.render.flythrough import run_render
    from pipelines.viewer.source import load_source

    ply = tmp_path / "p.ply"
    assert main(["export-ply", str(scene_dir), "-o", str(ply), "--untrained", "--context", "3", "--quiet"]) == 0
    src = load_source(ply, FlythroughConfig(untrained=True, progress=False), tmp_path / "unused")
    assert src.kind == "ply" and src.scene is None and len(src.names) == 3 and len(src.thumbs) == 3
    assert len(src.cloud_xyz) == len(src.cloud_rgb) > 0
    live = LiveRenderer(src.model, None, src.similarity, src.encode_size, src.capture_w2c, src.names, src.depth,
                        src.cache, fixed_points=src.fixed_points)
    out = live.render(src.capture_w2c[1].numpy(), float(src.capture_fov[1]), 1.0, 24)
    assert out.image.shape == (24, 24, 3) and out.support.nearest == 1 and out.views == src.names
    path = PathModel(size=(16, 16), fps=4, seconds=0.5)
    path.add(src.capture_w2c[0].numpy())
    path.add(src.capture_w2c[2].numpy())
    saved = path.save(tmp_path / "cp.json", similarity=src.similarity)
    summary = run_render(ply, tmp_path / "ply.mp4", FlythroughConfig(trajectory=str(saved), untrained=True,
                                                                      progress=False))
    assert summary["frames"] == 2 and summary["fps"] == 4 and summary["video_size"] == [16, 16]


def test_support_overlay_tint():
    image = np.full((16, 16, 3), 128, np.uint8)
    inside = tint(image, SupportReading(0, 0.2, 5.0))
    outside = tint(image, SupportReading(0, 3.0, 5.0))
    assert (inside[8, 8] == 128).all() and inside[0, 0, 1] > inside[0, 0, 0]  # green frame only
    assert outside[8, 8, 0] > 128 > outside[8, 8, 1] and not SupportReading(0, 3.0, 5.0).supported
    assert "OUTSIDE" in SupportReading(1, 0.2, 45.0).text(["a", "b"]) and "from b" in SupportReading(1, 0.2, 4).text(
        ["a", "b"])


# ---------------------------------------------------------------------------------------------- opening view

def _viser_pose(position, look_at, up) -> tuple[np.ndarray, np.ndarray]:
    """viser's own ``(wxyz, position)`` for a look-at camera (its CameraHandle's conversion, run here)."""
    from viser._viser import CameraHandle

    handle = CameraHandle(None)
    st = handle._state
    st.position, st.look_at, st.up_direction = (np.asarray(v, dtype=np.float64).copy() for v in (position, look_at, up))
    handle._update_wxyz()
    return st.wxyz.copy(), st.position.copy()


def _rolled_ring(n: int, roll_deg: float, seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    w2c = ring_w2c(n)
    for M in w2c:  # each photo rolled about its own axis, and a little tilted: not a look-at camera
        R = Rotation.from_euler("zxy", [rng.uniform(-roll_deg, roll_deg), *rng.uniform(-5, 5, 2)],
                                degrees=True).as_matrix()
        M[:3, :3] = R @ M[:3, :3]
        M[:3, 3] = R @ M[:3, 3]
    return w2c


@pytest.mark.parametrize("n,roll", [(5, 0.0), (25, 20.0), (3, 170.0)])
def test_opening_camera_is_a_capture_camera_through_viser(n, roll):
    """The opening camera is a photo: position, viewing direction (and roll) of that capture camera after the
    viewer's conversion to viser's look-at camera, viser's own look-at → wxyz, and the way back."""
    from pipelines.render.support import capture_geometry
    from pipelines.viewer.overlay import read_support
    from pipelines.viewer.render_state import start_camera, start_view, w2c_from_camera

    w2c = _rolled_ring(n, roll, seed=n)
    fov = np.linspace(0.6, 0.9, n)
    start = start_camera(w2c, fov, look_distance=2.7)
    i = start.index
    assert i == start_view(w2c) and start.fov == pytest.approx(fov[i])
    centres = np.stack([-M[:3, :3].T @ M[:3, 3] for M in w2c])
    assert np.linalg.norm(centres[i] - centres.mean(0)) == pytest.approx(
        np.linalg.norm(centres - centres.mean(0), axis=1).min())
    wxyz, position = _viser_pose(start.position, start.look_at, start.up)
    back = w2c_from_camera(wxyz, position)
    np.testing.assert_allclose(-back[:3, :3].T @ back[:3, 3], centres[i], atol=1e-5)
    np.testing.assert_allclose(back[2, :3], w2c[i][2, :3], atol=1e-5)  # viewing direction
    np.testing.assert_allclose(back[:3, :3], w2c[i][:3, :3], atol=1e-5)  # and the photo's roll
    np.testing.assert_allclose(back, w2c[i], atol=1e-5)
    assert min(np.abs(wxyz - start.wxyz).max(), np.abs(wxyz + start.wxyz).max()) < 1e-6
    reading = read_support(back, capture_geometry(torch.from_numpy(w2c)))
    assert reading.supported and reading.nearest == i and "inside the photos' support" in reading.text()


@pytest.mark.parametrize("aspect", [1 / 8, 8.0, 16 / 9, 1.0, 0.5])
@pytest.mark.parametrize("window", ["tiny", "normal", "huge"])
def test_preview_has_the_browser_aspect_and_few_pixels(aspect, window):
    from pipelines.viewer.live import MIN_SIDE, preview_size

    short = {"tiny": 12, "normal": 700, "huge": 8000}[window]
    win_w, win_h = (short * aspect, short) if aspect >= 1 else (short, short / aspect)
    window_px = int(round(win_w)) * int(round(win_h))
    H, W = preview_size(aspect, 80, window_px)
    assert H >= MIN_SIDE and W >= MIN_SIDE
    if window == "tiny":  # no more pixels than a window of a few dozen has (but the minimum side)
        assert H * W <= max(window_px, MIN_SIDE * MIN_SIDE) * 1.3 or min(H, W) == MIN_SIDE
        return
    assert 0.9 * 4800 <= H * W <= 1.1 * 4800  # 80 px wide at 4:3, whatever the window's size and shape
    assert W / H == pytest.approx(aspect, rel=0.05)
    assert preview_size(aspect, 80) == (H, W)  # the window's size does not matter, only its shape


def test_preview_size_falls_back_and_is_used_by_the_live_renderer(source):
    from pipelines.viewer.live import preview_size

    assert preview_size(float("nan"), 80) == preview_size(1.0, 80) == preview_size(-2.0, 80) == (69, 69)
    live = LiveRenderer(source.model, source.scene, source.similarity, source.encode_size, source.capture_w2c,
                        source.names, source.depth, source.cache, preset_points=source.preset_points)
    size = preview_size(3.0, 16)
    out = live.render(source.capture_w2c[0].numpy(), float(source.capture_fov[0]), 3.0, 16, size=size)
    assert out.image.shape[:2] == size and out.width == 16


def _random_points(seed: int, views: int, per_side: int, depth_scale: float):
    from scipy.spatial.transform import Rotation

    from pointweave.cameras import Cameras
    from pointweave.model.points import PointSet, lift_points

    g = torch.Generator().manual_seed(seed)
    side = 4 * per_side
    K = torch.tensor([[side * 1.1, 0, side / 2], [0, side * 1.2, side / 2], [0, 0, 1]]).expand(1, views, 3, 3).clone()
    w2c = torch.eye(4).expand(1, views, 4, 4).clone()
    rots = Rotation.random(views, random_state=seed).as_matrix()
    w2c[0, :, :3, :3] = torch.from_numpy(rots).float()
    w2c[0, :, :3, 3] = torch.randn(views, 3, generator=g)
    cams = Cameras(K, w2c, side, side)
    depth = depth_scale * (0.5 + torch.rand(1, views, per_side, per_side, generator=g))
    pos, dirs, view = lift_points(depth, cams, 4)
    M = pos.shape[1]
    return PointSet(positions=pos, base=torch.zeros(1, M, 4), mats=torch.zeros(1, M, 4, 2), dirs=dirs,
                    colors=torch.rand(1, M, 3, generator=g), confidence=torch.rand(1, M, generator=g),
                    source_view=view, images=torch.rand(1, views, 3, side, side, generator=g), cameras=cams,
                    depths=torch.ones(1, views, side, side), near=torch.full((1, views), 0.1),
                    far=torch.full((1, views), 10.0))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), views=st.integers(1, 4), per_side=st.integers(1, 6),
       depth_scale=st.sampled_from([1e-3, 1.0, 50.0]), budget=st.sampled_from([None, 5, 1000]))
def test_splat_layer_arrays_are_finite_and_psd(seed, views, per_side, depth_scale, budget):
    from pipelines.viewer.source import splat_arrays
    from pointweave.splat_export import splats_from_points

    points = _random_points(seed, views, per_side, depth_scale)
    centers, cov, rgbs, opacities = splat_arrays(points, budget, stride=4)
    n = len(centers)
    assert n == min(points.num_points, budget or points.num_points) > 0
    assert centers.shape == (n, 3) and cov.shape == (n, 3, 3) and rgbs.shape == (n, 3) and opacities.shape == (n, 1)
    for a in (centers, cov, rgbs, opacities):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert ((rgbs >= 0) & (rgbs <= 1)).all() and ((opacities > 0) & (opacities < 1)).all()
    np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))  # symmetric
    c64 = cov.astype(np.float64)
    evals = np.linalg.eigvalsh(c64)
    assert (evals >= -1e-6 * np.abs(evals).max(-1, keepdims=True)).all()  # positive semi-definite
    # the exporter's Gaussians, in the viewer's (normalized) frame: the centres are the points themselves
    ref = splats_from_points(points)
    if budget is None or budget >= points.num_points:
        np.testing.assert_allclose(centers, points.positions[0].numpy(), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(c64, ref.covariances(), rtol=1e-4, atol=1e-12 * depth_scale**2)


# ---------------------------------------------------------------------------------------------- server

def test_server_is_local_by_default(monkeypatch):
    import viser

    from pipelines.cli import build_parser
    from pipelines.viewer.app import ViewerOptions, serve_notice

    args = build_parser().parse_args(["view", "some/scene"])
    assert args.host == "127.0.0.1" and ViewerOptions().host == "127.0.0.1"
    assert serve_notice("127.0.0.1", 8080) is None
    notice = serve_notice("0.0.0.0", 8080)
    assert notice is not None and "\n" not in notice and "0.0.0.0:8080" in notice
    seen = {}

    class FakeServer:
        def __init__(self, host="0.0.0.0", port=8080, **kw):
            seen["host"] = host
            raise RuntimeError("stop here")

    monkeypatch.setattr(viser, "ViserServer", FakeServer)
    from pipelines.viewer import app as app_module

    with pytest.raises(RuntimeError, match="stop here"):
        app_module.ViewerApp.__init__(_Bare(), _FakeSource(), ViewerOptions())
    assert seen["host"] == "127.0.0.1"


class _Bare:
    pass


class _FakeSource:
    class model:  # noqa: N801
        class cfg:  # noqa: N801
            knn_k = 20

    class cfg:  # noqa: N801
        point_budget = None
        device = "cpu"

    class info:  # noqa: N801
        options = None  # the model's default RenderOptions

    kind = "scene"
    names = ["a", "b"]
    scene = None
    similarity = None
    encode_size = (8, 8)
    capture_w2c = torch.from_numpy(ring_w2c(2))
    depth = 1.0
    cache = None
    preset_points = None
    fixed_points = (None, None)


def test_view_command_bad_input_is_one_line(tmp_path, capsys):
    from pipelines.cli import main

    assert main(["view", str(tmp_path / "missing"), "--untrained", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pointweave view: error:") and "missing" in err[0]


def _listening_address(port: int) -> set[str]:
    """Local addresses listening on ``port`` (from /proc/net/tcp*: no traffic)."""
    found = set()
    for name, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":
                if width == 8:
                    found.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
                else:
                    found.add(addr)
    return found


# ---------------------------------------------------------------------------------------------- browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _wait(predicate, timeout: float, what: str):
    try:
        return wait_for(predicate, timeout, what, poll=0.05)
    except TimeoutError as err:
        pytest.fail(str(err))


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install -y chromium; "
                    "scripts/ensure_sysdeps.sh installs it for `make test`)")
def test_viewer_in_headless_chromium(source, tmp_path):
    from pipelines.viewer.app import ViewerApp, ViewerOptions
    from pipelines.viewer.render_state import w2c_from_camera

    app = ViewerApp(source, ViewerOptions(port=free_port(), output_dir=tmp_path / "out", preview_width=32,
                                          full_width=48, settle_s=0.05, quiet=True))
    assert _listening_address(app.port) <= {"127.0.0.1"} and "127.0.0.1" in _listening_address(app.port)
    devtools_port = free_port()
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                             "--disable-component-update", "--disable-sync", "--no-first-run",
                             "--enable-unsafe-swiftshader", f"--user-data-dir={tmp_path / 'profile'}",
                             f"--remote-debugging-port={devtools_port}", "--window-size=900,700", app.url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tab = None
    try:
        tab = DevTools(devtools_port, timeout=20.0, reply_timeout=30.0)
        # the page loads, its canvas and controls are there, and the browser's camera gets a render
        _wait(lambda: tab.js("document.querySelectorAll('canvas').length") or 0, 20, "the canvas")
        _wait(lambda: tab.js("document.body.innerText.includes('Render fly-through')"), 20, "the controls")
        _wait(lambda: len(app.loops) > 0, 20, "a client")
        cid = next(iter(app.loops))
        _wait(lambda: "full" in app.last.get(cid, {}), 20, "a refined live render")
        client = app.server.get_clients()[cid]
        # it opens at a photo, inside the support, and says so on the first screenshot
        start = app.start
        back = w2c_from_camera(client.camera.wxyz, client.camera.position)
        want = poses = source.capture_w2c.numpy()
        np.testing.assert_allclose(client.camera.position, -want[start.index][:3, :3].T @ want[start.index][:3, 3],
                                   atol=1e-4)
        np.testing.assert_allclose(back[2, :3], want[start.index][2, :3], atol=1e-4)
        assert client.camera.fov == pytest.approx(source.capture_fov[start.index], abs=1e-4)
        first = app.last[cid]["latest"]
        assert first.support.supported and first.support.nearest == start.index
        _wait(lambda: tab.js("document.body.innerText.includes(\"inside the photos' support\")"), 10,
              "the support line")
        assert tab.screenshot().shape[0] > 0
        # the preview has the browser's aspect; the splat layer is there, and toggles
        pw, ph, _ = app.last[cid]["preview"]
        assert pw / ph == pytest.approx(client.camera.aspect, rel=0.1) and pw * ph <= 1.1 * 32 * 24
        # the layer is built but off until asked for (software WebGL washes the page out with it)
        assert app.splats is not None and not app.splats.visible and not app.panel.show_splats.value
        centers, cov, _, _ = app.splat_arrays
        assert len(centers) > 0 and np.isfinite(cov).all()
        app.panel.show_splats.value = True
        assert app.splats.visible
        app.panel.show_points.value = False  # the render alone on the canvas
        app.panel.show_frusta.value = False
        app.panel.show_splats.value = False
        assert not app.splats.visible
        digests, shots = [], []
        for i in (0, 2):
            count = app.last[cid]["count"]
            app.move_camera(client, poses[i])
            _wait(lambda c=count: app.last[cid]["count"] > c and "full" in app.last[cid], 20, "a render of the pose")
            _wait(lambda: app.loops[cid].idle(0.05), 20, "the refinement")
            digests.append(app.last[cid]["latest"].image.copy())
            time.sleep(0.3)
            shots.append(tab.screenshot().astype(np.float32))
        assert np.abs(digests[0].astype(np.float32) - digests[1]).mean() > 1.0  # two poses, two images
        assert np.abs(shots[0] - shots[1]).mean() > 0.5  # and the page shows the change
        # three keyframes from the page's own button, then save and render
        for i in (0, 1, 3):
            app.move_camera(client, poses[i])
            _wait(lambda i=i: np.allclose(client.camera.position, -poses[i][:3, :3].T @ poses[i][:3, 3], atol=1e-4),
                  10, "the camera to move")
            before = len(app.path.keyframes)
            assert tab.click("Add keyframe")
            _wait(lambda n=before: len(app.path.keyframes) > n, 10, "a keyframe")
        assert len(app.path.keyframes) == 3
        app.panel.seconds.value, app.panel.fps.value = 0.5, 8.0  # 4 frames
        assert tab.click("Save camera_path.json")
        saved = tmp_path / "out" / "camera_path.json"
        _wait(saved.is_file, 10, "camera_path.json")
        assert len(PathModel.load(saved, similarity=source.similarity).keyframes) == 3
        assert tab.click("Render fly-through")
        _wait(lambda: app.renders or [e for e in app.errors if "render" in e], 40, "the render")
        assert not app.errors, app.errors
        video = app.renders[0]["video"]
        assert video.is_file() and video.stat().st_size > 0 and app.renders[0]["summary"]["frames"] == 4
        _wait(lambda: tab.js("document.body.innerText.includes('done in')"), 10, "the render link in the page")
        # bad input: one line in the page and in the terminal, and the server carries on
        app.panel.size.value = "12 by 7"
        assert len(app.errors) == 1 and "WIDTHxHEIGHT" in app.errors[0] and "\n" not in app.errors[0]
        _wait(lambda: tab.js("document.body.innerText.includes('error: size must be')"), 10, "the error line")
        # a closed tab stops neither the server nor the renders
        tab.close()
        tab = None
        proc.terminate()
        proc.wait(10)
        _wait(lambda: not app.loops, 10, "the disconnect")
        assert app.renders[0]["video"].is_file() and app.server.get_port() == app.port
    finally:
        if tab is not None:
            tab.close()
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        app.close()
