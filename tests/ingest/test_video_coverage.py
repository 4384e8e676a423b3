"""Video frames kept by coverage (ingest.video): many where the camera moves, few where it is still,
``max_frames`` a cap, the old even selection still reachable."""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import ingest.video as video
from ingest.video import FrameScore, VideoConfig, motion_runs, score_frames, select_frames

H, W = 144, 192  # frame size (multiples of 16 for H.264)


def _texture(seed: int, h: int, w: int) -> np.ndarray:
    """Gray texture with detail at several scales, (h, w) uint8."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for scale in (3, 8, 20, 50):
        small = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def _pan_clip_frames(seed: int = 0) -> tuple[list[np.ndarray], list[str]]:
    """A camera panning right over a textured wall slowly (80 frames, 3 px each), holding still (40 frames,
    sensor noise only), panning again fast (20 frames, 12 px each): BGR frames and the segment of each."""
    wall = _texture(seed, H, W + 520)
    rng = np.random.default_rng(seed)
    frames, segment, x = [], [], 0
    for name, count, speed in (("pan1", 80, 3), ("still", 40, 0), ("pan2", 20, 12)):
        for _ in range(count):
            x += speed
            crop = wall[:, x:x + W].astype(np.float32) + rng.normal(0, 1.5, (H, W))
            gray = crop.clip(0, 255).astype(np.uint8)
            frames.append(np.repeat(gray[..., None], 3, axis=2))
            segment.append(name)
    return frames, segment


def _write_clip(path: Path, frames: list[np.ndarray], fps: int = 30) -> None:
    writer = imageio_ffmpeg.write_frames(str(path), (W, H), fps=fps, codec="libx264", output_params=["-crf", "12"],
                                         macro_block_size=16)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame[..., ::-1]))
    writer.close()


def test_coverage_keeps_frames_where_the_camera_moves_and_few_where_it_is_still(tmp_path):
    frames, segment = _pan_clip_frames()
    _write_clip(tmp_path / "pan.mp4", frames)
    scores = score_frames(tmp_path / "pan.mp4", VideoConfig(), progress=False)
    assert len(scores) == len(frames)
    kept, counts = select_frames(scores, VideoConfig())
    per = {name: sum(segment[i] == name for i in kept) for name in ("pan1", "still", "pan2")}
    # 240 px of pan per moving segment at a 10 % step of the 192 px long side: about 12 frames each
    assert 8 <= per["pan1"] <= 16 and 8 <= per["pan2"] <= 16, per
    assert per["still"] <= 1, per
    assert kept == sorted(set(kept)) and counts["over_limit"] == 0
    assert counts["frames"] == len(frames)
    # the cap holds, and the capped frames still come from the moving parts
    capped, capped_counts = select_frames(scores, VideoConfig(max_frames=6))
    assert len(capped) == 6 and capped_counts["over_limit"] == len(kept) - 6
    assert sum(segment[i] == "still" for i in capped) <= 1
    # the old selection, the sharpest of max_frames equal runs of the distinct frames, spends its frames
    # by time: most on the slow pan
    even, _ = select_frames(scores, VideoConfig(frame_selection="even", max_frames=24))
    per_even = {name: sum(segment[i] == name for i in even) for name in ("pan1", "still", "pan2")}
    assert len(even) == 24 and per_even["pan1"] >= 2 * per_even["pan2"], per_even


def test_the_report_says_how_many_frames_the_motion_asked_for(tmp_path, monkeypatch):
    frames, _ = _pan_clip_frames()
    _write_clip(tmp_path / "pan.mp4", frames)
    seen = {}

    def fake_reconstruct(paths, out, sfm, overwrite, report, source, ordered):
        seen["frames"] = len(paths)
        return None, report

    monkeypatch.setattr(video, "reconstruct", fake_reconstruct)
    from ingest.photos import SfMConfig

    _, report = video.ingest_video(tmp_path / "pan.mp4", tmp_path / "scene", VideoConfig(max_frames=5),
                                   SfMConfig(progress=False))
    assert report.details["frame_selection"] == "coverage"
    assert report.details["frames_for_motion"] > 5 == seen["frames"]
    assert report.details["frames"]["over_limit"] == report.details["frames_for_motion"] - 5


def _views(shifts: list[int], seed: int = 0) -> list[FrameScore]:
    wall = _texture(seed, 72, 96 + sum(shifts) + 1)
    x, out = 0, []
    for i, s in enumerate(shifts):
        x += s
        view = np.ascontiguousarray(wall[:, x:x + 96])
        out.append(FrameScore(i, 1.0, cv2.resize(view, (64, 48)).astype(np.float32) / 255, view))
    return out


@settings(max_examples=25)
@given(st.lists(st.integers(0, 4), min_size=2, max_size=60), st.sampled_from([0.05, 0.1, 0.2]),
       st.integers(0, 2**16))
def test_runs_follow_the_distance_panned(shifts, step, seed):
    """A pan of a known number of pixels: a run ends once it has travelled ``step`` of the long side, so
    each run spans ``step`` to ``step`` plus one frame's shift (a pixel of tracking slack either way); runs
    are numbered from 0 without gaps."""
    shifts = [0] + shifts[1:]
    runs = motion_runs(_views(shifts, seed), step=step, max_lost=0.9)
    assert runs[0] == 0 and all(b - a in (0, 1) for a, b in zip(runs, runs[1:], strict=False))
    travelled, step_px = sum(shifts), step * 96
    assert travelled / (step_px + max(shifts) + 1) - 1 <= runs[-1] <= travelled / (step_px - 1), (runs, shifts)


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=80), st.integers(2, 40),
       st.sampled_from(["coverage", "even"]))
def test_selection_keeps_order_and_the_cap(sharpness, max_frames, mode):
    rng = np.random.default_rng(len(sharpness))
    scores = [FrameScore(i, s, rng.random((4, 4)).astype(np.float32)) for i, s in enumerate(sharpness)]
    kept, counts = select_frames(scores, VideoConfig(max_frames=max_frames, frame_selection=mode))
    assert kept == sorted(set(kept)) and 1 <= len(kept) <= max_frames
    assert counts["frames"] == len(scores)
    assert len(kept) + counts["blurry"] + counts["duplicates"] + counts["over_limit"] == len(scores)
