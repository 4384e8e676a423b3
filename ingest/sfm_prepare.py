"""Photo-folder SfM, stage 1: every photo read once, upright, at a bounded size, and grouped by camera.

:mod:`ingest.photo_load` reads the images (EXIF rotation; grayscale / RGBA / 16-bit all become upright
8-bit RGB; JPEGs decoded at reduced scale); the copies are written as PNG under ``g<camera>/``, photos
of one sub-folder, size and EXIF make/model/focal sharing a camera. EXIF focal lengths become the
initial focal (:func:`ingest.sfm._set_focal_priors`). Unreadable files are skipped with a warning.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from PIL import Image
from tqdm import tqdm

from pointweave.errors import ImageError
from pointweave.images import save_image

from .photo_load import load_bounded
from .report import IngestReport
from .sfm_config import SfMConfig
from .writer import safe_name

__all__ = ["_Prepared", "_prepare"]


@dataclass
class _Prepared:
    source: Path
    name: str           # view name in the Scene (the input file name)
    rel: str            # path of the prepared copy under the work image folder
    width: int
    height: int
    scale: float        # prepared / input (EXIF-upright) size
    f35: float | None   # EXIF focal length in 35 mm equivalent


# FocalPlaneResolutionUnit -> mm: inch, cm, mm, um (1, "no unit", says nothing)
_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


def _focal_35mm(sub, size: tuple[int, int]) -> float | None:
    """The 35 mm-equivalent focal length of an EXIF sub-IFD: FocalLengthIn35mmFilm, else FocalLength
    in mm times FocalPlaneXResolution (sensor pixels per unit) over the long side of the image the
    resolution is given for (ExifImageWidth/Height, else the photo's ``size``), as COLMAP's reader
    does (less its table of sensor widths by camera model).
    None when the photo says neither or the result is implausible (under 4 or over 2000 mm)."""
    f35 = sub.get(0xA405)
    if f35:
        return float(f35)
    focal_mm, x_res, unit = sub.get(0x920A), sub.get(0xA20E), sub.get(0xA210, 2)
    if not focal_mm or not x_res or unit not in _PLANE_UNIT_MM:
        return None
    exif_size = (sub.get(0xA002), sub.get(0xA003))
    long_side = max(exif_size) if all(exif_size) else max(size)
    f35 = 36.0 * float(focal_mm) * float(x_res) / _PLANE_UNIT_MM[unit] / float(long_side)
    return f35 if 4.0 <= f35 <= 2000.0 else None


def _exif_camera(path: Path) -> tuple[tuple, float | None]:
    try:
        with Image.open(path) as img:
            exif = img.getexif()
            sub = exif.get_ifd(0x8769)
            key = (exif.get(0x010F), exif.get(0x0110), sub.get(0x920A))
            return key, _focal_35mm(sub, img.size)
    except Exception:  # EXIF is optional metadata; a broken block must not skip the photo
        return (None, None, None), None


def _prepare(paths: Sequence[Path], image_dir: Path, config: SfMConfig, report: IngestReport,
             groups: Sequence[str] | None = None) -> list[_Prepared]:
    """Upright SfM copies at ``max_image_size`` under ``image_dir/g<camera>/``. Photos share a camera
    when size and EXIF make/model/focal agree, and (``groups``: one label per path, the sub-folder of a
    nested capture) come from the same sub-folder."""
    cameras: dict[tuple, int] = {}
    out: list[_Prepared] = []
    used: set[str] = set()
    labels = list(groups) if groups is not None else [""] * len(paths)
    for path, label in tqdm(list(zip(paths, labels, strict=True)), desc="load images", unit="img",
                            disable=not config.progress):
        try:
            image, (w0, h0) = load_bounded(path, config.max_image_size)
        except ImageError as err:
            report.skip(path, str(err).split(": ", 1)[-1])
            continue
        if min(h0, w0) < 16:
            report.skip(path, f"image is only {w0}x{h0} pixels")
            continue
        h, w = image.shape[:2]
        exif_key, f35 = _exif_camera(path)
        key = ("image", len(out)) if config.camera_per_image else (label, w, h, *exif_key)
        group = cameras.setdefault(key, len(cameras))
        stem = safe_name(f"{label}_{path.stem}" if label else path.stem)
        base, k = stem, 1
        while stem.lower() in used:
            stem, k = f"{base}_{k}", k + 1
        used.add(stem.lower())
        rel = f"g{group}/{stem}.png"
        save_image(image_dir / rel, image)
        name = f"{label.replace('/', '_')}_{path.name}" if label else path.name
        out.append(_Prepared(path, name, rel, w, h, w / w0, f35))
    return out
