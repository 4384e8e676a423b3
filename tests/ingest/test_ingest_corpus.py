"""A corpus of tricky folders, each generated here: what is detected, what the user is told, and
that an importer failing on its own file falls back to the next candidate instead of a traceback."""

from __future__ import annotations

import json
import struct
import warnings
from pathlib import Path

import ingest_folders as F
import numpy as np
import pycolmap
import pytest

from ingest import ingest_any
from ingest.detect import detect, detect_format, find_photos
from ingest.errors import IngestError
from ingest.formats import ImportOptions

QUIET = ImportOptions(progress=False, triangulate=False) if "triangulate" in ImportOptions.__dataclass_fields__ \
    else ImportOptions(progress=False)


def _ingest(root: Path, out: Path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene, report = ingest_any(root, out, options=QUIET)
    return scene, report, [str(w.message) for w in caught]


def _binary_colmap(root: Path, n: int = 3, sub: str = "sparse/0") -> Path:
    F.write_colmap(root / "_text", n)
    model = root / sub
    model.mkdir(parents=True)
    pycolmap.Reconstruction(root / "_text" / "sparse" / "0").write_binary(str(model))
    (root / "images").mkdir(exist_ok=True)
    for p in (root / "_text" / "images").iterdir():
        p.rename(root / "images" / p.name)
    for p in sorted((root / "_text").rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    (root / "_text").rmdir()
    return model


def test_nerf_folder_with_an_evaluation_index(tmp_path):
    F.write_transforms(tmp_path / "lego", 3)
    (tmp_path / "lego" / "index.json").write_text(json.dumps({"0": {"context": [0, 2], "target": [1]}}))
    scene, report, _ = _ingest(tmp_path / "lego", tmp_path / "out")
    assert report.format == "transforms_json" and len(scene) == 3


def test_colmap_project_with_model_database_and_images(tmp_path):
    F.write_colmap(tmp_path / "proj", 3)
    (tmp_path / "proj" / "database.db").write_bytes(b"SQLite format 3\x00" + bytes(84))  # unread: the model wins
    assert detect_format(tmp_path / "proj") == "colmap"
    scene, report, _ = _ingest(tmp_path / "proj", tmp_path / "out")
    assert len(scene) == 3 and report.source.endswith("0")


def test_a_broken_model_beside_a_good_one_is_passed_over(tmp_path):
    _binary_colmap(tmp_path / "proj", 3, "sparse/1")
    broken = tmp_path / "proj" / "sparse" / "0"
    broken.mkdir()
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (broken / name).write_bytes((tmp_path / "proj" / "sparse" / "1" / name).read_bytes()[:-5])  # truncated
    scene, report, _ = _ingest(tmp_path / "proj", tmp_path / "out")
    assert report.source.endswith("1") and len(scene) == 3


def test_a_runaway_point_count_is_refused_not_read(tmp_path):
    # pycolmap trusts this count: it looped and allocated past 6 GB; the check names the file instead
    model = _binary_colmap(tmp_path / "proj", 3)
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 10 ** 12))
    found = detect(tmp_path / "proj")
    assert found.format == "photos"
    assert any("points3D.bin" in note and "claims" in note and "not read as colmap" in note for note in found.notes())


def test_llff_bounds_for_more_cameras_than_photos_falls_to_photos(tmp_path):
    F.write_llff(tmp_path / "fern", 3)
    rows = np.load(tmp_path / "fern" / "poses_bounds.npy")
    np.save(tmp_path / "fern" / "poses_bounds.npy", np.concatenate([rows, rows[:2]]))
    found = detect(tmp_path / "fern")
    assert found.format == "photos"
    assert any("poses_bounds.npy has 5 cameras" in n for n in found.notes())


def test_transforms_listing_only_missing_images_falls_to_photos(tmp_path):
    F.write_transforms(tmp_path / "c", 3)
    (tmp_path / "c" / "train").rename(tmp_path / "c" / "images")
    found = detect(tmp_path / "c")
    assert found.format == "photos"
    assert any("none of the 3 listed images exist" in n for n in found.notes())


def test_two_datasets_the_stronger_evidence_wins_and_is_named(tmp_path):
    root = tmp_path / "both"
    F.write_colmap(root, 4)
    F.write_transforms(root, 3)
    found = detect(root)
    assert found.format == "colmap"
    (note,) = found.notes()
    assert "colmap (4 posed images)" in note and "transforms_json (3 posed images)" in note


def test_importer_failing_on_its_file_falls_back_to_the_next_candidate(tmp_path):
    root = tmp_path / "both"
    F.write_colmap(root, 3)
    F.write_transforms(root, 4)  # more posed images: chosen first, then fails on its intrinsics
    meta = json.loads((root / "transforms.json").read_text())
    meta["w"] = "wide"
    (root / "transforms.json").write_text(json.dumps(meta))
    scene, report, said = _ingest(root, tmp_path / "out")
    assert report.format == "colmap" and len(scene) == 3
    assert any("transforms.json" in s and "falling back to colmap" in s for s in said)
    assert not list(tmp_path.glob(".out.partial*"))


def test_middlebury_with_a_broken_second_camera_file(tmp_path):
    F.write_middlebury(tmp_path / "temple", 3)
    (tmp_path / "temple" / "old_par.txt").write_text("2\nx.png 1 2 3\n")
    scene, report, _ = _ingest(tmp_path / "temple", tmp_path / "out")
    assert report.format == "middlebury" and len(scene) == 3


def test_dtu_archive_that_is_a_single_array(tmp_path):
    F.write_dtu(tmp_path / "scan", 3)
    with open(tmp_path / "scan" / "cameras.npz", "wb") as f:
        np.save(f, np.eye(4))
    found = detect(tmp_path / "scan")
    assert found.format == "photos" and find_photos(tmp_path / "scan").folder.name == "image"
    assert any("cameras.npz: a single array" in n for n in found.notes())


def test_a_stray_scene_json_is_not_a_scene(tmp_path):
    F.write_photos(tmp_path / "c", 3)
    (tmp_path / "c" / "scene.json").write_text(json.dumps({"name": "my kitchen"}))
    assert detect_format(tmp_path / "c") == "photos"


def test_index_listing_a_missing_chunk(tmp_path):
    F.write_re10k(tmp_path / "stage", 3)
    (tmp_path / "stage" / "index.json").write_text(json.dumps({"scene0": "000007.torch"}))
    with pytest.raises(IngestError, match="000007.torch: missing or not a torch file") as err:
        detect(tmp_path / "stage")
    assert "\n" not in str(err.value)


def test_nested_camera_folders_are_one_camera_each(tmp_path):
    for i in range(3):
        F.image(tmp_path / "rig" / "left" / f"{i:03d}.jpg", i)
        F.image(tmp_path / "rig" / "right" / f"{i:03d}.jpg", 10 + i, size=(24, 32))
    F.image(tmp_path / "rig" / "depth" / "000.png", 99)  # not photos
    found = find_photos(tmp_path / "rig")
    assert detect_format(tmp_path / "rig") == "photos"
    assert found.groups == ["left"] * 3 + ["right"] * 3 and len(found.files) == 6


def test_nothing_readable_names_the_broken_file(tmp_path):
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "poses_bounds.npy").write_bytes(b"")
    with pytest.raises(IngestError, match="poses_bounds.npy: cannot read") as err:
        detect(tmp_path / "c")
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_colmap_database_without_a_model_is_mapped(tmp_path):
    from synth.scenes import write_photo_folder

    project = tmp_path / "proj"
    write_photo_folder(0, project / "images", num_photos=8, size=(120, 160))
    db = project / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1  # deterministic, as a user's COLMAP project would be one fixed database
    pycolmap.extract_features(db, project / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    before = db.read_bytes()
    found = detect(project)
    assert found.format == "colmap" and found.candidates[0].tier == 1
    from ingest.photos import SfMConfig

    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        scene, report = ingest_any(project, tmp_path / "out", sfm=SfMConfig(progress=False, num_threads=1))
    assert report.format == "colmap" and report.details["matching"] == "database", [str(w.message) for w in said]
    assert len(scene) >= 3
    assert db.read_bytes() == before  # the user's project is never written to
