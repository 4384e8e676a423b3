"""A folder of photos -> a posed Scene, by pycolmap structure-from-motion on the CPU.

Stages (each timed in the report and shown with a progress bar):

1. ``load``: read every image once at a bounded size (:mod:`ingest.photo_load`: EXIF rotation,
   grayscale / RGBA / 16-bit all become upright 8-bit RGB; JPEGs decoded at reduced scale), downscale
   to ``max_image_size`` and write PNG copies grouped by camera (same sub-folder, size and EXIF
   make/model/focal share intrinsics).
   Unreadable files are skipped with a warning.
2. ``extract``: SIFT (``Device.cpu``).
3. ``match``: exhaustive up to ``exhaustive_max_images`` images, else sequential (numbered names)
   -- on pairs we generate, so each chunk advances the bar.
4. ``map``: incremental mapping, the largest model kept. When it leaves images out, mapping is
   retried once with relaxed thresholds (templeSparseRing: 13/16 -> 16/16) and the larger wins.
5. ``undistort``: COLMAP undistortion to PINHOLE; near/far from the points each view sees.
6. ``write``: the Scene at the working resolution, its pinhole COLMAP model in ``sparse/``.
"""

from __future__ import annotations

import copy
import math
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image
from tqdm import tqdm

from pointweave.atomic import atomic_dir, check_output
from pointweave.errors import ImageError
from pointweave.images import IMAGE_SUFFIXES, save_image
from pointweave.scene import Scene

from .errors import IngestError
from .names import natural_key
from .nearfar import NearFarConfig, near_far_for_views
from .photo_load import load_bounded
from .report import IngestReport
from .undistort import pinhole_K
from .writer import PosedImage, safe_name, write_scene

__all__ = ["SfMConfig", "ingest_photos", "reconstruct", "scan_images", "exhaustive_pairs",
           "sequential_pairs", "choose_matching", "write_colmap_model"]

MATCHING_MODES = ("auto", "exhaustive", "sequential")


@dataclass
class SfMConfig:
    """Options of photo-folder ingest. Sizes are long-side pixels.

    ``intrinsics``: known ``(fx, fy, cx, cy)`` in pixels of the input photos (EXIF-upright);
    they are scaled with the photos and held fixed (PINHOLE), which is far more accurate
    than self-calibration (calibration.md: 0.18° vs 0.78° median rotation error on the temple).
    """

    max_image_size: int = 1600
    working_size: int | None = 1024
    matching: str = "auto"
    exhaustive_max_images: int = 60
    sequential_overlap: int = 10
    camera_model: str = "SIMPLE_RADIAL"
    intrinsics: tuple[float, float, float, float] | None = None
    camera_per_image: bool = False
    max_num_features: int = 8192
    peak_threshold: float = 0.02 / 3  # COLMAP's default; lower finds more features on flat photos
    # Guided matching added nothing on the temple sets (all registered either way) but tripled
    # the matching time (78 s vs 28 s on templeRing), so it is opt-in.
    guided_matching: bool = False
    # SIFT with affine shape estimation and domain-size pooling (COLMAP's option for wide
    # baselines and viewpoint change): measured in scripts/bench_registration.py.
    affine_dsp: bool = False
    max_ratio: float = 0.8  # Lowe's ratio test (COLMAP's default)
    relaxed_retry: bool = True
    # The relaxed retry also registers photos from 2D-2D matches when no pose can be found from
    # 2D-3D ones (COLMAP 4's structure-less fallback).
    structure_less_fallback: bool = False
    # When photos are still left out: match again with a looser ratio test (0.9) and guided
    # matching, map with the relaxed options and the structure-less fallback, keep the larger
    # model. Measured (scripts/bench_registration.py): cake 2/8 -> 8/8; captures that register
    # fully never pay for it.
    wide_baseline_retry: bool = True
    # ... but not after an exhaustive first pass over more photos than this: dorm_room (100 photos,
    # exhaustive) went 76 -> 78 registered for 70 extra minutes of mapping (wall, loaded machine; the
    # whole first ingest took 2) and a mean reprojection error of 0.65 -> 1.06 px. After a sequential
    # first pass the wide pass matches exhaustively, which is what rescues such captures (south_building).
    wide_baseline_max_exhaustive: int = 60
    # A final bundle adjustment that also refines the principal point, for cameras shared by at
    # least this many registered photos (0: never). templeRing (47 photos, true principal point
    # 18 px off-centre): median rotation error 0.78° -> 0.19°; templeSparseRing (16 photos) would go
    # 0.83° -> 1.67° (too little data pins it down), hence the threshold.
    principal_point_min_images: int = 30
    # Registered photos demanded (``--min-registered``): an int is a count, a float in (0, 1] a
    # fraction of the readable photos. 2 (the default) accepts any model that poses two photos.
    min_registered: int | float = 2
    seed: int = 0
    num_threads: int = -1
    near_far: NearFarConfig = field(default_factory=NearFarConfig)
    progress: bool = True
    verbose: bool = False

    def __post_init__(self) -> None:
        if self.matching not in MATCHING_MODES:
            raise IngestError(f"--matching must be one of {', '.join(MATCHING_MODES)}, got {self.matching!r}")
        if self.max_image_size < 64:
            raise IngestError(f"--max-image-size must be at least 64 px, got {self.max_image_size}")
        models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
        if self.camera_model not in models:
            raise IngestError(f"--camera-model must be a COLMAP model ({', '.join(models)}), got {self.camera_model!r}")
        need = self.min_registered
        if isinstance(need, bool) or not isinstance(need, (int, float)) or (
                isinstance(need, float) and not 0.0 < need <= 1.0) or (isinstance(need, int) and need < 1):
            raise IngestError(f"--min-registered must be a fraction in (0, 1] (e.g. 0.8) or a count >= 1 "
                              f"(e.g. 20), got {need!r}")
        if self.intrinsics is not None and (len(self.intrinsics) != 4 or min(self.intrinsics[:2]) <= 0):
            raise IngestError(f"--intrinsics must be fx,fy,cx,cy with positive focals, got {self.intrinsics}")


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


def _looks_ordered(paths: Sequence[Path]) -> bool:
    """Names that are one prefix plus consecutive-ish numbers (frame dumps, burst shots)."""
    numbers, prefixes = [], set()
    for p in paths:
        m = re.match(r"^(.*?)(\d+)\D*$", p.stem)
        if not m:
            return False
        prefixes.add(m.group(1))
        numbers.append(int(m.group(2)))
    if len(prefixes) != 1 or len(numbers) < 2:
        return False
    steps = np.diff(sorted(numbers))
    return bool(np.all(steps > 0) and np.median(steps) <= 2)


def choose_matching(paths: Sequence[Path], config: SfMConfig, ordered: bool | None = None) -> str:
    """``exhaustive`` up to ``exhaustive_max_images``, beyond that ``sequential`` for ordered frames."""
    if config.matching != "auto":
        return config.matching
    if len(paths) <= config.exhaustive_max_images:
        return "exhaustive"
    ordered = _looks_ordered(paths) if ordered is None else ordered
    return "sequential" if ordered else "exhaustive"


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def sequential_pairs(n: int, overlap: int = 10, quadratic: bool = True,
                     close_loop: bool = True) -> list[tuple[int, int]]:
    """Each frame with its next ``overlap`` frames and, with ``quadratic``, frames ``2^k`` ahead
    (COLMAP's sequential matcher), which ties a long sequence together against drift.

    ``close_loop`` also pairs the first and last ``overlap // 2`` frames: orbits around an object
    end where they started, and without a vocabulary tree nothing else would find that loop.
    """
    pairs = set()
    for i in range(n):
        for d in range(1, overlap + 1):
            if i + d < n:
                pairs.add((i, i + d))
        if quadratic:
            for k in range(overlap):
                if i + 2 ** k < n:
                    pairs.add((i, i + 2 ** k))
    if close_loop:
        end = max(1, overlap // 2)
        for i in range(min(end, n)):
            for j in range(max(i + 1, n - end), n):
                pairs.add((i, j))
    return sorted(pairs)


# ------------------------------------------------------------------------------- stage 1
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


# ------------------------------------------------------------------------------- stages 2-4
def _chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _extract(db: Path, image_dir: Path, prepared: list[_Prepared], config: SfMConfig,
             report: IngestReport) -> None:
    names = [p.rel for p in prepared]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    if config.intrinsics is not None:
        sizes = {(p.width, p.height) for p in prepared}
        if len(sizes) != 1:
            raise IngestError(f"--intrinsics needs photos of one size, found {len(sizes)} sizes "
                              f"({', '.join(f'{w}x{h}' for w, h in sorted(sizes))})")
        s = prepared[0].scale
        fx, fy, cx, cy = config.intrinsics
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.10g}" for v in (fx * s, fy * s, cx * s, cy * s))
    pycolmap.Database.open(db).close()
    mode = pycolmap.CameraMode.PER_IMAGE if config.camera_per_image else pycolmap.CameraMode.PER_FOLDER
    pycolmap.import_images(db, image_dir, camera_mode=mode, image_names=names, options=reader)
    if config.intrinsics is None:
        _set_focal_priors(db, prepared)
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = config.num_threads
    options.sift.max_num_features = config.max_num_features
    options.sift.peak_threshold = config.peak_threshold
    if config.affine_dsp:
        options.sift.estimate_affine_shape = True
        options.sift.domain_size_pooling = True
    bar = tqdm(total=len(names), desc="extract SIFT", unit="img", disable=not config.progress)
    for chunk in _chunks(names, 8):
        pycolmap.extract_features(db, image_dir, image_names=chunk, camera_mode=mode, reader_options=reader,
                                  extraction_options=options, device=pycolmap.Device.cpu)
        bar.update(len(chunk))
    bar.close()
    database = pycolmap.Database.open(db)
    try:
        report.details["num_cameras"] = database.num_cameras()
        report.details["num_keypoints"] = database.num_keypoints()
    finally:
        database.close()


def _set_focal_priors(db: Path, prepared: list[_Prepared]) -> None:
    """Use EXIF 35 mm-equivalent focal lengths (:func:`_focal_35mm`) as the initial focal (COLMAP's
    own EXIF lookup is lost because we feed it re-encoded, EXIF-upright copies)."""
    by_name = {p.rel: p for p in prepared}
    database = pycolmap.Database.open(db)
    try:
        cameras = {c.camera_id: c for c in database.read_all_cameras()}
        done = set()
        for image in database.read_all_images():
            p = by_name.get(image.name)
            if p is None or p.f35 is None or image.camera_id in done:
                continue
            camera = cameras[image.camera_id]
            focal = p.f35 / 36.0 * max(camera.width, camera.height)
            params = np.array(camera.params)
            for idx in camera.focal_length_idxs():
                params[idx] = focal
            camera.params = params
            camera.has_prior_focal_length = True
            database.update_camera(camera)
            done.add(image.camera_id)
    finally:
        database.close()


def _match(db: Path, work: Path, prepared: list[_Prepared], mode: str, config: SfMConfig,
           report: IngestReport) -> None:
    n = len(prepared)
    pairs = exhaustive_pairs(n) if mode == "exhaustive" else sequential_pairs(n, config.sequential_overlap)
    report.details["matching"] = mode
    report.details["num_pairs"] = len(pairs)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    matching.guided_matching = config.guided_matching
    matching.sift.max_ratio = config.max_ratio
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    bar = tqdm(total=len(pairs), desc=f"match ({mode})", unit="pair", disable=not config.progress)
    chunk_size = max(32, len(pairs) // 20)
    for k, chunk in enumerate(_chunks(pairs, chunk_size)):
        pair_file = work / f"pairs_{k}.txt"
        pair_file.write_text("".join(f"{prepared[i].rel} {prepared[j].rel}\n" for i, j in chunk))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = pair_file
        pycolmap.match_image_pairs(db, matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
        bar.update(len(chunk))
    bar.close()
    database = pycolmap.Database.open(db)
    try:
        # num_verified_image_pairs() counts every pair that went through verification, failed ones
        # included (it always equalled num_pairs); a verified pair is one with geometric inliers
        _, inliers = database.read_two_view_geometry_num_inliers()
        report.details["num_verified_pairs"] = int(sum(1 for n in inliers if n > 0))
    finally:
        database.close()


def _mapper_options(n: int, config: SfMConfig, relaxed: bool) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = config.seed
    options.mapper.random_seed = config.seed
    options.triangulation.random_seed = config.seed
    options.num_threads = config.num_threads
    options.min_model_size = min(10, max(2, n // 4))
    if config.intrinsics is not None:
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        options.mapper.abs_pose_refine_focal_length = False
        options.mapper.abs_pose_refine_extra_params = False
    if relaxed:
        # Wide baselines and few views: accept weaker initial pairs and registrations, and keep
        # two-view tracks (with 16 views on a ring most points are seen only twice).
        options.mapper.init_min_num_inliers = 50
        options.mapper.init_min_tri_angle = 8.0
        options.mapper.abs_pose_min_num_inliers = 15
        options.mapper.abs_pose_min_inlier_ratio = 0.1
        options.mapper.max_reg_trials = 10
        options.mapper.filter_min_tri_angle = 1.0
        options.triangulation.ignore_two_view_tracks = False
        options.min_model_size = 2
        options.structure_less_registration_fallback = config.structure_less_fallback
    return options


def _map(db: Path, image_dir: Path, work: Path, n: int, config: SfMConfig,
         report: IngestReport, passes: tuple[bool, ...] = (False, True),
         label: str = "") -> pycolmap.Reconstruction | None:
    attempts = report.details.setdefault("mapping_attempts", [])
    best: pycolmap.Reconstruction | None = None
    for i, relaxed in enumerate(passes):
        if i > 0 and (not config.relaxed_retry or (best is not None and best.num_reg_images() == n)):
            break
        name = label or ("relaxed" if relaxed else "default")
        out = work / f"sparse_{name}"
        out.mkdir()
        bar = tqdm(total=n, desc=f"map ({name})" if name != "default" else "map", unit="img",
                   disable=not config.progress)
        pycolmap.set_random_seed(config.seed)
        models = pycolmap.incremental_mapping(db, image_dir, out, options=_mapper_options(n, config, relaxed),
                                              initial_image_pair_callback=lambda bar=bar: bar.update(2),
                                              next_image_callback=lambda bar=bar: bar.update(1))
        bar.close()
        largest = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
        registered = 0 if largest is None else largest.num_reg_images()
        attempts.append({"options": name, "models": len(models), "registered": registered})
        if len(models) > 1:
            report.warn(f"SfM ({name}) found {len(models)} disconnected models; kept the largest "
                        f"({registered} of {n} photos)")
        if largest is not None and (best is None or registered > best.num_reg_images()):
            best = largest
    return best


def _wide_baseline_pass(features_db: Path, image_dir: Path, work: Path, prepared: list, mode: str,
                        config: SfMConfig, report: IngestReport) -> pycolmap.Reconstruction | None:
    """Match the same features again with a looser ratio test and guided matching, then map with the
    relaxed options and the structure-less fallback (the :attr:`SfMConfig.wide_baseline_retry` pass)."""
    wide = replace(config, max_ratio=max(config.max_ratio, 0.9), guided_matching=True, structure_less_fallback=True)
    db = work / "database_wide.db"
    shutil.copy2(features_db, db)
    before = dict(report.details)
    # Sequential matching can split a capture whose file order is not its path (south_building: the
    # last 10 of 100 photos formed a second model; exhaustive matching registered all 100).
    if mode == "sequential" and len(prepared) <= 2 * config.exhaustive_max_images:
        mode = "exhaustive"
    report.details["wide_matching"] = mode
    _match(db, work, prepared, mode, wide, report)
    for key in ("matching", "num_pairs", "num_verified_pairs"):  # the report keeps the first pass's figures
        report.details[f"wide_{key}"] = report.details.get(key)
        if key in before:
            report.details[key] = before[key]
    return _map(db, image_dir, work, len(prepared), wide, report, passes=(True,), label="wide-baseline")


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


def map_with_retries(db: Path, features_db: Path, image_dir: Path, work: Path, prepared: list, mode: str,
                     config: SfMConfig, report: IngestReport) -> pycolmap.Reconstruction | None:
    """Incremental mapping (default, then relaxed), then the wide-baseline pass from the unmatched
    ``features_db`` while photos are left out; the model with the most registered photos."""
    with report.stage("map"):
        best = _map(db, image_dir, work, len(prepared), config, report)
    worth_it = mode != "exhaustive" or len(prepared) <= config.wide_baseline_max_exhaustive
    if config.wide_baseline_retry and worth_it and (best is None or best.num_reg_images() < len(prepared)):
        with report.stage("map"):
            wide = _wide_baseline_pass(features_db, image_dir, work, prepared, mode, config, report)
        if wide is not None and (best is None or wide.num_reg_images() > best.num_reg_images()):
            best = wide
    return best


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
