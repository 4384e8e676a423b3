"""Photos read for SfM at a bounded size: a 50 MP JPEG is decoded at 1/2-1/8 scale, never whole.

:func:`pointweave.images.load_image` decodes every pixel into float32 RGB (an 8000x6000 photo:
576 MB, plus the decoder's 144 MB), then the SfM copy is downscaled to ``max_image_size`` anyway.
Here JPEGs use libjpeg's DCT scaling (``PIL.Image.draft``: the smallest power-of-two reduction that
still covers the target size), 8-bit images stay uint8 until they are small, and only then is the
EXIF orientation applied and the exact target size reached with area interpolation. Deep images
(16-bit, float) keep the full-precision loader. Peak memory: ``benchmarks/bench_huge_photos.py``.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from pointweave.errors import ImageError
from pointweave.images import load_image

from .writer import working_size

__all__ = ["load_bounded"]

_EIGHT_BIT = ("RGB", "RGBA", "L", "LA", "P", "PA", "CMYK", "YCbCr", "1")


def _upright_size(img: Image.Image) -> tuple[int, int]:
    try:
        orientation = int(img.getexif().get(0x0112, 1))
    except Exception:  # malformed EXIF block: treat as upright (as load_image does)
        orientation = 1
    w, h = img.size
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def load_bounded(path: str | os.PathLike, max_size: int | None) -> tuple[np.ndarray, tuple[int, int]]:
    """``(H, W, 3)`` uint8 RGB upright with the long side at most ``max_size``, and the photo's
    full upright size ``(width, height)``. Raises :class:`ImageError` naming the file."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            w0, h0 = _upright_size(img)
            w, h = working_size(w0, h0, max_size)
            if img.mode not in _EIGHT_BIT:
                deep = None
            else:
                if img.format == "JPEG" and (w, h) != (w0, h0):
                    stored = (w, h) if img.size == (w0, h0) else (h, w)
                    img.draft("RGB", stored)
                small = ImageOps.exif_transpose(img.convert("RGB") if img.mode != "RGB" else img)
                deep = np.asarray(small.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ImageError(f"{path}: cannot read image ({err}); re-export it as PNG or JPEG, or remove it") from None
    if deep is None:  # 16-bit / float: the exact loader, then to 8 bits for SfM
        image = load_image(path)
        deep = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if deep.shape[:2] != (h, w):
        deep = cv2.resize(deep, (w, h), interpolation=cv2.INTER_AREA)
    return deep, (w0, h0)
