"""What every importer shares: its options and the atomic write of the finished Scene."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointweave.atomic import atomic_dir
from pointweave.errors import ImageError
from pointweave.images import image_size
from pointweave.scene import Scene

from ..errors import IngestError
from ..nearfar import NearFarConfig
from ..report import IngestReport
from ..writer import PosedImage, write_scene

__all__ = ["ImportOptions", "Evidence", "finish", "find_images_dir", "sorted_images", "probe_size"]


def probe_size(path: Path, report: IngestReport) -> tuple[int, int] | None:
    """``(height, width)`` of an image file, or None after reporting it as skipped (unreadable)."""
    try:
        return image_size(path)
    except ImageError as err:
        report.skip(path, str(err).split(": ", 1)[-1])
        return None


@dataclass
class Evidence:
    """What a folder holds for one importer (see :func:`ingest.detect.detect`).

    ``images``: how many images the format would pose that exist on disk; ``files``: the files that
    make the case; ``problem``: ``"<file>: why"`` when the format's files are present but do not
    parse (the format is then not a candidate). ``tier`` ranks kinds of evidence before counts:
    2 known cameras, 1 a COLMAP database still to be mapped, 0 photos only.
    """

    format: str
    images: int = 0
    files: tuple[str, ...] = ()
    problem: str | None = None
    tier: int = 2

    @property
    def fits(self) -> bool:
        return self.problem is None and self.images > 0

    def describe(self) -> str:
        what = "scenes" if self.format == "re10k" else {2: "posed images", 1: "images in its database",
                                                        0: "photos"}[self.tier]
        return f"{self.format} ({self.images} {what})"


@dataclass
class ImportOptions:
    """``working_size``: long-side cap of the written images (None keeps the source size, so
    re-imports stay exact); ``images``: image sub-folder to use instead of the default;
    ``scene``: which example of a multi-scene source (RE10K key); ``sfm``: the
    :class:`ingest.photos.SfMConfig` for a COLMAP database that still needs mapping."""

    working_size: int | None = None
    images: str | None = None
    scene: str | None = None
    near_far: NearFarConfig = field(default_factory=NearFarConfig)
    progress: bool = True
    sfm: Any = None
    # known cameras without depth bounds: triangulate two-view points with the known poses
    # (ingest.triangulate) for per-view near/far, far tighter than a generic 0.05–100 range
    triangulate: bool = True


# Importers whose own bounds are a bounding box, looser than the points a view sees: their views take
# triangulated bounds where they see enough points (docs/results.md, "Why the defaults").
POINT_BOUNDS_OVER_DATASET = ("middlebury",)


def sorted_images(folder: Path) -> list[Path]:
    from pointweave.images import IMAGE_SUFFIXES

    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                  and not p.name.startswith("."))


def find_images_dir(root: Path, options: ImportOptions, candidates: Sequence[str], what: str) -> Path:
    """The image folder: ``options.images`` if given, else the first existing candidate."""
    if options.images is not None:
        folder = root / options.images
        if not folder.is_dir():
            raise IngestError(f"{folder}: image folder not found (from --images)")
        return folder
    for name in candidates:
        if (root / name).is_dir():
            return root / name
    raise IngestError(f"{root}: no image folder for {what} (looked for {', '.join(candidates)}); "
                      "pass --images SUBDIR")


def finish(posed: Sequence[PosedImage], out: str | os.PathLike, provenance: dict, report: IngestReport,
           options: ImportOptions, overwrite: bool,
           view_points: dict[str, np.ndarray] | None = None) -> tuple[Scene, IngestReport]:
    """Write the Scene and its report into ``out`` atomically; returns the Scene rooted at ``out``.

    Every Scene keeps sparse points beside it (``sparse_points.npz``, :mod:`pointweave.scene_points`):
    ``view_points`` (``{PosedImage.name: (P, 3) world points it observes}``, a COLMAP model's tracks)
    when the source has them and they bound every view, else points triangulated with the known poses
    (``options.triangulate``), which also give near/far to the views without.
    """
    report.images_registered = len(posed)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        with report.stage("write"):
            scene = write_scene(tmp, posed, provenance, max_size=options.working_size, progress=options.progress,
                                skip=report.skip)
        report.images_registered = len(scene)
        prefer_points = provenance.get("importer") in POINT_BOUNDS_OVER_DATASET
        unbounded = any(v.near is None or v.far is None for v in scene.views)
        if view_points and not unbounded:
            _save_view_points(scene, tmp, view_points)
        elif options.triangulate:  # also when a view sees none of the source's points: it needs near/far
            with report.stage("triangulate"):
                _triangulate_near_far(scene, tmp, report, options, replace=prefer_points)
        report.save(tmp)
    return Scene.load(out), report


def _save_view_points(scene: Scene, folder: Path, view_points: dict[str, np.ndarray]) -> None:
    from pointweave.scene_points import POINTS_FILE, write_points_npz

    empty = np.zeros((0, 3))
    chunks = [np.asarray(view_points.get(v.name, empty), dtype=np.float64).reshape(-1, 3) for v in scene.views]
    starts = np.cumsum([0] + [len(c) for c in chunks])
    write_points_npz(folder / POINTS_FILE, np.concatenate(chunks),
                     [np.arange(starts[i], starts[i + 1]) for i in range(len(chunks))])


def _triangulate_near_far(scene: Scene, folder: Path, report: IngestReport, options: ImportOptions,
                          replace: bool = False) -> None:
    """Points triangulated with the known poses, kept beside the Scene (``sparse_points.npz``); they give
    near/far to the views without (to every view that sees enough of them with ``replace``)."""
    from ..triangulate import POINTS_FILE, fill_near_far, triangulate_known_poses

    points = triangulate_known_poses(scene, progress=options.progress)
    filled = fill_near_far(scene, points, options.near_far, replace=replace)
    report.num_points = len(points.xyz)
    report.details["triangulated"] = {"points": len(points.xyz), "views_given_near_far": filled}
    unset = sum(v.near is None or v.far is None for v in scene.views)
    if unset:
        report.warn(f"{report.source}: {unset} of {len(scene.views)} views see too few "
                    "triangulated points; their near/far stay unset (the model's default depth range)")
    points.save(folder / POINTS_FILE)
    scene.save(folder)
