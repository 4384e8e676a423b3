"""Which ingest path a given file or folder needs, decided by evidence.

Every importer has a ``probe(folder)`` that checks its required files are present *and* parse with
the expected structure (and that the images they pose exist); a name alone proves nothing (an
evaluation ``index.json`` beside a NeRF dataset is not RealEstate10K). The candidates that fit are
ranked by the strength of their evidence (known cameras before a database still to map before
bare photos; then by the number of images posed); formats whose files are present but broken are
kept as ``rejected`` with the file and the reason, so the user hears why they were passed over.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from pointweave.images import IMAGE_SUFFIXES

from .errors import IngestError
from .formats.common import Evidence

__all__ = ["detect", "detect_format", "Detection", "FORMATS", "PHOTO_SUBFOLDERS", "VIDEO_SUFFIXES",
           "photo_folder", "find_photos", "PhotoSet"]

# Where public datasets and COLMAP projects keep their photos, most preferred first (full
# resolution before the LLFF / Mip-NeRF 360 downsampled copies).
PHOTO_SUBFOLDERS = ("images", "input", "rgb", "images_2", "images_4", "images_8")
# Sub-folders that hold per-view data which is not a photo (never taken as a nested camera).
NOT_PHOTOS = {"depth", "depths", "mask", "masks", "normal", "normals", "semantic", "semantics", "segmentation",
              "sparse", "stereo", "dense", "colmap", "distorted", "thumbnails", "__pycache__"}
NESTED_DEPTH = 3

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
FORMATS = ("photos", "video", "colmap", "transforms_json", "llff", "middlebury", "dtu", "re10k")
# Probe order = tie-break order between equally strong candidates.
_PROBED = ("colmap", "transforms_json", "llff", "middlebury", "dtu", "re10k")


def _photos_in(folder: Path) -> list[Path]:
    try:
        return [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                and not p.name.startswith(".")]
    except OSError:
        return []


def _has_photos(folder: Path) -> bool:
    return folder.is_dir() and bool(_photos_in(folder))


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


@dataclass
class PhotoSet:
    """A capture's photos: ``folder`` (where they were found), the files, and for a nested capture
    (photos only in sub-folders, one camera each) each file's sub-folder label."""

    folder: Path
    files: list[Path] = field(default_factory=list)
    groups: list[str] | None = None


def _nested(root: Path, folder: Path, depth: int, out: list[tuple[str, list[Path]]]) -> None:
    try:
        subs = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    except OSError:
        return
    for sub in subs:
        if sub.name.lower() in NOT_PHOTOS:
            continue
        photos = _photos_in(sub)
        if photos:
            out.append((sub.relative_to(root).as_posix(), photos))
        elif depth > 1:
            _nested(root, sub, depth - 1, out)


def find_photos(path: str | os.PathLike) -> PhotoSet:
    """The photos of ``path``: its own, else those of a :data:`PHOTO_SUBFOLDERS` entry, else those of
    its sub-folders (up to :data:`NESTED_DEPTH` levels; each sub-folder one camera)."""
    from .names import natural_sorted

    path = Path(path)
    folder = photo_folder(path)
    if _has_photos(folder):
        return PhotoSet(folder, natural_sorted(_photos_in(folder)))
    found: list[tuple[str, list[Path]]] = []
    _nested(path, path, NESTED_DEPTH, found)
    if not found:
        return PhotoSet(path)
    if len(found) == 1:  # one sub-folder of photos (``capture/holiday/``): a flat capture
        return PhotoSet(path / found[0][0], natural_sorted(found[0][1]))
    files, groups = [], []
    for label, photos in found:
        for p in natural_sorted(photos):
            files.append(p)
            groups.append(label)
    return PhotoSet(path, files, groups)


@dataclass
class Detection:
    """What :func:`detect` found: ``format`` (the best candidate), the fitting ``candidates`` best
    first (the fallbacks, photos last), and the ``rejected`` formats (files present, parse failed)."""

    path: Path
    format: str
    candidates: list[Evidence] = field(default_factory=list)
    rejected: list[Evidence] = field(default_factory=list)

    def notes(self) -> list[str]:
        """One line per rejected format and one for a choice between several fitting ones."""
        lines = [f"{e.problem}; not read as {e.format}" for e in self.rejected]
        datasets = [c for c in self.candidates if c.tier > 0]
        if len(datasets) > 1 or (datasets and datasets[0].tier == 1 and len(self.candidates) > 1):
            others = ", ".join(c.describe() for c in self.candidates[1:])
            lines.append(f"{self.path}: fits {self.candidates[0].describe()} and {others}; using "
                         f"{self.format} (the stronger evidence); pass --format to choose")
        return lines


def _probe(name: str, folder: Path, images: str | None = None) -> Evidence | None:
    import importlib

    module = importlib.import_module(f"ingest.formats.{ {'colmap': 'colmap_model'}.get(name, name) }")
    try:  # every probe takes --images SUBDIR; those whose images the user may place (COLMAP, LLFF, DTU) use it
        return module.probe(folder, images=images)
    except IngestError as err:
        return Evidence(name, problem=str(err).splitlines()[0])
    except (OSError, MemoryError) as err:
        return Evidence(name, problem=f"{folder}: cannot read the {name} files ({type(err).__name__}: {err})")


def _photo_evidence(folder: Path) -> Evidence | None:
    photos = find_photos(folder)
    if not photos.files:
        return None
    return Evidence("photos", len(photos.files), (str(photos.folder),), tier=0)


def _refuse_scene(path: Path) -> None:
    """A folder that already is a PointWeave Scene (a ``scene.json`` with views) is refused; a stray
    ``scene.json`` of something else is not evidence of one."""
    try:
        data = json.loads((path / "scene.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return
    if isinstance(data, dict) and isinstance(data.get("views"), list):
        raise IngestError(f"{path}: already a PointWeave Scene; use it directly (or pass --format colmap "
                          "to re-import its sparse/ model)")


def _detect_file(path: Path) -> str:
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


def detect(path: str | os.PathLike, images: str | None = None) -> Detection:
    """The evidence for every format in ``path`` (see the module docstring); ``images``: the image
    sub-folder the user named (``--images``), probed instead of the usual ones.

    Raises :class:`IngestError` (one line) when nothing fits: the folder is missing, empty, already a
    Scene, or holds neither photos nor a readable dataset (the rejected files are named).
    """
    path = Path(path)
    if not path.exists():
        raise IngestError(f"{path}: no such file or folder")
    if path.is_file():
        fmt = _detect_file(path)
        return Detection(path, fmt, [Evidence(fmt, 1, (str(path),))])
    if (path / "scene.json").is_file():
        _refuse_scene(path)
    found = [e for e in (_probe(name, path, images) for name in _PROBED) if e is not None]
    photos = _photo_evidence(path)
    fitting = sorted((e for e in found if e.fits), key=lambda e: (-e.tier, -e.images))  # stable: probe order
    rejected = [e for e in found if not e.fits]
    candidates = fitting + ([photos] if photos is not None else [])
    if candidates:
        return Detection(path, candidates[0].format, candidates, rejected)
    try:
        empty = not any(path.iterdir())
    except OSError as err:
        raise IngestError(f"{path}: cannot list the folder ({err.strerror or err})") from None
    if empty:
        raise IngestError(f"{path}: the folder is empty; put the photos (JPEG/PNG) in it")
    why = f" ({rejected[0].problem})" if rejected else ""
    raise IngestError(f"{path}: no photos and no readable dataset files found{why}; pass --format to say "
                      "what it is")


def detect_format(path: str | os.PathLike) -> str:
    """``photos``, ``video`` or an importer name: the best candidate of :func:`detect`."""
    return detect(path).format
