"""A COLMAP project with ``database.db`` and no model, whose database holds features but no (or
too few) matches, or features that cannot be matched: matched or repaired here, or refused in one
line, never a crash. Databases are generated here from the 8 procedural photos (pycolmap, one thread)."""

from __future__ import annotations

import shutil
import sqlite3
import warnings
from pathlib import Path

import pycolmap
import pytest

from ingest import ingest_any
from ingest.colmap_database import map_database
from ingest.colmap_features import _why_unusable, read_features, repair_features
from ingest.detect import detect
from ingest.errors import IngestError
from ingest.photos import SfMConfig

SFM = SfMConfig(progress=False, num_threads=1)


@pytest.fixture(scope="module")
def features_project(synth_photo_folder, tmp_path_factory) -> Path:
    """``proj/images/`` (8 photos) + ``proj/database.db`` with SIFT features and no matches."""
    project = tmp_path_factory.mktemp("db_features") / "proj"
    shutil.copytree(synth_photo_folder, project / "images")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    pycolmap.extract_features(project / "database.db", project / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    return project


def _copy(project: Path, tmp_path: Path, *sql: str) -> Path:
    copy = tmp_path / "proj"
    shutil.copytree(project, copy)
    con = sqlite3.connect(copy / "database.db")
    for statement in sql:
        con.execute(statement)
    con.commit()
    con.close()
    return copy


def _ingest(project: Path, out: Path):
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        scene, report = ingest_any(project, out, sfm=SFM)
    return scene, report, [str(w.message) for w in said]


def test_features_without_matches_are_matched_here(features_project, tmp_path):
    before = (features_project / "database.db").read_bytes()
    assert detect(features_project).format == "colmap"
    scene, report, said = _ingest(features_project, tmp_path / "out")
    assert report.format == "colmap", said
    assert report.details["matching"] in ("exhaustive", "sequential")  # matched here, not "database"
    assert report.details["num_verified_pairs"] > 0
    assert len(scene) >= 3
    assert (features_project / "database.db").read_bytes() == before  # the user's project is never written to


def test_matches_of_some_images_only_are_completed(features_project, tmp_path):
    project = _copy(features_project, tmp_path)
    names = sorted(p.name for p in (project / "images").iterdir())[:4]
    pair_list = tmp_path / "pairs.txt"
    pair_list.write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:]))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pair_list
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pycolmap.match_image_pairs(project / "database.db", matching_options=matching, pairing_options=pairing,
                               device=pycolmap.Device.cpu)
    features = read_features(project / "database.db")
    assert len(features.never_matched()) == 4  # the database's pairs leave half the photos out
    scene, report, said = _ingest(project, tmp_path / "out")
    assert report.format == "colmap" and report.details["matching"].startswith("database + "), said
    assert report.details["database_unmatched_images"] == 4


@pytest.mark.parametrize("table", ["keypoints", "descriptors"])
def test_images_missing_half_their_features_get_sift_here(features_project, tmp_path, table):
    # keypoints gone, descriptors kept: COLMAP's matcher segfaulted (EstimateTwoViewGeometry)
    project = _copy(features_project, tmp_path, f"DELETE FROM {table} WHERE image_id > 4")
    features = read_features(project / "database.db")
    assert len(features.unusable) == 4 and len(features.usable) == 4
    scene, report, said = _ingest(project, tmp_path / "out")
    assert report.format == "colmap", said
    lines = [s for s in said if "no usable features" in s]
    assert len(lines) == 1 and "4 of 8 images" in lines[0] and "database.db" in lines[0]
    assert report.details["database_features_extracted"] == 4
    assert len(scene) >= 2


def test_repair_leaves_every_image_with_matching_features(features_project, tmp_path):
    project = _copy(features_project, tmp_path, "DELETE FROM keypoints WHERE image_id % 2 = 0",
                    "DELETE FROM descriptors WHERE image_id = 3")
    db = project / "database.db"
    features = read_features(db)
    assert sorted(features.unusable) == [2, 3, 4, 6, 8]
    repair_features(db, project / "images", features, pycolmap.FeatureExtractionOptions(num_threads=1))
    after = read_features(db)
    assert not after.unusable and sorted(after.names) == sorted(features.names)
    database = pycolmap.Database.open(db)
    try:
        assert database.num_cameras() == 1  # the repaired images keep the database's camera
    finally:
        database.close()


def test_features_that_cannot_be_matched_are_refused_in_one_line(features_project, tmp_path):
    project = _copy(features_project, tmp_path, "DELETE FROM descriptors")
    with pytest.raises(IngestError, match="keypoints without descriptors") as err:
        map_database(project, project / "database.db", project / "images", tmp_path / "direct", SFM)
    assert "\n" not in str(err.value) and "ingest the photos instead" in str(err.value)
    assert not (tmp_path / "direct").exists()
    scene, report, said = _ingest(project, tmp_path / "out")  # detected as colmap, then the photos
    assert report.format == "photos" and len(scene) >= 2
    assert any("none of its 8 images has features" in s and "falling back to photos" in s for s in said), said


@pytest.mark.parametrize("keypoints, descriptors, why", [
    (None, (0, 10, 128, 1280), "no keypoints"),
    ((10, 6, 240), None, "keypoints without descriptors"),
    ((10, 6, 240), (0, 0, 128, 0), "keypoints without descriptors"),
    ((10, 6, 100), (0, 10, 128, 1280), "bytes for 10x6 float32"),
    ((10, 6, 240), (1, 10, 128, 5120), "another extractor"),
    ((10, 6, 240), (0, 10, 256, 2560), "another extractor"),
    ((10, 6, 240), (0, 9, 128, 1152), "10 keypoints but 9 descriptors"),
    ((10, 4, 160), (0, 10, 128, 1280), None),
    ((10, 2, 80), (0, 10, 128, 1280), None),
])
def test_why_features_are_unusable(keypoints, descriptors, why):
    found = _why_unusable(keypoints, descriptors)
    assert found is None if why is None else why in found
