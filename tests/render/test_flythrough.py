"""Fly-through end to end on a small Scene written here: a playable H.264 video whose frames
change smoothly, its side files, render-from-PLY giving the same video, and clean failures."""

from __future__ import annotations

import json
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st

from pipelines.cli import main
from pipelines.render.camera_files import CameraPathError, load_cameras_json
from pipelines.render.config import FlythroughConfig, FlythroughError
from pipelines.render.flythrough import run_flythrough
from pipelines.render.frame_loop import choose_chunk
from pipelines.render.inputs import working_size
from pipelines.render.outputs import output_paths
from pipelines.render.path_cameras import trajectory_cameras
from pipelines.render.video import read_video_info
from pointweave.errors import OutputExistsError
from pointweave.normalize import Similarity
from pointweave.scene import Scene
from pointweave.views import fit_image, fit_intrinsics
from synth.scenes import ProceduralConfig, write_scene

FRAMES = 6
SIZE = "40x32"  # W x H: non-square, so a swapped axis would show


def decode(path) -> np.ndarray:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    return np.stack(frames)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    cfg = ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1)
    write_scene(7, root / "scene", cfg, num_views=5)
    return root / "scene"


@pytest.fixture(scope="module")
def flythrough(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    rc = main(["flythrough", str(scene_dir), "-o", str(out / "fly.mp4"), "--frames", str(FRAMES), "--size", SIZE,
               "--untrained", "--context", "2", "--ply", str(out / "points.ply"), "--quiet", "--fps", "12",
               "--fixed-context"])  # one set, so that `render --points` can reproduce it
    assert rc == 0
    return out


def test_video_is_playable_h264_with_the_asked_frames(flythrough):
    info = read_video_info(flythrough / "fly.mp4")
    assert info == {"frames": FRAMES, "codec": "h264", "width": 40, "height": 32, "fps": 12.0}
    data = (flythrough / "fly.mp4").read_bytes()
    assert 0 <= data.find(b"moov") < data.find(b"mdat")  # faststart: plays while downloading


def test_frames_change_and_change_smoothly(flythrough):
    frames = decode(flythrough / "fly.mp4").astype(np.float32) / 255
    assert frames.shape == (FRAMES, 32, 40, 3)
    assert frames.std(axis=(1, 2, 3)).min() > 1e-3  # no constant frame
    steps = np.abs(np.diff(frames, axis=0)).mean(axis=(1, 2, 3))
    assert steps.max() > 1e-4  # the camera moves
    assert steps.max() < 0.25  # and no frame jumps to an unrelated picture


def test_side_files(flythrough, scene_dir):
    paths = output_paths(flythrough / "fly.mp4")
    summary = json.loads(paths["timings"].read_text())
    for stage in ("ingest", "load_model", "encode", "trajectory", "render", "video"):
        assert summary["stages_s"][stage] >= 0
    assert summary["frames"] == FRAMES and summary["video_size"] == [32, 40]
    assert summary["scene_source"] == "scene" and len(summary["context_views"]) == 2
    assert summary["model"]["trained"] is False
    w2c, K, size, frame = load_cameras_json(paths["cameras"])
    assert frame == "world" and size == (32, 40) and w2c.shape == (FRAMES, 4, 4)
    # written in the input world: the Scene's own cameras and the path share a scale
    scene = Scene.load(scene_dir)
    centres = -np.einsum("nji,nj->ni", w2c[:, :3, :3].numpy(), w2c[:, :3, 3].numpy())
    spread = np.linalg.norm(scene.centers() - scene.centers().mean(0), axis=1).max()
    assert np.linalg.norm(centres - scene.centers().mean(0), axis=1).max() < 5 * spread + 1e-6
    assert paths["contact"].is_file()
    assert sorted(p.name for p in flythrough.iterdir() if p.name.startswith(".")) == []  # no temp leftovers


def test_render_from_ply_reproduces_the_flythrough(flythrough):
    out = flythrough / "again.mp4"
    rc = main(["render", "--points", str(flythrough / "points.ply"), "-o", str(out), "--untrained",
               "--trajectory", str(flythrough / "fly_cameras.json"), "--quiet", "--fps", "12"])
    assert rc == 0
    a = decode(flythrough / "fly.mp4").astype(np.int16)
    b = decode(out).astype(np.int16)
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= 1  # same rendered frames; the codec is deterministic to a level
    # without a camera file: the sidecar names the Scene, so the same auto trajectory comes back
    rc = main(["render", "--points", str(flythrough / "points.ply"), "-o", str(flythrough / "auto.mp4"),
               "--untrained", "--frames", str(FRAMES), "--size", SIZE, "--quiet", "--fps", "12"])
    assert rc == 0
    assert np.abs(decode(flythrough / "auto.mp4").astype(np.int16) - a).max() <= 1


def test_existing_output_refused(flythrough, scene_dir, capsys):
    before = (flythrough / "fly.mp4").read_bytes()
    rc = main(["flythrough", str(scene_dir), "-o", str(flythrough / "fly.mp4"), "--untrained", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--overwrite" in err and len(err.splitlines()) == 1
    assert (flythrough / "fly.mp4").read_bytes() == before


def test_interrupt_leaves_no_partial_video(scene_dir, tmp_path, monkeypatch):
    import pipelines.render.flythrough as fly

    real = fly.ContextRenderer.frames

    def interrupted(self, *args, **kwargs):
        for i, frame in enumerate(real(self, *args, **kwargs)):
            if i == 2:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(fly.ContextRenderer, "frames", interrupted)
    cfg = FlythroughConfig(frames=5, size=(32, 32), untrained=True, context=2, progress=False)
    with pytest.raises(KeyboardInterrupt):
        run_flythrough(scene_dir, tmp_path / "cut.mp4", cfg)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("trajectory, message", [
    ("zigzag", "unknown trajectory"), ("path.txt", "unknown trajectory"), ("nan.json", "finite number, got nan"),
    ("other.json", "unknown trajectory format")])
def test_bad_trajectories_fail_before_any_work(scene_dir, tmp_path, trajectory, message, monkeypatch):
    import pipelines.render.flythrough as fly

    (tmp_path / "nan.json").write_text(json.dumps({"render_height": 32, "render_width": 32, "camera_path": [
        {"camera_to_world": [float("nan")] + [0.0] * 15, "fov": 50}]}))
    (tmp_path / "other.json").write_text(json.dumps({"frames": []}))
    monkeypatch.setattr(fly, "encode_input", lambda *a, **k: pytest.fail("encoded before checking the trajectory"))
    spec = str(tmp_path / trajectory) if trajectory.endswith(".json") else trajectory
    cfg = FlythroughConfig(frames=4, trajectory=spec, untrained=True, progress=False)
    with pytest.raises((FlythroughError, CameraPathError), match=message):
        run_flythrough(scene_dir, tmp_path / "x.mp4", cfg)


def test_unwritable_output(scene_dir, tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    with pytest.raises(FlythroughError, match="cannot write"):
        run_flythrough(scene_dir, blocker / "out.mp4", FlythroughConfig(untrained=True, progress=False))


def test_output_must_be_mp4(scene_dir, tmp_path):
    with pytest.raises(FlythroughError, match=".mp4"):
        run_flythrough(scene_dir, tmp_path / "out.avi", FlythroughConfig(untrained=True, progress=False))


def test_pointweave_cameras_file_is_refitted_to_size(tmp_path):
    from pipelines.render.camera_files import save_cameras_json

    sim = Similarity(torch.eye(3, dtype=torch.float64), torch.tensor([1.0, 0, 0], dtype=torch.float64), 2.0)
    w2c = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    w2c[:, 2, 3] = torch.tensor([0.0, 0.1, 0.2])
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], dtype=torch.float64).repeat(3, 1, 1)
    save_cameras_json(tmp_path / "c.json", w2c, K, (48, 64), similarity=sim)
    got_w2c, got_K, size, kind = trajectory_cameras(str(tmp_path / "c.json"), w2c, K, 10, (24, 32), sim,
                                                    file_size=(24, 32))
    assert size == (24, 32) and kind == "file:c.json" and got_w2c.shape[0] == 3
    torch.testing.assert_close(got_w2c, w2c, atol=1e-12, rtol=0)
    torch.testing.assert_close(got_K[0, 0, 0], torch.tensor(25.0, dtype=torch.float64))
    same = trajectory_cameras(str(tmp_path / "c.json"), w2c, K, 10, (24, 32), sim)
    assert same[2] == (48, 64) and torch.equal(same[1], K)  # no size asked: the file's own


@given(h0=st.integers(8, 400), w0=st.integers(8, 400), h=st.integers(4, 128), w=st.integers(4, 128),
       fx=st.floats(10, 1000), cx=st.floats(0, 1), cy=st.floats(0, 1))
def test_fit_intrinsics_matches_fit_image(h0, w0, h, w, fx, cx, cy):
    assume(round(h0 * w / h) >= 1 and round(w0 * h / w) >= 1)  # fit_image needs a non-empty crop
    K = np.array([[fx, 0, cx * w0], [0, fx * 1.1, cy * h0], [0, 0, 1]])
    _, expect = fit_image(np.zeros((h0, w0, 3), np.float32), K, h, w)
    np.testing.assert_allclose(fit_intrinsics(K, h0, w0, h, w), expect, rtol=1e-12, atol=1e-9)


@given(h=st.integers(2, 4000), w=st.integers(2, 4000), long_side=st.sampled_from([64, 128, 256]))
def test_working_size_keeps_aspect_on_the_grid(h, w, long_side):
    H, W = working_size((h, w), long_side=long_side)
    assert H % 8 == 0 and W % 8 == 0 and H >= 8 and W >= 8
    assert max(H, W) <= long_side + 4
    if min(h, w) / max(h, w) > 0.2:
        assert abs(H / W - h / w) / (h / w) < 0.25


@given(H=st.integers(1, 2160), W=st.integers(1, 3840), K=st.integers(1, 64), budget=st.floats(1, 16384),
       preset=st.integers(256, 65536))
def test_render_chunk_fits_the_budget(H, W, K, budget, preset):
    from pipelines.render.config import BYTES_PER_PIXEL_CANDIDATE

    chunk = choose_chunk(H, W, K, budget, preset)
    assert 1 <= chunk <= max(256, preset)
    assert chunk == 256 or chunk * K * BYTES_PER_PIXEL_CANDIDATE <= budget * 2**20
    assert chunk == 256 or chunk <= H * W


def test_chunking_does_not_change_the_frame():
    from pointweave.cameras import Cameras
    from pointweave.model import PointWeave
    from pointweave.presets import get_preset
    from pointweave.views import Views

    torch.manual_seed(0)
    model = PointWeave(get_preset("cpu")).eval()
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]).expand(1, 2, 3, 3).clone()
    w2c = torch.eye(4).expand(1, 2, 4, 4).clone()
    w2c[0, 1, 0, 3] = -0.3
    ctx = Views(torch.rand(1, 2, 3, 24, 32), Cameras(K, w2c, 24, 32), torch.full((1, 2), 0.5),
                torch.full((1, 2), 5.0))
    with torch.inference_mode():
        points = model.encode(ctx)
        whole = model.render(points, ctx.cameras[:, :1], chunk=24 * 32).image
        pieces = model.render(points, ctx.cameras[:, :1], chunk=100).image
    assert float((whole - pieces).abs().max()) <= 1e-5


def test_overwrite_check_covers_side_files(scene_dir, tmp_path):
    (tmp_path / "v_contact.png").write_bytes(b"x")
    with pytest.raises(OutputExistsError, match="v_contact.png"):
        run_flythrough(scene_dir, tmp_path / "v.mp4", FlythroughConfig(untrained=True, progress=False))


@pytest.mark.parametrize("sig", ["SIGTERM"])  # Ctrl-C itself: test_interrupt_leaves_no_partial_video
def test_signal_mid_video_removes_partial_outputs(scene_dir, tmp_path, sig):
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "flythrough", str(scene_dir), "-o",
                             str(tmp_path / "sig.mp4"), "--frames", "500", "--size", "32x32", "--untrained",
                             "--context", "2", "--quiet"], cwd=repo, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while not list(tmp_path.glob(".sig.*.partial.mp4")):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "the video was never started"
            time.sleep(0.1)
        time.sleep(1.0)  # a few frames into the video
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert list(tmp_path.iterdir()) == []


def test_ingested_scene_is_reused_only_for_its_own_input(scene_dir, tmp_path, monkeypatch):
    import ingest
    from pipelines.render.inputs import resolve_scene

    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "a.jpg").write_bytes(b"")
    monkeypatch.setattr(ingest, "ingest_any", lambda *a, **k: pytest.fail("ingested again"))
    scene = Scene.load(scene_dir)
    cached = tmp_path / "cache"
    Scene(scene_dir, scene.views, {"importer": "photos", "source": str(photos)}).save(cached)
    for view in scene.views:  # images beside the copied scene.json
        (cached / view.image).parent.mkdir(parents=True, exist_ok=True)
        (cached / view.image).write_bytes((scene_dir / view.image).read_bytes())
        if view.depth:
            (cached / view.depth).parent.mkdir(parents=True, exist_ok=True)
            (cached / view.depth).write_bytes((scene_dir / view.depth).read_bytes())
    got, seconds, how = resolve_scene(photos, cached, reingest=False, progress=False)
    assert how == "reused" and seconds == 0.0 and len(got) == len(scene)
    other = tmp_path / "other_photos"
    other.mkdir()
    with pytest.raises(FlythroughError, match="another input"):
        resolve_scene(other, cached, reingest=False, progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "keep.txt").write_text("mine")
    with pytest.raises(FlythroughError, match="not a Scene"):
        resolve_scene(photos, junk, reingest=False, progress=False)
    assert (junk / "keep.txt").read_text() == "mine"


def test_export_ply_command(scene_dir, tmp_path):
    from pointweave.ply import load_ply

    rc = main(["export-ply", str(scene_dir), "-o", str(tmp_path / "p.ply"), "--untrained", "--context", "3",
               "--encode-size", "32x24", "--frame", "normalized", "--quiet", "--point-budget", "stride4",
               "--agreement", "off"])  # every lifted point, for the count below
    assert rc == 0
    points, info = load_ply(tmp_path / "p.ply")
    assert points.num_points == 3 * (24 // 4) * (32 // 4) and points.images.shape == (1, 3, 3, 24, 32)
    assert info.frame == "normalized" and len(info.source_images) == 3 and info.context_indices
    assert all(Path(p).is_file() for p in info.source_images)
    assert info.extra["model"]["trained"] is False and info.extra["encode_size"] == [24, 32]


def test_export_ply_point_budget_flag(scene_dir, tmp_path, capsys):
    from pointweave.model.budget import apply_budget, budget_setting
    from pointweave.ply import load_ply

    # the budget alone: no refinement moving points, no agreement filter dropping them
    common = [str(scene_dir), "--untrained", "--context", "3", "--encode-size", "32x24", "--quiet",
              "--refine", "off", "--agreement", "off"]
    full = 3 * (24 // 4) * (32 // 4)
    assert main(["export-ply", *common, "-o", str(tmp_path / "s8.ply"), "--point-budget", "stride8"]) == 0
    assert load_ply(tmp_path / "s8.ply")[0].num_points == full // 4
    assert main(["export-ply", *common, "-o", str(tmp_path / "default.ply")]) == 0  # the cpu preset's: adaptive
    assert main(["export-ply", *common, "-o", str(tmp_path / "all.ply"), "--point-budget", "stride4"]) == 0
    every = load_ply(tmp_path / "all.ply")[0]
    assert every.num_points == full
    adaptive = load_ply(tmp_path / "default.ply")[0]
    expected = apply_budget(every, budget_setting("adaptive"))
    assert full // 4 < adaptive.num_points < full
    assert adaptive.num_points == expected.num_points and torch.equal(adaptive.positions, expected.positions)
    with pytest.raises(SystemExit):
        main(["export-ply", *common, "-o", str(tmp_path / "x.ply"), "--point-budget", "stride16"])
    assert "stride16" in capsys.readouterr().err and not (tmp_path / "x.ply").exists()


def test_render_flags_reach_the_config():
    from pipelines.cli import build_parser
    from pipelines.cli.model_args import config_from_args

    args = build_parser().parse_args(["flythrough", "in", "-o", "o.mp4", "--k-min", "5", "--point-budget", "stride8"])
    cfg = config_from_args(args)
    assert cfg.k_min == 5 and cfg.point_budget == "stride8"
    assert config_from_args(build_parser().parse_args(["render", "--points", "p.ply", "-o", "o.mp4"])).k_min is None
