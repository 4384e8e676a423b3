"""A folder of photos -> a posed Scene, by pycolmap structure-from-motion on the CPU.

Stages (each timed in the report and shown with a progress bar):

1. ``load``: read every image once at a bounded size and write upright copies grouped by camera
   (:mod:`ingest.sfm_prepare`).
2. ``extract``, 3. ``match``, 4. ``map``: SIFT, matching and incremental mapping with retries
   (:mod:`ingest.sfm`), options in :class:`~ingest.sfm_config.SfMConfig`.
5. ``undistort``: COLMAP undistortion to PINHOLE; near/far from the points each view sees.
6. ``write``: the Scene at the working resolution, its pinhole COLMAP model in ``sparse/``.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from pointweave.atomic import atomic_dir, check_output
from pointweave.images import IMAGE_SUFFIXES
from pointweave.scene import Scene

from .errors import IngestError
from .names import natural_key
from .nearfar import near_far_for_views
from .report import IngestReport
from .sfm import _extract, _match, choose_matching, map_with_retries
from .sfm_config import SfMConfig
from .sfm_prepare import _prepare
from .undistort import pinhole_K
from .writer import PosedImage, write_scene

__all__ = ["SfMConfig", "ingest_photos", "reconstruct", "scan_images", "write_colmap_model", "finish_sfm",
           "required_registered"]


# ------------------------------------------------------------------------------- scanning
def scan_images(folder: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """Image files of ``folder`` (not recursive) in natural order, and the other files ignored.

    Raises :class:`IngestError` when the folder is missing or empty.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise IngestError(f"{folder}: not a folder; pass a folder of photos, a video file or a dataset folder")
    files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")), key=natural_key)
    if not files:
        raise IngestError(f"{folder}: the folder is empty; put the photos (JPEG/PNG) in it")
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    ignored = [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]
    return images, ignored



def _refine_principal_point(best: pycolmap.Reconstruction, config: SfMConfig,
                            report: IngestReport) -> pycolmap.Reconstruction:
    """Final BA with the principal point free when every camera is shared by enough registered
    photos; a result with the point more than 10 % of the image off-centre is rejected as
    implausible and the reconstruction from before is kept."""
    per_camera: dict[int, int] = {}
    for image in best.images.values():
        if image.has_pose:
            per_camera[image.camera_id] = per_camera.get(image.camera_id, 0) + 1
    report.details["principal_point_refined"] = False
    if (config.intrinsics is not None or not config.principal_point_min_images
            or min(per_camera.values()) < config.principal_point_min_images):
        return best
    refined = copy.deepcopy(best)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = True
    options.print_summary = False
    level = pycolmap.logging.minloglevel
    pycolmap.bundle_adjustment(refined, options)
    pycolmap.logging.minloglevel = level  # pycolmap's BA binding resets COLMAP's log level
    for camera in refined.cameras.values():
        off = max(abs(camera.principal_point_x / camera.width - 0.5),
                  abs(camera.principal_point_y / camera.height - 0.5))
        if off > 0.1:
            report.warn(f"principal-point refinement moved it {100 * off:.0f}% off-centre; kept the centred one")
            return best
    report.details["principal_point_refined"] = True
    return refined


# ------------------------------------------------------------------------------- stage 5-6
def _undistort(best: pycolmap.Reconstruction, image_dir: Path, work: Path,
               progress: bool = True) -> tuple[pycolmap.Reconstruction, Path]:
    model = work / "best"
    model.mkdir()
    best.write(model)
    undist = work / "undistorted"
    options = pycolmap.UndistortCameraOptions()
    options.blank_pixels = 0.0
    # One multi-threaded pycolmap call for all images: the bar can only tick once.
    with tqdm(total=best.num_reg_images(), desc="undistort", unit="img", disable=not progress) as bar:
        pycolmap.undistort_images(undist, model, image_dir, output_type="COLMAP", undistort_options=options)
        bar.update(best.num_reg_images())
    return pycolmap.Reconstruction(undist / "sparse"), undist / "images"


def _w2c(image: pycolmap.Image) -> np.ndarray:
    w2c = np.eye(4)
    w2c[:3] = image.cam_from_world().matrix()
    return w2c


def write_colmap_model(rec: pycolmap.Reconstruction, scene: Scene, folder: Path) -> None:
    """Write ``rec`` (pinhole, already in the Scene's world) as ``folder`` with cameras rescaled to
    the Scene's image sizes and image names equal to the Scene's files under ``images/``."""
    by_name = {v.name: v for v in scene.views}
    target: dict[int, tuple[int, int]] = {}
    for image in rec.images.values():
        view = by_name[image.name]
        if target.setdefault(image.camera_id, (view.width, view.height)) != (view.width, view.height):
            raise IngestError(f"{scene.path}: views sharing camera {image.camera_id} have different sizes")
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        w, h = target[image.camera_id]
        scale = np.array([w / camera.width, h / camera.height])
        if np.any(scale != 1.0):
            for point in image.points2D:
                point.xy = point.xy * scale
        image.name = Path(by_name[image.name].image).name
    for camera_id, (w, h) in target.items():
        camera = rec.cameras[camera_id]
        if (camera.width, camera.height) != (w, h):
            camera.rescale(w, h)
    folder.mkdir(parents=True, exist_ok=True)
    rec.write(folder)


def reconstruct(
    paths: Sequence[Path],
    out: str | os.PathLike,
    config: SfMConfig | None = None,
    overwrite: bool = False,
    report: IngestReport | None = None,
    source: str | os.PathLike | None = None,
    ordered: bool | None = None,
    groups: Sequence[str] | None = None,
) -> tuple[Scene, IngestReport]:
    """Run SfM on image files and write the Scene folder ``out`` atomically.

    Returns the Scene (rooted at ``out``) and the report (also saved as ``ingest_report.json``).
    Raises :class:`IngestError` with fewer than 2 readable or registered images.
    """
    config = config or SfMConfig()
    out = check_output(out, overwrite)
    source = str(source if source is not None else (Path(paths[0]).parent if paths else out))
    report = report or IngestReport(source=source, format="photos")
    report.images_found = len(paths)
    report.options = {k: v for k, v in asdict(config).items() if k not in ("progress", "verbose")}
    previous_log_level = pycolmap.logging.minloglevel
    # COLMAP logs every image otherwise, and its ERROR lines ("Failed to create any sparse model") are
    # conditions this module handles and reports in its own one line
    pycolmap.logging.minloglevel = 0 if config.verbose else 3
    try:
        return _reconstruct(paths, out, config, overwrite, report, source, ordered, groups)
    finally:
        pycolmap.logging.minloglevel = previous_log_level
        from .signals import restore_signal_handlers

        restore_signal_handlers()


def _reconstruct(paths: Sequence[Path], out: Path, config: SfMConfig, overwrite: bool, report: IngestReport,
                 source: str, ordered: bool | None, groups: Sequence[str] | None = None) -> tuple[Scene, IngestReport]:
    with tempfile.TemporaryDirectory(prefix="pointweave-sfm-") as tmp:
        work = Path(tmp)
        image_dir = work / "images"
        with report.stage("load"):
            prepared = _prepare(paths, image_dir, config, report, groups)
        if len(prepared) < 2:
            raise IngestError(f"{source}: only {len(prepared)} readable image(s) of {len(paths)}; SfM needs at "
                              "least 2 overlapping photos (see the warnings above for skipped files)")
        mode = choose_matching([p.source for p in prepared], config, ordered)
        db = work / "database.db"
        with report.stage("extract"):
            _extract(db, image_dir, prepared, config, report)
        features_db = work / "features.db"
        shutil.copy2(db, features_db)  # before matching: the wide-baseline pass matches again from here
        with report.stage("match"):
            _match(db, work, prepared, mode, config, report)
        best = map_with_retries(db, features_db, image_dir, work, prepared, mode, config, report)
        return finish_sfm(best, prepared, image_dir, work, out, config, overwrite, report, source, mode)


def required_registered(config: SfMConfig, photos: int) -> int:
    """Registered photos the ingest demands: ``min_registered`` as a count, or as a fraction of the
    readable photos (rounded up); never fewer than 2 (a pose needs a second view)."""
    need = config.min_registered
    count = math.ceil(need * photos - 1e-9) if isinstance(need, float) else int(need)
    return max(2, count)


def finish_sfm(best: pycolmap.Reconstruction | None, prepared: list, image_dir: Path, work: Path, out: Path,
               config: SfMConfig, overwrite: bool, report: IngestReport, source: str,
               mode: str) -> tuple[Scene, IngestReport]:
    """Check the registered count, refine, undistort and write the Scene of the model ``best``."""
    from .signals import restore_signal_handlers

    restore_signal_handlers()  # mapping re-installs glog's handler; the atomic write below needs Python's
    registered = 0 if best is None else best.num_reg_images()
    if registered < 2:
        raise IngestError(
            f"{source}: SfM registered {registered} of {len(prepared)} images; the photos do not overlap "
            "enough to be posed together. Try: photos taken closer together (>= 60% overlap between "
            "neighbours), --matching exhaustive, a larger --max-image-size, or known --intrinsics")
    need = required_registered(config, len(prepared))
    if registered < need:
        raise IngestError(
            f"{source}: SfM registered {registered} of {len(prepared)} photos, fewer than --min-registered "
            f"asks ({need}); add photos between the ones left out (listed as skipped above) or lower "
            "--min-registered")
    with report.stage("map"):
        best = _refine_principal_point(best, config, report)
    report.images_registered = registered
    report.mean_reprojection_error_px = round(float(best.compute_mean_reprojection_error()), 4)
    report.num_points = int(best.num_points3D())
    reg_names = {img.name for img in best.images.values() if img.has_pose}
    for p in prepared:
        if p.rel not in reg_names:
            report.skip(p.source, "not registered by SfM (too few matches with the other photos)")
    report.details["cameras"] = [{"model": c.model_name, "width": c.width, "height": c.height,
                                  "params": [round(float(v), 6) for v in c.params]}
                                 for c in best.cameras.values()]
    with report.stage("undistort"):
        rec, undist_images = _undistort(best, image_dir, work, config.progress)
        by_rel = {p.rel: p for p in prepared}
        images = sorted((img for img in rec.images.values() if img.has_pose),
                        key=lambda img: prepared.index(by_rel[img.name]))
        w2c = np.stack([_w2c(img) for img in images])
        visible = [np.array([rec.points3D[pt.point3D_id].xyz for pt in img.points2D if pt.has_point3D()],
                            dtype=np.float64).reshape(-1, 3) for img in images]
        bounds = near_far_for_views(w2c, visible, config.near_far)
        posed = []
        for img, pose, nf in zip(images, w2c, bounds, strict=True):
            camera = rec.cameras[img.camera_id]
            p = by_rel[img.name]
            suffix = ".jpg" if p.source.suffix.lower() in (".jpg", ".jpeg") else ".png"
            posed.append(PosedImage(p.name, pinhole_K(camera), pose, camera.width, camera.height,
                                    source=undist_images / img.name, suffix=suffix,
                                    near=None if nf is None else nf[0], far=None if nf is None else nf[1]))
        if any(nf is None for nf in bounds):
            report.warn(f"{source}: some views see no sparse points; their near/far are left unset")
    provenance = {"importer": "photos", "source": source, "matching": mode,
                  "options": report.options}
    restore_signal_handlers()  # and so does the undistorter
    with atomic_dir(out, overwrite=overwrite) as tmp_out:
        with report.stage("write"):
            scene = write_scene(tmp_out, posed, provenance, max_size=config.working_size,
                                progress=config.progress)
            for img in rec.images.values():
                img.name = by_rel[img.name].name
            write_colmap_model(rec, scene, tmp_out / "sparse")
        report.save(tmp_out)
    return Scene.load(out), report


def ingest_photos(folder: str | os.PathLike, out: str | os.PathLike, config: SfMConfig | None = None,
                  overwrite: bool = False) -> tuple[Scene, IngestReport]:
    """``pointweave ingest PHOTOS_DIR -o SCENE_DIR``: a photo folder -> Scene (see module docstring).

    The photos may sit in ``folder``, in one of its :data:`ingest.detect.PHOTO_SUBFOLDERS`
    (``images/``, ...) or in sub-folders of it, one camera each (:func:`ingest.detect.find_photos`).
    """
    from .detect import find_photos

    folder = Path(folder)
    check_output(out, overwrite)  # refuse before minutes of work, not after
    found = find_photos(folder)
    if found.groups is None:
        images, ignored = scan_images(found.folder)
    else:
        images, ignored = found.files, []
    report = IngestReport(source=str(found.folder), format="photos")
    for path in ignored:
        report.ignored.append({"file": str(path), "reason": "not an image file"})
    if not images:
        raise IngestError(f"{found.folder}: no image files (JPEG/PNG/TIFF/WebP/BMP) found; "
                          f"{len(ignored)} other file(s) were ignored")
    if found.groups is not None:
        report.details["camera_folders"] = sorted(set(found.groups))
    return reconstruct(images, out, config, overwrite=overwrite, report=report, source=found.folder,
                       groups=found.groups)
