"""Photo-folder SfM, stages 2-4 on the CPU with pycolmap: SIFT, matching on pairs we choose, mapping.

2. ``extract``: SIFT (``Device.cpu``), EXIF focal lengths as the initial focal.
3. ``match``: exhaustive up to ``exhaustive_max_images`` images, else sequential (numbered names) or
   retrieval (unordered names: each photo's most similar photos, :mod:`ingest.retrieval`) -- on pairs
   we generate, so each chunk advances the bar.
4. ``map``: incremental mapping, the largest model kept. When it leaves images out, mapping is
   retried once with relaxed thresholds and the larger wins; when photos are still left out, a
   wide-baseline pass matches again from the unmatched features (:attr:`SfMConfig.wide_baseline_retry`).
   Neither retry runs when the models found are separate scenes (:func:`separate_scenes`): nearly every
   photo registered in one of them and no verified pair linking two of them.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from .errors import IngestError
from .report import IngestReport
from .retrieval import pairs_from_database
from .sfm_config import SfMConfig
from .sfm_prepare import _Prepared

__all__ = ["choose_matching", "exhaustive_pairs", "sequential_pairs", "map_with_retries", "separate_scenes",
           "_extract", "_match", "_map"]

SEPARATE_MIN_REGISTERED = 0.95
"""Share of the photos the disconnected models must hold together for :func:`separate_scenes`."""
LINK_MIN_INLIERS = 15
"""A verified pair with at least this many inliers (what the relaxed pass needs to register a photo, and
COLMAP's own bar for verifying a pair) links the models its two photos are in."""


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
    """``exhaustive`` up to ``exhaustive_max_images``, beyond that ``sequential`` for ordered frames and
    ``retrieval`` for unordered photos."""
    if config.matching != "auto":
        return config.matching
    if len(paths) <= config.exhaustive_max_images:
        return "exhaustive"
    ordered = _looks_ordered(paths) if ordered is None else ordered
    return "sequential" if ordered else "retrieval"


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
    if mode == "retrieval":
        pairs, built = pairs_from_database(db, [p.rel for p in prepared], config.retrieval_k, config.seed)
        report.details["retrieval"] = built
    elif mode == "exhaustive":
        pairs = exhaustive_pairs(n)
    else:
        pairs = sequential_pairs(n, config.sequential_overlap)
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


def _verified_pairs(db: Path) -> list[tuple[int, int, int]]:
    """``(image_id, image_id, inliers)`` of every pair that went through verification in ``db``."""
    database = pycolmap.Database.open(db)
    try:
        pair_ids, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    return [(*pycolmap.pair_id_to_image_pair(pair_id), int(count)) for pair_id, count in zip(pair_ids, inliers,
                                                                                               strict=True)]


def separate_scenes(models: Sequence[Iterable[int]], pairs: Iterable[tuple[int, int, int]], n: int) -> bool:
    """Whether the disconnected ``models`` (each its registered image ids) of ``n`` photos are separate scenes
    that no retry can join: together they register at least :data:`SEPARATE_MIN_REGISTERED` of the photos and
    no verified pair ``(image_id, image_id, inliers)`` with :data:`LINK_MIN_INLIERS` inliers or more has its
    photos in two different models, nor any photo two models share (a folder of two buildings, where a retry
    would match and map everything again for nothing)."""
    if len(models) < 2:
        return False
    model_of: dict[int, int] = {}
    for index, ids in enumerate(models):
        for image_id in ids:
            if model_of.setdefault(image_id, index) != index:
                return False  # a photo in two models: pieces of one scene
    if len(model_of) < SEPARATE_MIN_REGISTERED * n:
        return False
    return not any(count >= LINK_MIN_INLIERS and a in model_of and b in model_of and model_of[a] != model_of[b]
                   for a, b, count in pairs)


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
        if largest is not None and (best is None or registered > best.num_reg_images()):
            best = largest
        if len(models) > 1 and separate_scenes([m.reg_image_ids() for m in models.values()],
                                                _verified_pairs(db), n):
            sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
            report.details["separate_scenes"] = sizes
            report.warn(f"SfM ({name}): the photos are {len(models)} separate scenes ({' + '.join(map(str, sizes))} "
                        f"photos, no matched pair links them); kept the largest ({registered} of {n} photos): "
                        "ingest each scene's photos as their own folder to keep the others")
            break
        if len(models) > 1:
            report.warn(f"SfM ({name}) found {len(models)} disconnected models; kept the largest "
                        f"({registered} of {n} photos)")
    return best


def _wide_baseline_pass(features_db: Path, image_dir: Path, work: Path, prepared: list, mode: str,
                        config: SfMConfig, report: IngestReport) -> pycolmap.Reconstruction | None:
    """Match the same features again with a looser ratio test and guided matching, then map with the
    relaxed options and the structure-less fallback (the :attr:`SfMConfig.wide_baseline_retry` pass)."""
    wide = replace(config, max_ratio=max(config.max_ratio, 0.9), guided_matching=True, structure_less_fallback=True)
    db = work / "database_wide.db"
    shutil.copy2(features_db, db)
    before = dict(report.details)
    # Sequential matching can split a capture whose file order is not its path into disconnected models;
    # exhaustive matching ties them together.
    if mode == "sequential" and len(prepared) <= 2 * config.exhaustive_max_images:
        mode = "exhaustive"
    report.details["wide_matching"] = mode
    _match(db, work, prepared, mode, wide, report)
    for key in ("matching", "num_pairs", "num_verified_pairs"):  # the report keeps the first pass's figures
        report.details[f"wide_{key}"] = report.details.get(key)
        if key in before:
            report.details[key] = before[key]
    return _map(db, image_dir, work, len(prepared), wide, report, passes=(True,), label="wide-baseline")


def map_with_retries(db: Path, features_db: Path, image_dir: Path, work: Path, prepared: list, mode: str,
                     config: SfMConfig, report: IngestReport) -> pycolmap.Reconstruction | None:
    """Incremental mapping (default, then relaxed), then the wide-baseline pass from the unmatched
    ``features_db`` while photos are left out; the model with the most registered photos."""
    with report.stage("map"):
        best = _map(db, image_dir, work, len(prepared), config, report)
    worth_it = mode != "exhaustive" or len(prepared) <= config.wide_baseline_max_exhaustive
    worth_it = worth_it and "separate_scenes" not in report.details
    if config.wide_baseline_retry and worth_it and (best is None or best.num_reg_images() < len(prepared)):
        with report.stage("map"):
            wide = _wide_baseline_pass(features_db, image_dir, work, prepared, mode, config, report)
        if wide is not None and (best is None or wide.num_reg_images() > best.num_reg_images()):
            best = wide
    return best

