"""COLMAP sparse models (binary or text): ``cameras``, ``images``, ``points3D``.

COLMAP already stores world-to-camera poses (``cam_from_world``) with OpenCV axes and pixel
centres at +0.5, so poses pass through unchanged. Non-pinhole cameras (SIMPLE_RADIAL, OPENCV, ...)
are undistorted; near/far come from the points each image observes.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from pointweave.atomic import check_output
from pointweave.images import load_image

from ..errors import IngestError
from ..nearfar import near_far_for_views
from ..report import IngestReport
from ..undistort import pinhole_K, undistort_image, undistorted_camera
from ..writer import PosedImage
from .colmap_check import check_binary_model
from .common import Evidence, ImportOptions, finish, probe_size

__all__ = ["import_colmap", "find_model", "is_model_dir", "read_model", "probe", "find_database"]


def is_model_dir(folder: Path) -> bool:
    return any((folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file()
               for ext in (".bin", ".txt"))


def find_model(folder: Path) -> Path:
    """The model folder: of ``folder`` itself, ``folder/sparse`` and ``folder/sparse/<k>``, the one
    that reads (:func:`read_model`) with the most posed images; a broken model beside a good one is
    passed over, and when none reads the first one's error is raised."""
    return _best_model(folder)[0]


def _model_dirs(folder: Path) -> list[Path]:
    return [p for p in (folder, folder / "sparse", *sorted((folder / "sparse").glob("*")))
            if p.is_dir() and is_model_dir(p)]


def _best_model(folder: Path) -> tuple[Path, pycolmap.Reconstruction]:
    dirs = _model_dirs(folder)
    if not dirs:
        partial = [p for p in (folder, folder / "sparse", *sorted((folder / "sparse").glob("*")))
                   if p.is_dir() and any(p.glob("cameras.*"))]
        if partial:
            raise IngestError(f"{partial[0]}: COLMAP model has cameras but no images.bin/images.txt (no poses); "
                              "run `pointweave ingest` on the photos instead")
        raise IngestError(f"{folder}: no COLMAP model (cameras + images .bin/.txt) here or in sparse/")
    readable, first_error = [], None
    for d in dirs:
        try:
            readable.append((d, read_model(d)))
        except IngestError as err:
            first_error = first_error or err
    if not readable:
        raise first_error
    return max(readable, key=lambda m: m[1].num_reg_images())


def read_model(model: Path) -> pycolmap.Reconstruction:
    """Read a sparse model, checking a binary one's records first (see :mod:`.colmap_check`).

    COLMAP 4's ``rigs.bin`` / ``frames.bin`` are left out: a Scene needs only the cameras, the image
    poses and the points, and pycolmap rebuilds trivial rigs (poses identical, checked on a model of
    ours), so a corrupt rig file cannot stall the read either.
    """
    binary = (model / "cameras.bin").is_file() and (model / "images.bin").is_file()
    try:
        if not binary:
            return pycolmap.Reconstruction(model)
        check_binary_model(model)
        with tempfile.TemporaryDirectory(prefix="pointweave-colmap-") as tmp:
            for name in ("cameras.bin", "images.bin", "points3D.bin"):
                if (model / name).is_file():
                    os.symlink((model / name).resolve(), Path(tmp) / name)
            if not (model / "points3D.bin").is_file():
                (Path(tmp) / "points3D.bin").write_bytes(bytes(8))  # no points: an empty list
            return pycolmap.Reconstruction(tmp)
    except IngestError:
        raise
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError/IndexError on corrupt files
        raise IngestError(f"{model}: cannot read the COLMAP model ({str(err).splitlines()[0][:160]})") from None


def find_database(folder: Path) -> Path | None:
    """``database.db`` of a COLMAP project (in the folder or a ``colmap/`` / ``distorted/`` sub-folder)."""
    for candidate in (folder / "database.db", folder / "colmap" / "database.db", folder / "distorted" / "database.db"):
        if candidate.is_file():
            return candidate
    return None


def _database_evidence(folder: Path, db: Path, images: str | None) -> Evidence:
    from ..colmap_database import database_images

    names, keypoints, _ = database_images(db)
    if not names or not keypoints:
        raise IngestError(f"{db}: the COLMAP database holds {len(names)} images and no features; "
                          "ingest the photos instead")
    root = _image_root(folder, db, ImportOptions(images=images))
    present = sum((root / n).is_file() for n in names)
    if not present:
        raise IngestError(f"{db}: none of the database's {len(names)} images were found under {root}; {_WHERE}")
    return Evidence("colmap", present, (str(db),), tier=1)


def _has_model_files(folder: Path) -> bool:
    candidates = (folder, folder / "sparse", *sorted(p for p in (folder / "sparse").glob("*") if p.is_dir()))
    return any((c / f"cameras{ext}").is_file() for c in candidates for ext in (".bin", ".txt"))


_WHERE = "put the photos in images/ beside sparse/ (or the database), or pass --images SUBDIR"


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for a COLMAP project in ``folder``: a readable sparse model whose images exist
    (tier 2), else a ``database.db`` with features whose images exist (tier 1, mapped on import);
    ``images``: the ``--images`` sub-folder, if given."""
    has_model = _has_model_files(folder)
    db = find_database(folder)
    if not has_model:
        return None if db is None else _database_evidence(folder, db, images)
    model, rec = _best_model(folder)
    root = _image_root(folder, model, ImportOptions(images=images))
    present = sum((root / img.name).is_file() for img in rec.images.values() if img.has_pose)
    if not present:
        raise IngestError(f"{model}: none of the model's {rec.num_reg_images()} posed images were found under "
                          f"{root}; {_WHERE}")
    return Evidence("colmap", present, (str(model),))


def _image_root(folder: Path, model: Path, options: ImportOptions) -> Path:
    if options.images is not None:
        return folder / options.images
    for candidate in (folder / "images", model.parent / "images", model.parent.parent / "images", folder):
        if candidate.is_dir():
            return candidate
    raise IngestError(f"{folder}: no images/ folder next to the COLMAP model; pass --images SUBDIR")


def import_colmap(source: str | os.PathLike, out: str | os.PathLike, options: ImportOptions | None = None,
                  overwrite: bool = False) -> tuple:
    options = options or ImportOptions()
    check_output(out, overwrite)
    folder = Path(source)
    db = find_database(folder)
    if db is not None and not _has_model_files(folder):
        from ..colmap_database import map_database

        return map_database(folder, db, _image_root(folder, db, options), out, options.sfm, overwrite)
    model, rec = _best_model(folder)
    root = _image_root(folder, model, options)
    report = IngestReport(source=str(model), format="colmap")
    with report.stage("read"):
        images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda img: img.name)
        report.images_found = rec.num_images()
        report.num_points = rec.num_points3D()
        if rec.num_points3D():
            report.mean_reprojection_error_px = round(float(rec.compute_mean_reprojection_error()), 4)
        present = []
        for img in images:
            path = root / img.name
            if not path.is_file():
                report.skip(path, "in the COLMAP model but the image file is missing")
                continue
            present.append((img, path))
        if not present:
            raise IngestError(f"{model}: none of the model's {len(images)} images were found under {root}")
        w2c = []
        for img, _ in present:
            pose = np.eye(4)
            pose[:3] = img.cam_from_world().matrix()
            w2c.append(pose)
        w2c = np.stack(w2c)
        visible = [np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()],
                            dtype=np.float64).reshape(-1, 3) for img, _ in present]
        bounds = near_far_for_views(w2c, visible, options.near_far) if rec.num_points3D() else [None] * len(w2c)
        posed = []
        undistorted = 0
        for (img, path), pose, nf in zip(present, w2c, bounds, strict=True):
            camera = rec.cameras[img.camera_id]
            size = probe_size(path, report)
            if size is None:
                continue
            h, w = size
            if (w, h) != (camera.width, camera.height):
                # Images downscaled after SfM (e.g. images_4): the camera scales with them.
                camera = pycolmap.Camera(model=camera.model_name, width=camera.width, height=camera.height,
                                         params=np.array(camera.params))
                camera.rescale(w, h)
            pinhole = undistorted_camera(camera)
            pixels = None
            if pinhole is not camera:
                undistorted += 1

                def pixels(path=path, camera=camera):
                    return undistort_image(load_image(path), camera)[0]
            posed.append(PosedImage(img.name, pinhole_K(pinhole), pose, pinhole.width, pinhole.height,
                                    source=path, pixels=pixels, suffix=path.suffix.lower(),
                                    near=None if nf is None else nf[0], far=None if nf is None else nf[1]))
    report.details["undistorted_views"] = undistorted
    provenance = {"importer": "colmap", "source": str(model), "images": str(root),
                  "options": {"working_size": options.working_size}}
    # the model's tracks are the Scene's sparse points (no triangulation needed)
    seen = {img.name: pts for (img, _), pts in zip(present, visible, strict=True)}
    view_points = {p.name: seen[p.name] for p in posed} if rec.num_points3D() else None
    return finish(posed, out, provenance, report, options, overwrite, view_points=view_points)
