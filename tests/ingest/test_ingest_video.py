"""Video -> Scene: blur and duplicate filtering on clips written in code, then SfM on a real-photo clip."""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
import pytest
from conftest import shared_set
from hypothesis import given
from hypothesis import strategies as st

from ingest.errors import IngestError
from ingest.photos import SfMConfig
from ingest.video import FrameScore, VideoConfig, ingest_video, score_frames, select_frames
from pipelines.cli import main


def _write_clip(path: Path, frames: list[np.ndarray], fps: int = 10) -> None:
    """H.264 at high quality, as a phone records (BGR frames in)."""
    h, w = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264", output_params=["-crf", "12"],
                                         macro_block_size=16)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame[..., ::-1]))
    writer.close()


def _temple_clip(path: Path, count: int = 12) -> list[str]:
    """``count`` of the templeRing photos (every other one), each shown twice, every third followed
    by a blurred copy."""
    src = sorted(shared_set("middlebury_templeRing").glob("*.png"))[: 2 * count : 2]
    frames, kinds = [], []
    for k, p in enumerate(src):
        img = cv2.imread(str(p))
        frames += [img, img]
        kinds += [f"sharp{k}", f"dup{k}"]
        if k % 3 == 0:
            frames.append(cv2.GaussianBlur(img, (0, 0), 4))
            kinds.append(f"blur{k}")
    _write_clip(path, frames)
    return kinds


@pytest.mark.shared_data
def test_blurry_and_duplicate_frames_are_dropped(tmp_path):
    kinds = _temple_clip(tmp_path / "clip.mp4")
    scores = score_frames(tmp_path / "clip.mp4", VideoConfig(), progress=False)
    assert len(scores) == len(kinds)
    kept, counts = select_frames(scores, VideoConfig())
    assert [kinds[i] for i in kept] == [f"sharp{k}" for k in range(12)]
    assert counts == {"frames": len(kinds), "blurry": 4, "duplicates": 12, "over_limit": 0}
    kept5, counts5 = select_frames(scores, VideoConfig(max_frames=5))
    assert len(kept5) == 5 and counts5["over_limit"] == 7
    assert all(kinds[i].startswith("sharp") for i in kept5)


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=120), st.integers(2, 30))
def test_selection_keeps_order_limit_and_the_sharpest_of_each_run(sharpness, max_frames):
    rng = np.random.default_rng(len(sharpness))
    scores = [FrameScore(i, s, rng.random((4, 4)).astype(np.float32)) for i, s in enumerate(sharpness)]
    config = VideoConfig(max_frames=max_frames, blur_fraction=0.0, duplicate_threshold=0.0)
    kept, counts = select_frames(scores, config)
    assert kept == sorted(set(kept)) and len(kept) == min(len(scores), max_frames)
    assert counts["blurry"] == counts["duplicates"] == 0
    if len(scores) > max_frames:  # each kept frame is the sharpest of its run
        for run, index in zip(np.array_split(np.arange(len(scores)), max_frames), kept, strict=True):
            assert sharpness[index] == max(sharpness[i] for i in run)


def test_a_still_clip_says_how_many_frames_were_usable(tmp_path):
    frame = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)  # 64x48: H.264-friendly
    _write_clip(tmp_path / "still.mp4", [frame] * 8)
    with pytest.raises(IngestError, match=r"only 1 usable frame\(s\) of 8 .* duplicates"):
        ingest_video(tmp_path / "still.mp4", tmp_path / "scene", sfm=SfMConfig(progress=False))
    assert not (tmp_path / "scene").exists()


def test_a_file_that_is_not_a_video_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "clip.mp4").write_bytes(b"definitely not a video")
    rc = main(["ingest", str(tmp_path / "clip.mp4"), "-o", str(tmp_path / "scene"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "clip.mp4" in err and ("cannot open the video" in err or "no frames" in err)
    assert not (tmp_path / "scene").exists()


@pytest.mark.slow
@pytest.mark.shared_data
def test_video_of_real_photos_becomes_a_posed_scene(tmp_path):
    _temple_clip(tmp_path / "clip.mp4", count=24)  # the full ring, 15° per frame
    scene, report = ingest_video(tmp_path / "clip.mp4", tmp_path / "scene",
                                 sfm=SfMConfig(progress=False, working_size=320))
    assert report.details["matching"] == "sequential"
    frames = report.details["frames"]
    assert frames["frames"] == 56 and frames["duplicates"] == 24 and 8 <= frames["blurry"] <= 10
    # Sequential matching has no loop closure, so a ring may split; most frames must still register.
    assert report.images_registered >= 18 and len(scene) == report.images_registered
    assert all(v.near is not None and v.far > v.near for v in scene.views)
    assert all(v.name.startswith("frame_") for v in scene.views)
    assert report.format == "video" and (tmp_path / "scene" / "ingest_report.json").is_file()
