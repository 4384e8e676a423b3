"""A video clip -> a Scene: pick sharp, distinct frames, then SfM with sequential matching.

Frames are decoded twice (OpenCV/FFmpeg) rather than held in memory: the first pass scores
every frame (variance of the Laplacian for sharpness, a 64 px thumbnail for duplicates, a 128 px
gray view for motion), the second writes only the chosen ones. A minute of 1080p would not fit in
RAM otherwise.

Frames are kept by coverage (``frame_selection="coverage"``): corners of the last run's first frame
are tracked (pyramidal Lucas-Kanade, forward-backward checked) through the frames that follow; a new
run starts when their median displacement reaches ``coverage_step`` of the view's long side, when
too many tracks are lost, or when they no longer follow one affine motion (parallax), and the
sharpest frame of each run is kept. A slow pan yields few frames, a
fast sweep many, a pause none. ``frame_selection="even"`` keeps the sharpest of ``max_frames`` equal
runs instead.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from tqdm import tqdm

from pointweave.atomic import check_output
from pointweave.images import save_image

from .errors import IngestError
from .photos import SfMConfig, reconstruct
from .report import IngestReport

__all__ = ["VideoConfig", "FrameScore", "score_frames", "select_frames", "extract_frames", "ingest_video",
           "laplacian_sharpness", "motion_runs", "FrameSelection"]

SCORE_SIZE = 480  # sharpness is measured at a fixed size so the threshold does not depend on resolution
VIEW_SIZE = 128  # long side of the gray views motion is tracked on
#: How frames are kept (:func:`select_frames`).
FrameSelection = Literal["coverage", "even"]


@dataclass
class VideoConfig:
    """``max_frames`` kept at most; ``blur_fraction``: frames sharper than this fraction of the
    clip's median sharpness survive; ``duplicate_threshold``: mean absolute difference (of [0, 1]
    64 px gray thumbnails) below which a frame repeats the last kept one; ``stride``: score every
    k-th frame only."""

    max_frames: int = 150
    blur_fraction: float = 0.5
    duplicate_threshold: float = 0.02
    stride: int = 1
    frame_selection: FrameSelection = "coverage"
    """``coverage``: a frame each time the view has moved ``coverage_step`` since the last run began (the
    sharpest of each run), at most ``max_frames`` (then the sharpest of equal groups of runs); ``even``:
    the sharpest of ``max_frames`` equal runs of the distinct frames."""
    coverage_step: float = 0.1
    """Coverage: a new run starts when the tracked corners have moved this fraction of the view's long side
    (median displacement)."""
    coverage_max_lost: float = 0.5
    """Coverage: a new run also starts when this fraction of the run's tracked corners is lost (occluded,
    out of view, or the view changed too much to follow)."""
    coverage_parallax: float = 0.015
    """Coverage: a new run also starts when the tracks' median distance from the best 2D affine motion
    reaches this fraction of their spread (RMS distance from their centroid): parallax, the camera moving
    round the scene (an orbit of an object barely shifts it in the image)."""

    def __post_init__(self) -> None:
        if self.max_frames < 2:
            raise IngestError(f"--max-frames must be at least 2, got {self.max_frames}")
        if self.frame_selection not in ("coverage", "even"):
            raise IngestError(f"--frame-selection must be coverage or even, got {self.frame_selection!r}")
        if not 0 < self.coverage_step <= 1:
            raise IngestError(f"coverage_step must be in (0, 1], got {self.coverage_step}")
        if not 0 < self.coverage_max_lost <= 1:
            raise IngestError(f"coverage_max_lost must be in (0, 1], got {self.coverage_max_lost}")
        if not self.coverage_parallax > 0:
            raise IngestError(f"coverage_parallax must be positive, got {self.coverage_parallax}")
        if self.stride < 1:
            raise IngestError(f"--frame-stride must be at least 1, got {self.stride}")


@dataclass
class FrameScore:
    index: int
    sharpness: float
    thumbnail: np.ndarray  # (h, w) float32 gray in [0, 1]
    view: np.ndarray | None = None  # (h, w) uint8 gray at VIEW_SIZE for motion; None: the thumbnail is used


def laplacian_sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a ``(H, W)`` gray image in [0, 1], measured at ``SCORE_SIZE``."""
    h, w = gray.shape[:2]
    s = SCORE_SIZE / max(h, w)
    if s < 1:
        gray = cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F).var())


def _thumbnail(gray: np.ndarray, size: int = 64) -> np.ndarray:
    h, w = gray.shape
    s = size / max(h, w)
    return cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _view(gray: np.ndarray) -> np.ndarray:
    return np.clip(_thumbnail(gray, VIEW_SIZE) * 255.0 + 0.5, 0, 255).astype(np.uint8)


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
                    scores.append(FrameScore(index, laplacian_sharpness(gray), _thumbnail(gray), _view(gray)))
            index += 1
            bar.update(1)
    finally:
        bar.close()
        capture.release()
    return scores


_LK = {"winSize": (15, 15), "maxLevel": 3,
       "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)}
MIN_CORNERS = 8  # fewer trackable corners: the view is compared by its pixels instead
MIN_TRACK_SIZE = 32  # views smaller than this (long side, px) are compared by their pixels
TEXTURELESS_CHANGE = 0.05  # mean absolute gray difference in [0, 1] that counts as a moved textureless view
FB_TOLERANCE = 1.0  # forward-backward tracking error (view pixels) above which a track is lost


def _gray_view(score: FrameScore) -> np.ndarray:
    if score.view is not None:
        return score.view
    return np.clip(score.thumbnail * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _corners(view: np.ndarray) -> np.ndarray:
    """Up to 200 corners ``(n, 1, 2)`` float32, spread at least 1/32 of the long side apart."""
    if max(view.shape) < MIN_TRACK_SIZE:
        return np.zeros((0, 1, 2), np.float32)
    found = cv2.goodFeaturesToTrack(view, maxCorners=200, qualityLevel=0.01,
                                    minDistance=max(3, max(view.shape) // 32), blockSize=5)
    return np.zeros((0, 1, 2), np.float32) if found is None else found.astype(np.float32)


def _track(prev: np.ndarray, cur: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``points`` ``(n, 1, 2)`` tracked from ``prev`` to ``cur``; ``(new points, kept mask (n,))``."""
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, points, None, **_LK)
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(cur, prev, nxt, None, **_LK)
    h, w = cur.shape
    inside = ((nxt[:, 0, 0] >= 0) & (nxt[:, 0, 0] <= w - 1) & (nxt[:, 0, 1] >= 0) & (nxt[:, 0, 1] <= h - 1))
    consistent = np.linalg.norm((back - points)[:, 0], axis=1) < FB_TOLERANCE
    return nxt, (status.ravel() == 1) & (status_back.ravel() == 1) & inside & consistent


def _parallax(start: np.ndarray, points: np.ndarray) -> float:
    """Median distance of ``points`` ``(n, 1, 2)`` from the best affine map of ``start`` onto them (LMedS),
    over the RMS distance of ``start`` from its centroid; 0 with fewer than 6 tracks."""
    if len(points) < 6:
        return 0.0
    p0, p1 = start[:, 0].astype(np.float32), points[:, 0].astype(np.float32)
    affine, _ = cv2.estimateAffine2D(p0, p1, method=cv2.LMEDS)
    spread = float(np.sqrt(((p0 - p0.mean(axis=0)) ** 2).sum(axis=1).mean()))
    if affine is None or spread <= 0:
        return 0.0
    residual = np.linalg.norm(p0 @ affine[:, :2].T + affine[:, 2] - p1, axis=1)
    return float(np.median(residual)) / spread


def motion_runs(frames: list[FrameScore], step: float = 0.1, max_lost: float = 0.5,
                parallax: float = 0.015) -> list[int]:
    """Run number of each frame (non-decreasing, from 0): a new run starts at the frame where the corners
    found in the run's first frame, tracked frame to frame, have moved a median ``step`` of the view's long
    side, where a ``max_lost`` fraction of them can no longer be tracked, or where they depart from one
    affine motion by ``parallax`` of their spread (:func:`_parallax`). Views with too few corners count as
    moved when their mean gray difference from the run's first frame reaches ``TEXTURELESS_CHANGE``."""
    runs: list[int] = []
    run = 0
    anchor = prev = start = points = None
    tracked = 0
    for frame in frames:
        view = _gray_view(frame)
        if anchor is None:
            moved = False
        elif view.shape != anchor.shape:
            moved = True
        elif tracked < MIN_CORNERS:
            moved = float(np.abs(view.astype(np.float32) - anchor).mean()) / 255.0 >= TEXTURELESS_CHANGE
        else:
            if len(points):
                nxt, ok = _track(prev, view, points)
                start, points = start[ok], nxt[ok]
            lost = 1.0 - len(points) / tracked
            shift = (float(np.median(np.linalg.norm((points - start)[:, 0], axis=1))) / max(view.shape)
                     if len(points) else np.inf)
            moved = shift >= step or lost >= max_lost or _parallax(start, points) >= parallax
        if anchor is None or moved:
            if anchor is not None:
                run += 1
            anchor = view
            start = _corners(view)
            points, tracked = start.copy(), len(start)
        prev = view
        runs.append(run)
    return runs


def _sharpest_of_bins(frames: list[FrameScore], bins: int) -> list[FrameScore]:
    return [max((frames[i] for i in b), key=lambda s: s.sharpness)
            for b in np.array_split(np.arange(len(frames)), bins) if len(b)]


def select_frames(scores: list[FrameScore], config: VideoConfig) -> tuple[list[int], dict[str, int]]:
    """Drop blurry frames, then near-duplicates of the last kept frame, then keep

    - ``coverage``: the sharpest frame of each :func:`motion_runs` run (frames of a run that are not kept
      count as duplicates: they repeat its view), at most ``max_frames`` (the sharpest of equal groups of runs);
    - ``even``: at most ``max_frames``, the sharpest frame of each of ``max_frames`` equal runs.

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
    if config.frame_selection == "coverage" and distinct:
        runs = motion_runs(distinct, config.coverage_step, config.coverage_max_lost, config.coverage_parallax)
        by_run: dict[int, FrameScore] = {}
        for s, run in zip(distinct, runs, strict=True):
            if run not in by_run or s.sharpness > by_run[run].sharpness:
                by_run[run] = s
        distinct = [by_run[r] for r in sorted(by_run)]
    kept = distinct
    if len(distinct) > config.max_frames:
        kept = _sharpest_of_bins(distinct, config.max_frames)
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
    report.details["frame_selection"] = config.frame_selection
    if config.frame_selection == "coverage":  # what the clip's motion asked for, before the max_frames cap
        report.details["frames_for_motion"] = len(indices) + counts["over_limit"]
    if len(indices) < 2:
        raise IngestError(f"{path}: only {len(indices)} usable frame(s) of {counts['frames']} "
                          f"({counts['blurry']} blurry, {counts['duplicates']} duplicates); record a clip that "
                          "moves around the subject, or lower --blur-fraction")
    with tempfile.TemporaryDirectory(prefix="pointweave-frames-") as tmp:
        with report.stage("frames"):
            frames = extract_frames(path, indices, Path(tmp), sfm.progress)
        return reconstruct(frames, out, sfm, overwrite=overwrite, report=report, source=path, ordered=True)
