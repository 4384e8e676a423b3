"""Where rendered frames go: an H.264 MP4 (default) or a folder of PNG frames, both atomic.

``--output-format images`` writes ``frame_00000.png, frame_00001.png, ...`` (lossless RGB) into a
temporary folder beside the output that is renamed into place only when the last frame is
written: the folder appears complete or not at all (Ctrl-C, an exception or SIGTERM leave
nothing). :func:`stream_frames` drives either sink from a frame iterator, timing the render and
the writing separately and keeping the frames the contact sheet wants.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from torch import Tensor

from pipelines.render.video import VideoWriter, to_uint8_hwc
from pointweave.atomic import atomic_dir
from pointweave.images import save_image

__all__ = ["OUTPUT_FORMATS", "PngFolderWriter", "frame_name", "open_sink", "read_png_frames", "stream_frames"]

OUTPUT_FORMATS = ("mp4", "images")


def frame_name(index: int) -> str:
    return f"frame_{index:05d}.png"


class PngFolderWriter:
    """``with PngFolderWriter("out/frames") as sink: sink.write(frame)``: one PNG per frame."""

    def __init__(self, path: str | Path, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.frames_written = 0
        self._stack: contextlib.ExitStack | None = None
        self._tmp: Path | None = None
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> PngFolderWriter:
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_dir(self.path, overwrite=self.overwrite))
        return self

    def write(self, frame) -> None:
        image = to_uint8_hwc(frame)
        if self._size is None:
            self._size = image.shape[:2]
        elif image.shape[:2] != self._size:
            raise ValueError(f"frame {self.frames_written} is {image.shape[:2]}, the others {self._size}")
        save_image(self._tmp / frame_name(self.frames_written), image)
        self.frames_written += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        stack, self._stack = self._stack, None
        if exc_type is None and self.frames_written == 0:
            err = ValueError(f"{self.path}: no frames were written; refusing to leave an empty folder")
            stack.__exit__(type(err), err, None)
            raise err
        stack.__exit__(exc_type, exc, tb)
        return False


def open_sink(path: Path, fmt: str, fps: float, crf: int, overwrite: bool):
    """The writer for ``fmt`` (:data:`OUTPUT_FORMATS`)."""
    if fmt == "mp4":
        return VideoWriter(path, fps=fps, crf=crf, overwrite=overwrite)
    if fmt == "images":
        return PngFolderWriter(path, overwrite=overwrite)
    raise ValueError(f"output format must be one of {OUTPUT_FORMATS}, got {fmt!r}")


def read_png_frames(folder: str | Path) -> np.ndarray:
    """The frames of a PNG folder as uint8 ``(F, H, W, 3)``, in frame order."""
    from PIL import Image

    files = sorted(Path(folder).glob("frame_*.png"))
    return np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, file=sys.stderr, dynamic_ncols=True,
                smoothing=0.1)


def stream_frames(frames: Iterator[Tensor], total: int, sink, contact_count: int, progress: bool,
                  stage: dict[str, float]) -> tuple[list[np.ndarray], list[int]]:
    """Write ``total`` frames ``(3, H, W)`` from ``frames`` into the (unopened) ``sink``.

    ``stage`` gets ``render`` (time waiting for frames) and ``video`` (time in the writer).
    Returns the contact-sheet frames (uint8 ``(H, W, 3)``) and their indices.
    """
    wanted = sorted(set(np.unique(np.round(np.linspace(0, total - 1, max(1, min(contact_count, total))))
                                  .astype(int)).tolist()))
    kept: list[np.ndarray] = []
    bar = _progress(total, "render", progress)
    try:
        with sink as writer:
            it = iter(frames)
            for i in range(total):
                t0 = time.perf_counter()
                frame = next(it)
                t1 = time.perf_counter()
                image = to_uint8_hwc(frame)
                writer.write(image)
                t2 = time.perf_counter()
                stage["render"] = stage.get("render", 0.0) + t1 - t0
                stage["video"] = stage.get("video", 0.0) + t2 - t1
                if i in wanted:
                    kept.append(image)
                bar.update(1)
            t0 = time.perf_counter()
        stage["video"] = stage.get("video", 0.0) + time.perf_counter() - t0  # ffmpeg's flush, the rename
    finally:
        bar.close()
    return kept, wanted
