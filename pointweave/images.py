"""Image files -> float RGB in [0, 1], whatever the file's mode.

Handles 8/16-bit, grayscale, RGBA/LA (composited over black, the anchors' background),
palette and CMYK images, and applies the EXIF orientation so pixels match what a
photo viewer shows.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import ImageError

__all__ = ["load_image", "image_size", "save_image", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}

# EXIF orientation -> (number of 90° counter-clockwise turns, mirror first)
_EXIF_OPS = {1: (0, False), 2: (0, True), 3: (2, False), 4: (2, True), 5: (1, True), 6: (3, False),
             7: (3, True), 8: (1, False)}


def _orientation(img: Image.Image) -> int:
    try:
        return int(img.getexif().get(0x0112, 1))
    except Exception:  # malformed EXIF block: treat as upright
        return 1


def _apply_orientation(array: np.ndarray, orientation: int) -> np.ndarray:
    turns, mirror = _EXIF_OPS.get(orientation, (0, False))
    if mirror:
        array = array[:, ::-1]
    if turns:
        array = np.rot90(array, turns)
    return np.ascontiguousarray(array)


def _to_float_rgb(array: np.ndarray, max_value: float) -> np.ndarray:
    array = array.astype(np.float32) / max_value
    if array.ndim == 2:
        return np.repeat(array[..., None], 3, axis=-1)
    if array.shape[-1] == 2:  # gray + alpha
        return np.repeat((array[..., :1] * array[..., 1:2]), 3, axis=-1)
    if array.shape[-1] == 4:
        return array[..., :3] * array[..., 3:4]
    return array[..., :3]


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` float32 RGB in [0, 1], EXIF orientation applied.

    Raises:
        ImageError: naming the file when it is missing, truncated or not an image.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image file not found")
    try:
        with Image.open(path) as img:
            orientation = _orientation(img)
            mode = img.mode
            img.load()
            if mode in ("I;16", "I;16B", "I;16L", "I;16N"):
                array = _to_float_rgb(np.asarray(img, dtype=np.uint16), 65535.0)
            elif mode == "I":
                raw = np.asarray(img, dtype=np.int64)
                array = _to_float_rgb(np.clip(raw, 0, 65535), 65535.0 if raw.max() > 255 else 255.0)
            elif mode == "F":
                array = _to_float_rgb(np.clip(np.asarray(img, dtype=np.float32), 0.0, 1.0), 1.0)
            elif mode == "RGB" and path.suffix.lower() in (".png", ".tif", ".tiff"):
                # Pillow reduces 48-bit RGB to 8 bits; OpenCV keeps all 16.
                deep = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if deep is not None and deep.dtype == np.uint16 and deep.ndim == 3:
                    rgb = cv2.cvtColor(deep, cv2.COLOR_BGRA2RGBA if deep.shape[-1] == 4 else cv2.COLOR_BGR2RGB)
                    array = _to_float_rgb(rgb, 65535.0)
                else:
                    array = _to_float_rgb(np.asarray(img), 255.0)
            elif mode in ("RGBA", "LA", "L", "RGB"):
                array = _to_float_rgb(np.asarray(img), 255.0)
            elif mode in ("P", "PA"):
                array = _to_float_rgb(np.asarray(img.convert("RGBA")), 255.0)
            else:  # CMYK, YCbCr, 1-bit, ...
                array = _to_float_rgb(np.asarray(img.convert("RGB")), 255.0)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise ImageError(f"{path}: cannot read image ({err}); re-export it as PNG or JPEG, or remove it") from None
    array = _apply_orientation(array, orientation)
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise ImageError(f"{path}: image has no pixels")
    return array


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` as displayed (EXIF orientation applied), without decoding pixels."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            width, height = img.size
            if _orientation(img) in (5, 6, 7, 8):
                width, height = height, width
    except (UnidentifiedImageError, OSError) as err:
        raise ImageError(f"{path}: cannot read image ({err})") from None
    return height, width


def save_image(path: str | os.PathLike, image: np.ndarray, quality: int = 95) -> None:
    """Write ``(H, W, 3)`` float RGB in [0, 1] (or uint8) as PNG/JPEG by the suffix."""
    if image.dtype != np.uint8:
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    pil = Image.fromarray(image)
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        pil.save(path, quality=quality)
    else:
        pil.save(path)
