"""`make demo`'s outputs: a playable H.264 MP4 whose frames change, smoothly, plus its contact
sheet and a PLY that loads back. Checks ``out/`` after `make demo` (skipped before it has run);
``POINTWEAVE_RUN_DEMO=1`` runs the whole demo (real pycolmap SfM, minutes) into a temporary folder."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

from pipelines.video import read_video_info

REPO = Path(__file__).resolve().parents[1]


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
    assert (out / "demo_contact.png").is_file()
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
