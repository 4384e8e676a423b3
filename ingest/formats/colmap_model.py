"""COLMAP sparse models (binary or text): ``cameras``, ``images``, ``points3D``.

COLMAP already stores world-to-camera poses (``cam_from_world``) with OpenCV axes and pixel
centres at +0.5, so poses pass through unchanged. Non-pinhole cameras (SIMPLE_RADIAL, OPENCV, ...)
are undistorted; near/far come from the points each image observes.
"""

from __future__ import annotations

import os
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
from .common import ImportOptions, finish, probe_size

__all__ = ["import_colmap", "find_model", "is_model_dir"]


def is_model_dir(folder: Path) -> bool:
    return any((folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file()
               for ext in (".bin", ".txt"))


def find_model(folder: Path) -> Path:
    """The model folder: ``folder`` itself, ``folder/sparse`` or the largest ``folder/sparse/<k>``."""
    for candidate in (folder, folder / "sparse"):
        if is_model_dir(candidate):
            return candidate
    subs = [p for p in sorted((folder / "sparse").glob("*")) if p.is_dir() and is_model_dir(p)]
    if subs:
        return max(subs, key=lambda p: sum(f.stat().st_size for f in p.glob("images.*")))
    partial = [p for p in (folder, folder / "sparse", *sorted((folder / "sparse").glob("*")))
               if p.is_dir() and any(p.glob("cameras.*"))]
    if partial:
        raise IngestError(f"{partial[0]}: COLMAP model has cameras but no images.bin/images.txt (no poses); "
                          "run `pointweave ingest` on the photos instead")
    raise IngestError(f"{folder}: no COLMAP model (cameras + images .bin/.txt) here or in sparse/")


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
    model = find_model(folder)
    root = _image_root(folder, model, options)
    report = IngestReport(source=str(model), format="colmap")
    with report.stage("read"):
        try:
            rec = pycolmap.Reconstruction(model)
        except Exception as err:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
            raise IngestError(f"{model}: cannot read the COLMAP model ({err})") from None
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
    return finish(posed, out, provenance, report, options, overwrite)
