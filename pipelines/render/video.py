"""Streaming H.264 MP4 output over imageio-ffmpeg, plus contact sheets.

:class:`VideoWriter` pipes each frame straight into ffmpeg (``imageio_ffmpeg.write_frames``),
so memory stays constant for any length. It writes under a temporary name
(:func:`pointweave.atomic.atomic_file`) and renames at the end: Ctrl-C or an exception
mid-video leaves neither a partial file under the final name nor the temporary one.
Output is yuv420p with ``+faststart`` (the index at the front, so players and browsers
start at once); yuv420p needs even sizes, so odd frames are padded (edge pixels
repeated) or cropped by one pixel.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import imageio_ffmpeg
import numpy as np
from torch import Tensor

from pointweave.atomic import atomic_file
from pointweave.images import save_image

__all__ = ["VideoWriter", "read_video_info", "contact_sheet", "nearest_photo_sheet", "save_contact_sheet",
           "to_uint8_hwc"]


class _Abort(BaseException):
    """Thrown into imageio-ffmpeg's generator so it kills ffmpeg instead of finishing the file."""


def to_uint8_hwc(frame) -> np.ndarray:
    """A frame ``(H, W, 3)`` or ``(3, H, W)``, float in [0, 1] or uint8, numpy or torch -> uint8 ``(H, W, 3)``."""
    if isinstance(frame, Tensor):
        frame = frame.detach().cpu().numpy()
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[0] == 3 and frame.shape[-1] != 3:
        frame = frame.transpose(1, 2, 0)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"a video frame must be (H, W, 3) or (3, H, W), got {frame.shape}")
    if frame.dtype != np.uint8:
        frame = (np.clip(frame.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return frame


def _even(frame: np.ndarray, mode: str) -> np.ndarray:
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    if mode == "crop":
        return frame[: h - h % 2, : w - w % 2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


class VideoWriter:
    """``with VideoWriter("out.mp4", fps=30) as video: video.write(frame)``.

    Frames are ``(H, W, 3)``/``(3, H, W)`` float [0, 1] or uint8; the first one fixes the size,
    later ones must match it. ``even`` is ``"pad"`` or ``"crop"`` for odd sizes. ``crf`` is
    x264's constant rate factor (lower is better; 18 is visually lossless for renders).
    """

    def __init__(self, path: str | os.PathLike, fps: float = 30.0, crf: int = 18, even: str = "pad",
                 overwrite: bool = True, preset: str = "medium") -> None:
        if even not in ("pad", "crop"):
            raise ValueError(f"even must be 'pad' or 'crop', got {even!r}")
        self.path = Path(path)
        self.fps = fps
        self.crf = int(crf)
        self.even = even
        self.overwrite = overwrite
        self.preset = preset
        self.frames_written = 0
        self.size: tuple[int, int] | None = None  # (H, W) as written (even)
        self._input_size: tuple[int, int] | None = None
        self._stack: contextlib.ExitStack | None = None
        self._tmp: Path | None = None
        self._gen = None

    def __enter__(self) -> VideoWriter:
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_file(self.path, overwrite=self.overwrite, suffix=".mp4"))
        return self

    def _open(self, height: int, width: int) -> None:
        self._gen = imageio_ffmpeg.write_frames(
            str(self._tmp), (width, height), fps=self.fps, codec="libx264", pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p", quality=None, macro_block_size=1, ffmpeg_log_level="error",
            output_params=["-crf", str(self.crf), "-preset", self.preset, "-movflags", "+faststart"])
        self._gen.send(None)

    def write(self, frame) -> None:
        """Encode one frame (see class doc for the accepted layouts)."""
        if self._stack is None:
            raise RuntimeError("VideoWriter.write outside its `with` block")
        image = to_uint8_hwc(frame)
        if self._input_size is None:
            self._input_size = image.shape[:2]
            image = _even(image, self.even)
            if min(image.shape[:2]) < 2:
                raise ValueError(f"video frames must be at least 2x2, got {self._input_size}")
            self.size = image.shape[:2]
            self._open(*self.size)
        elif image.shape[:2] != self._input_size:
            raise ValueError(f"frame {self.frames_written} is {image.shape[:2]}, the video is {self._input_size}")
        else:
            image = _even(image, self.even)
        self._gen.send(np.ascontiguousarray(image))
        self.frames_written += 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        stack, self._stack = self._stack, None
        gen, self._gen = self._gen, None
        failed = exc_type is not None
        try:
            if gen is not None:
                if failed:
                    with contextlib.suppress(_Abort):
                        gen.throw(_Abort())  # kill ffmpeg, don't wait for it to finish a file we delete
                else:
                    gen.close()  # flush, write the moov atom (faststart moves it to the front)
            if not failed and self.frames_written == 0:
                raise ValueError(f"{self.path}: no frames were written; refusing to leave an empty video")
        except BaseException as err:
            stack.__exit__(type(err), err, err.__traceback__)
            raise
        stack.__exit__(exc_type, exc, tb)  # renames into place on success, removes the temp on failure
        return False


def read_video_info(path: str | os.PathLike) -> dict:
    """``{frames, codec, width, height, fps}`` of a video, read back with imageio-ffmpeg."""
    path = str(path)
    frames, _ = imageio_ffmpeg.count_frames_and_secs(path)
    reader = imageio_ffmpeg.read_frames(path)
    try:
        meta = next(reader)
    finally:
        reader.close()
    width, height = meta["size"]
    return {"frames": int(frames), "codec": str(meta.get("codec", "")).split()[0], "width": int(width),
            "height": int(height), "fps": float(meta["fps"])}


def contact_sheet(frames, cols: int, gap: int = 2, background: float = 1.0) -> np.ndarray:
    """Tile frames (each ``(H, W, 3)``/``(3, H, W)``, same size) into a grid ``(H', W', 3)`` float.

    ``cols`` frames a row, ``gap`` pixels of ``background`` between them.
    """
    images = [to_uint8_hwc(f).astype(np.float32) / 255.0 for f in frames]
    if not images:
        raise ValueError("contact_sheet needs at least one frame")
    h, w = images[0].shape[:2]
    if any(im.shape[:2] != (h, w) for im in images):
        raise ValueError("contact_sheet needs frames of one size")
    cols = max(1, min(int(cols), len(images)))
    rows = -(-len(images) // cols)
    sheet = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), background, np.float32)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        sheet[r * (h + gap): r * (h + gap) + h, c * (w + gap): c * (w + gap) + w] = im
    return sheet


def save_contact_sheet(path: str | os.PathLike, frames, cols: int, overwrite: bool = True, **kwargs) -> Path:
    """:func:`contact_sheet` written as PNG (or JPEG by suffix), atomically."""
    path = Path(path)
    with atomic_file(path, overwrite=overwrite) as tmp:
        save_image(tmp, contact_sheet(frames, cols, **kwargs))
    return path


def nearest_photo_sheet(path: Path, scene, kept: list[np.ndarray], indices: list[int],
                        nearest: np.ndarray, size: tuple[int, int]) -> Path:
    """Contact sheet of frames, each above the capture photo nearest to its camera (same size), so
    a reader sees at once whether the video looks like its photos.

    ``scene`` is the :class:`pointweave.scene.Scene` the frames were rendered from, ``kept`` the
    frames ``(H, W, 3)`` uint8 at the video indices ``indices``, ``nearest`` the nearest photo of
    every video frame."""
    from pointweave.views import fit_image

    cells = []
    for frame, f in zip(kept, indices, strict=True):
        view = scene.views[int(nearest[f])]
        photo, _ = fit_image(scene.load_image(int(nearest[f])), view.K, *size)
        photo8 = (np.clip(photo, 0, 1) * 255 + 0.5).astype(np.uint8)
        gap = np.full((2, size[1], 3), 255, np.uint8)
        cells.append(np.concatenate([frame[: size[0], : size[1]], gap, photo8], axis=0))
    return save_contact_sheet(path, cells, cols=min(4, len(cells)), overwrite=True)
