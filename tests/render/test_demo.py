"""`make demo`'s outputs: a playable H.264 MP4 whose frames change, smoothly, plus its contact
sheet and a PLY that loads back. Checks ``out/`` after `make demo` (skipped before it has run);
``POINTWEAVE_RUN_DEMO=1`` runs the whole demo (real pycolmap SfM, minutes) into a temporary folder."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

from pipelines.render.video import read_video_info

REPO = Path(__file__).resolve().parents[2]


def looks_like_its_photos(out: Path, frames: np.ndarray) -> None:
    """Each frame, blurred, against its nearest photo, blurred (frames sit between the photos, so
    only the coarse picture can be compared): a garbled or mis-posed video fails this."""
    import cv2

    from pointweave.scene import Scene
    from pointweave.views import fit_image

    cameras = json.loads((out / "demo_cameras.json").read_text())["cameras"]
    scene = Scene.load(out / "demo_scene")
    h, w = frames.shape[1:3]
    scores = []
    for f in np.linspace(0, len(frames) - 1, 8).astype(int):
        nearest = cameras[f]["support"]["nearest_name"]
        i = scene.index_of(nearest)
        photo, _ = fit_image(scene.load_image(i), scene.views[i].K, h, w)
        blur = (max(3, w // 16) | 1, max(3, w // 16) | 1)
        a, b = cv2.GaussianBlur(frames[f], blur, 0), cv2.GaussianBlur(photo.astype(np.float32), blur, 0)
        scores.append(10 * np.log10(1.0 / max(float(((a - b) ** 2).mean()), 1e-10)))
    assert np.median(scores) > 18.0, f"the demo frames do not look like their nearest photos: {np.round(scores, 1)}"


def check_demo(out: Path, frames_expected: int | None = None) -> None:
    video = out / "demo.mp4"
    info = read_video_info(video)
    assert info["codec"] == "h264" and info["frames"] >= 2
    if frames_expected is not None:
        assert info["frames"] == frames_expected
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    w, h = meta["size"]
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]).astype(np.float32) / 255
    assert len(frames) == info["frames"]
    assert frames.std(axis=(1, 2, 3)).min() > 1e-3, "a constant frame"
    steps = np.abs(np.diff(frames, axis=0)).mean(axis=(1, 2, 3))
    assert steps.max() > 1e-4, "the frames do not change"
    assert steps.max() < 0.1, f"a jump between consecutive frames (mean |diff| {steps.max():.3f})"
    assert (out / "demo_contact.png").is_file() and (out / "demo_support.png").is_file()
    looks_like_its_photos(out, frames)
    from pointweave.ply import load_ply

    points, meta_ply = load_ply(out / "demo_points.ply")
    assert points.num_points > 0 and meta_ply.frame == "world"


@pytest.mark.slow
def test_demo_outputs_in_out():
    out = REPO / "out"
    if not (out / "demo.mp4").is_file():
        pytest.skip("out/demo.mp4 not found: run `make demo` first")
    check_demo(out)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("POINTWEAVE_RUN_DEMO") != "1",
                    reason="the full demo takes minutes (real SfM); set POINTWEAVE_RUN_DEMO=1 to run it")
def test_make_demo_end_to_end(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path / "out"), PHOTOS=str(tmp_path / "photos"), FRAMES="24")
    subprocess.run(["bash", str(REPO / "scripts" / "make_demo.sh")], cwd=REPO, env=env, check=True, timeout=900)
    check_demo(tmp_path / "out", frames_expected=24)
