"""A COLMAP project with ``database.db`` but no sparse model: map it here (pycolmap), keep its features.

The database is copied into the work folder first (the user's project is never written to). Its
features are checked (:mod:`ingest.colmap_features`): images without usable ones get SIFT extracted
here, and a database with none is refused in one line (the ingest then falls back to the photos).
Its matches are used as they are when it has verified pairs covering every image; otherwise the
pairs it lacks are matched here (COLMAP skips the pairs the database holds). Then the same mapping,
retries and finish as a photo folder (:mod:`ingest.photos`).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import tempfile
from dataclasses import asdict
from pathlib import Path

import pycolmap

from pointweave.atomic import check_output

from .colmap_features import DatabaseFeatures, read_features, repair_features
from .errors import IngestError
from .names import natural_sorted
from .photos import SfMConfig, finish_sfm
from .report import IngestReport
from .sfm import _match, choose_matching, map_with_retries
from .sfm_prepare import _Prepared
from .signals import restore_signal_handlers

__all__ = ["database_images", "map_database"]


def database_images(db: Path) -> tuple[list[str], int, int]:
    """Image names, keypoint rows and verified pairs of a COLMAP database, read-only (sqlite3 in
    ``mode=ro``: pycolmap's open would write COLMAP's schema into a file that is not one)."""
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            names = [row[0] for row in con.execute("SELECT name FROM images")]
            keypoints = con.execute("SELECT COUNT(*) FROM keypoints WHERE rows > 0").fetchone()[0]
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            pairs = (con.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0]
                     if "two_view_geometries" in tables else 0)
        finally:
            con.close()
    except sqlite3.Error as err:
        raise IngestError(f"{db}: not a COLMAP database ({err})") from None
    return [str(n) for n in names], int(keypoints), int(pairs)


def _prepared_from(db: Path, root: Path) -> tuple[list[_Prepared], list[Path]]:
    database = pycolmap.Database.open(db)
    try:
        cameras = {c.camera_id: c for c in database.read_all_cameras()}
        images = database.read_all_images()
    finally:
        database.close()
    by_path = {root / img.name: img for img in images}
    prepared, missing = [], []
    for path in natural_sorted(by_path):
        img = by_path[path]
        if not path.is_file():
            missing.append(path)
            continue
        camera = cameras[img.camera_id]
        prepared.append(_Prepared(path, img.name, img.name, camera.width, camera.height, 1.0, None))
    return prepared, missing


def map_database(folder: Path, db: Path, root: Path, out: str | os.PathLike, config: SfMConfig | None,
                 overwrite: bool = False):
    """``folder``'s COLMAP ``db`` with its images under ``root`` -> Scene ``out`` (see module docstring)."""
    config = config or SfMConfig()
    out = check_output(out, overwrite)
    names, keypoints, pairs = database_images(db)
    if not keypoints:
        raise IngestError(f"{db}: the COLMAP database holds no features; ingest the photos instead")
    features = read_features(db)
    if not features.usable:
        raise IngestError(f"{db}: none of its {len(names)} images has features that can be matched (first: "
                          f"{features.first_unusable()}); ingest the photos instead")
    report = IngestReport(source=str(db), format="colmap")
    report.images_found = len(names)
    report.options = {k: v for k, v in asdict(config).items() if k not in ("progress", "verbose")}
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if config.verbose else 3  # as in ingest.photos.reconstruct
    try:
        with tempfile.TemporaryDirectory(prefix="pointweave-sfm-") as tmp:
            work = Path(tmp)
            work_db = work / "database.db"
            shutil.copy2(db, work_db)
            prepared, missing = _prepared_from(work_db, root)
            if missing:
                raise IngestError(f"{db}: {len(missing)} of the database's {len(names)} images are missing under "
                                  f"{root} (first: {missing[0].name}); pass --images SUBDIR")
            if len(prepared) < 2:
                raise IngestError(f"{db}: holds {len(prepared)} image(s); SfM needs at least 2")
            mode = choose_matching([p.source for p in prepared], config)
            _usable_features(db, work_db, root, features, config, report)
            features_db = work / "features.db"  # the wide-baseline pass matches again from here
            shutil.copy2(work_db, features_db)
            database = pycolmap.Database.open(features_db)
            try:
                database.clear_matches()
                database.clear_two_view_geometries()
            finally:
                database.close()
            report.details["database_pairs"] = pairs
            unmatched = features.never_matched()
            if pairs and not unmatched and not features.unusable:
                report.details["matching"] = "database"
            else:
                # features only, or matches that leave images out: match the pairs the database lacks
                report.details["database_unmatched_images"] = len(unmatched) + len(features.unusable)
                with report.stage("match"):
                    _match(work_db, work, prepared, mode, config, report)
                if pairs:
                    report.details["matching"] = f"database + {mode}"
            best = map_with_retries(work_db, features_db, root, work, prepared, mode, config, report)
            return finish_sfm(best, prepared, root, work, out, config, overwrite, report, str(folder),
                              report.details.get("matching", mode))
    finally:
        pycolmap.logging.minloglevel = previous
        restore_signal_handlers()


def _usable_features(db: Path, work_db: Path, root: Path, features: DatabaseFeatures, config: SfMConfig,
                     report: IngestReport) -> None:
    """SIFT extracted here (in the work copy) for the images whose features cannot be matched."""
    if not features.unusable:
        return
    report.warn(f"{db}: {len(features.unusable)} of {len(features.names)} images have no usable features "
                f"(first: {features.first_unusable()}); extracting SIFT for them here")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = config.num_threads
    extraction.max_image_size = config.max_image_size
    extraction.sift.max_num_features = config.max_num_features
    extraction.sift.peak_threshold = config.peak_threshold
    with report.stage("extract"):
        repair_features(work_db, root, features, extraction)
    report.details["database_features_extracted"] = len(features.unusable)
