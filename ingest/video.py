"""A video clip -> a Scene: pick sharp, distinct frames, then SfM with sequential matching.

Frames are decoded twice (OpenCV/FFmpeg) rather than held in memory: the first pass scores
every frame (variance of the Laplacian for sharpness, a 64 px thumbnail for duplicates), the
second writes only the chosen ones. A minute of 1080p would not fit in RAM otherwise.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pointweave.atomic import check_output
from pointweave.images import save_image

from .errors import IngestError
from .photos import SfMConfig, reconstruct
from .report import IngestReport

__all__ = ["VideoConfig", "FrameScore", "score_frames", "select_frames", "extract_frames", "ingest_video",
           "laplacian_sharpness"]

SCORE_SIZE = 480  # sharpness is measured at a fixed size so the threshold does not depend on resolution


@dataclass
class VideoConfig:
    """``max_frames`` kept at most; ``blur_fraction``: frames sharper than this fraction of the
    clip's median sharpness survive; ``duplicate_threshold``: mean absolute difference (of [0, 1]
    64 px gray thumbnails) below which a frame repeats the last kept one; ``stride``: score every
    k-th frame only."""

    max_frames: int = 60
    blur_fraction: float = 0.5
    duplicate_threshold: float = 0.02
    stride: int = 1

    def __post_init__(self) -> None:
        if self.max_frames < 2:
            raise IngestError(f"--max-frames must be at least 2, got {self.max_frames}")
        if self.stride < 1:
            raise IngestError(f"--frame-stride must be at least 1, got {self.stride}")


@dataclass
class FrameScore:
    index: int
    sharpness: float
    thumbnail: np.ndarray  # (h, w) float32 gray in [0, 1]


def laplacian_sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a ``(H, W)`` gray image in [0, 1], measured at ``SCORE_SIZE``."""
    h, w = gray.shape[:2]
    s = SCORE_SIZE / max(h, w)
    if s < 1:
        gray = cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F).var())


def _thumbnail(gray: np.ndarray) -> np.ndarray:
    h, w = gray.shape
    s = 64 / max(h, w)
    return cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _open(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise IngestError(f"{path}: cannot open the video (unsupported codec or not a video); "
                          "re-encode it as H.264 MP4 or extract the frames into a folder")
    return capture


def score_frames(path: Path, config: VideoConfig, progress: bool = True) -> list[FrameScore]:
    """First pass: sharpness and thumbnail of every ``stride``-th frame."""
    capture = _open(path)
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    scores = []
    bar = tqdm(total=total, desc="score frames", unit="frame", disable=not progress)
    index = 0
    try:
        while True:
            ok = capture.grab()
            if not ok:
                break
            if index % config.stride == 0:
                ok, bgr = capture.retrieve()
                if ok:
                    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
                    scores.append(FrameScore(index, laplacian_sharpness(gray), _thumbnail(gray)))
            index += 1
            bar.update(1)
    finally:
        bar.close()
        capture.release()
    return scores


def select_frames(scores: list[FrameScore], config: VideoConfig) -> tuple[list[int], dict[str, int]]:
    """Drop blurry frames, then near-duplicates of the last kept frame, then keep at most
    ``max_frames``: the sharpest frame of each of ``max_frames`` equal runs, so coverage stays even.

    Returns the kept frame indices (increasing) and counts of what was dropped.
    """
    if not scores:
        return [], {"frames": 0, "blurry": 0, "duplicates": 0, "over_limit": 0}
    median = float(np.median([s.sharpness for s in scores]))
    sharp = [s for s in scores if s.sharpness >= config.blur_fraction * median]
    distinct: list[FrameScore] = []
    for s in sharp:
        if distinct and float(np.abs(s.thumbnail - distinct[-1].thumbnail).mean()) < config.duplicate_threshold:
            continue
        distinct.append(s)
    kept = distinct
    if len(distinct) > config.max_frames:
        bins = np.array_split(np.arange(len(distinct)), config.max_frames)
        kept = [max((distinct[i] for i in b), key=lambda s: s.sharpness) for b in bins if len(b)]
    counts = {"frames": len(scores), "blurry": len(scores) - len(sharp), "duplicates": len(sharp) - len(distinct),
              "over_limit": len(distinct) - len(kept)}
    return [s.index for s in kept], counts


def extract_frames(path: Path, indices: list[int], folder: Path, progress: bool = True) -> list[Path]:
    """Second pass: write the chosen frames as ``frame_<index>.png`` into ``folder``."""
    wanted = set(indices)
    last = max(indices)
    capture = _open(path)
    written = []
    folder.mkdir(parents=True, exist_ok=True)
    try:
        for index in tqdm(range(last + 1), desc="extract frames", unit="frame", disable=not progress):
            if not capture.grab():
                break
            if index in wanted:
                ok, bgr = capture.retrieve()
                if ok:
                    target = folder / f"frame_{index:06d}.png"
                    save_image(target, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                    written.append(target)
    finally:
        capture.release()
    return written


def ingest_video(path: str | os.PathLike, out: str | os.PathLike, config: VideoConfig | None = None,
                 sfm: SfMConfig | None = None, overwrite: bool = False) -> tuple:
    """``pointweave ingest clip.mp4 -o SCENE_DIR``; returns ``(Scene, IngestReport)``."""
    path = Path(path)
    config = config or VideoConfig()
    sfm = sfm or SfMConfig()
    if sfm.matching == "auto":
        sfm = replace(sfm, matching="sequential")
    check_output(out, overwrite)
    if not path.is_file():
        raise IngestError(f"{path}: video file not found")
    report = IngestReport(source=str(path), format="video")
    with report.stage("frames"):
        scores = score_frames(path, config, sfm.progress)
        if not scores:
            raise IngestError(f"{path}: no frames could be decoded; the file is empty or truncated")
        indices, counts = select_frames(scores, config)
    report.details["frames"] = counts
    if len(indices) < 2:
        raise IngestError(f"{path}: only {len(indices)} usable frame(s) of {counts['frames']} "
                          f"({counts['blurry']} blurry, {counts['duplicates']} duplicates); record a clip that "
                          "moves around the subject, or lower --blur-fraction")
    with tempfile.TemporaryDirectory(prefix="pointweave-frames-") as tmp:
        with report.stage("frames"):
            frames = extract_frames(path, indices, Path(tmp), sfm.progress)
        return reconstruct(frames, out, sfm, overwrite=overwrite, report=report, source=path, ordered=True)
