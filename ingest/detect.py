"""Which ingest path a given file or folder needs."""

from __future__ import annotations

import os
from pathlib import Path

from pointweave.images import IMAGE_SUFFIXES

from .errors import IngestError

__all__ = ["detect_format", "FORMATS", "PHOTO_SUBFOLDERS", "VIDEO_SUFFIXES", "photo_folder"]

# Where public datasets and COLMAP projects keep their photos, most preferred first (full
# resolution before the LLFF / Mip-NeRF 360 downsampled copies).
PHOTO_SUBFOLDERS = ("images", "input", "rgb", "images_2", "images_4", "images_8")


def _has_photos(folder: Path) -> bool:
    try:
        return folder.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir() if p.is_file())
    except OSError:
        return False


def photo_folder(path: str | os.PathLike) -> Path:
    """The folder holding a capture's photos: ``path`` itself when it has photos, else its first
    :data:`PHOTO_SUBFOLDERS` entry that has some (``capture/images/``), else ``path``."""
    path = Path(path)
    if _has_photos(path):
        return path
    for name in PHOTO_SUBFOLDERS:
        if _has_photos(path / name):
            return path / name
    return path

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
FORMATS = ("photos", "video", "colmap", "transforms_json", "llff", "middlebury", "dtu", "re10k")


def detect_format(path: str | os.PathLike) -> str:
    """``photos``, ``video`` or an importer name, from the files present.

    Dataset files win over plain images (an LLFF folder also holds images); a folder that
    already is a Scene is refused, since ingesting it again would only copy it.
    """
    path = Path(path)
    if not path.exists():
        raise IngestError(f"{path}: no such file or folder")
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            return "video"
        if path.name.startswith("transforms") and suffix == ".json":
            return "transforms_json"
        if path.name == "poses_bounds.npy":
            return "llff"
        if path.name.endswith("_par.txt"):
            return "middlebury"
        if suffix == ".npz":
            return "dtu"
        raise IngestError(f"{path}: not a video or a known camera file; pass a folder of photos, a video, "
                          "or a dataset folder")
    if (path / "scene.json").is_file():
        raise IngestError(f"{path}: already a PointWeave Scene; use it directly (or pass --format colmap "
                          "to re-import its sparse/ model)")
    if (path / "transforms.json").is_file() or (path / "transforms_train.json").is_file():
        return "transforms_json"
    if (path / "poses_bounds.npy").is_file():
        return "llff"
    if any(path.glob("*_par.txt")):
        return "middlebury"
    if any((path / f).is_file() for f in ("cameras.npz", "cameras_sphere.npz", "cameras_large.npz")):
        return "dtu"
    from .formats.colmap_model import is_model_dir

    if is_model_dir(path) or is_model_dir(path / "sparse") or any(
            is_model_dir(p) for p in (path / "sparse").glob("*") if p.is_dir()):
        return "colmap"
    # chunks are the evidence of RealEstate10K; an index.json alone is only an evaluation index,
    # which folders of other formats carry too
    if any(path.glob("*.torch")):
        return "re10k"
    if _has_photos(photo_folder(path)):
        return "photos"
    if not any(path.iterdir()):
        raise IngestError(f"{path}: the folder is empty; put the photos (JPEG/PNG) in it")
    raise IngestError(f"{path}: no photos and no known dataset files found; pass --format to say what it is")
