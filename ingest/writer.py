"""Write posed pinhole images into a Scene folder (``scene.json`` + ``images/``).

Every importer ends here, so the on-disk layout, the working-resolution resize and the
intrinsics update are written once. Callers run it inside :func:`pointweave.atomic.atomic_dir`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pointweave.errors import ImageError
from pointweave.images import load_image, save_image
from pointweave.scene import Scene, View, validate_intrinsics, validate_pose

from .errors import IngestError

__all__ = ["PosedImage", "write_scene", "working_size", "scale_K", "safe_name"]


@dataclass
class PosedImage:
    """One pinhole view on its way into a Scene.

    Exactly one pixel source is used, in this order: ``encoded`` (file bytes written verbatim,
    e.g. RE10K JPEGs, so a re-import is exact), ``pixels`` (a callable returning ``(H, W, 3)``
    float RGB, e.g. an undistorted image) or ``source`` (an image file, EXIF-aware).
    ``K`` ``(3, 3)`` pixels and ``w2c`` ``(4, 4)`` OpenCV describe that pixel source.
    """

    name: str
    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int
    source: Path | None = None
    pixels: Callable[[], np.ndarray] | None = None
    encoded: bytes | None = None
    suffix: str = ".png"
    near: float | None = None
    far: float | None = None


def working_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """``(width, height)`` with the long side at most ``max_size`` (never upscaled)."""
    if not max_size or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by ``(sx, sy)``: pixel centres at +0.5 scale exactly."""
    out = np.array(K, dtype=np.float64)
    out[0] *= sx
    out[1] *= sy
    return out


def safe_name(name: str) -> str:
    """A file-system safe, unique-per-input stem (keeps letters, digits, ``-_.``)."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return stem or "view"


def write_scene(
    folder: str | os.PathLike,
    posed: Sequence[PosedImage],
    provenance: dict,
    max_size: int | None = None,
    progress: bool = True,
    skip: Callable[[str, str], None] | None = None,
) -> Scene:
    """Write ``posed`` into ``folder`` and return the saved, re-validated Scene.

    Images larger than ``max_size`` (long side) are resized with area interpolation and their
    ``K`` scaled by the exact per-axis size ratio. With ``skip(file, reason)`` given, an image
    that cannot be decoded (e.g. truncated after its header) is reported and left out instead of
    failing the whole import. Raises :class:`IngestError` on empty input, no readable image, or a
    non-pinhole / non-rigid camera (naming the view).
    """
    folder = Path(folder)
    if not posed:
        raise IngestError(f"{provenance.get('source', folder)}: no posed images to write")
    (folder / "images").mkdir(parents=True, exist_ok=True)
    views: list[View] = []
    used: set[str] = set()
    for item in tqdm(posed, desc="write scene", unit="img", disable=not progress, leave=False):
        where = f"{provenance.get('source', folder)}: view {item.name!r}"
        try:
            validate_intrinsics(np.asarray(item.K, dtype=np.float64), where)
            validate_pose(np.asarray(item.w2c, dtype=np.float64), where)
        except Exception as err:
            raise IngestError(str(err)) from None
        stem = safe_name(Path(item.name).stem if item.encoded is None else item.name)
        base, k = stem, 1
        while stem.lower() in used:
            stem, k = f"{base}_{k}", k + 1
        used.add(stem.lower())
        K = np.array(item.K, dtype=np.float64)
        w, h = item.width, item.height
        if item.encoded is not None and max_size is None:
            rel = f"images/{stem}{item.suffix}"
            (folder / rel).write_bytes(item.encoded)
        else:
            if item.encoded is not None:
                buf = np.frombuffer(item.encoded, np.uint8)
                bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
                if bgr is None:
                    raise IngestError(f"{where}: stored image bytes cannot be decoded")
                image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
            else:
                try:
                    if item.pixels is not None:
                        image = item.pixels()
                    elif item.source is not None:
                        image = load_image(item.source)
                    else:
                        raise IngestError(f"{where}: no image given")
                except ImageError as err:
                    if skip is None:
                        raise
                    skip(str(item.source or item.name), str(err).split(": ", 1)[-1])
                    continue
            if image.shape[:2] != (h, w):
                raise IngestError(f"{where}: image is {image.shape[1]}x{image.shape[0]} but its camera "
                                  f"is for {w}x{h}")
            nw, nh = working_size(w, h, max_size)
            if (nw, nh) != (w, h):
                image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
                K = scale_K(K, nw / w, nh / h)
                w, h = nw, nh
            suffix = item.suffix if item.suffix in (".png", ".jpg", ".jpeg") else ".png"
            rel = f"images/{stem}{suffix}"
            save_image(folder / rel, image)
        near, far = item.near, item.far
        if near is not None and far is not None and not (0 < near < far):
            near = far = None
        views.append(View(item.name, rel, int(w), int(h), K, np.array(item.w2c, dtype=np.float64),
                          near, far))
    if not views:
        raise IngestError(f"{provenance.get('source', folder)}: none of the {len(posed)} images could be read")
    scene = Scene(folder, views, dict(provenance))
    scene.save(folder)
    return Scene.load(folder)
