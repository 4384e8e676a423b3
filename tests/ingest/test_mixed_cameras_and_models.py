"""Layouts and cameras of issue 18 that had no test: photos of one size from different EXIF cameras,
several disconnected SfM models, `--images SUBDIR` honoured by detection (COLMAP, LLFF), and a
capture whose only photos are an LLFF-style downscaled copy (`images_4/` beside `images_8/`)."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import ingest_folders as F
import numpy as np
import pycolmap
import pytest
from conftest import extracted_database
from PIL import Image

import ingest.sfm as sfm
from ingest import ingest_any
from ingest.detect import detect
from ingest.formats import ImportOptions
from ingest.photos import SfMConfig
from ingest.report import IngestReport
from ingest.sfm import _map


def _exif_photo(path: Path, seed: int, make: str | None, model: str | None, focal: float | None = None) -> Path:
    exif = Image.Exif()
    if make:
        exif[0x010F], exif[0x0110] = make, model
    if focal:
        exif.get_ifd(0x8769)[0x920A] = focal  # FocalLength (mm)
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)).save(path, exif=exif, quality=95)
    return path


def test_photos_of_one_size_from_different_exif_cameras_get_separate_intrinsics(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    cameras = {"a0": ("Canon", "EOS R6", 24.0), "a1": ("Canon", "EOS R6", 24.0),
               "b0": ("Apple", "iPhone 13", 5.1), "c0": ("Canon", "EOS R6", 50.0),  # same body, other lens
               "d0": (None, None, None)}
    paths = [_exif_photo(folder / f"{name}.jpg", k, *cam) for k, (name, cam) in enumerate(cameras.items())]
    prepared, read = extracted_database(paths, tmp_path, num_threads=1)
    group = {p.name[:2]: p.rel.split("/")[0] for p in prepared}
    assert group["a0"] == group["a1"] and len(set(group.values())) == 4
    by_camera = {}
    for img in read(lambda database: database.read_all_images()):
        by_camera.setdefault(img.camera_id, []).append(img.name.split("/")[0])
    assert len(by_camera) == 4  # one COLMAP camera (intrinsics) per EXIF camera, all photos 80x60


class _Model:
    def __init__(self, registered: int, first_id: int = 1) -> None:
        self.registered = registered
        self.first_id = first_id

    def num_reg_images(self) -> int:
        return self.registered

    def reg_image_ids(self) -> list[int]:
        return list(range(self.first_id, self.first_id + self.registered))


def test_several_disconnected_models_keep_the_largest_and_say_so(tmp_path, monkeypatch):
    models = {0: _Model(3, 1), 1: _Model(7, 4), 2: _Model(2, 11)}
    monkeypatch.setattr(pycolmap, "incremental_mapping", lambda *a, **k: models)
    # photos 2 and 5 match strongly, yet the mapper split them: one capture, worth the retries
    monkeypatch.setattr(sfm, "_verified_pairs", lambda db: [(2, 5, sfm.LINK_MIN_INLIERS), (1, 2, 400)])
    report = IngestReport(source="photos", format="photos")
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        best = _map(tmp_path / "db.db", tmp_path, tmp_path, 12, SfMConfig(progress=False), report, passes=(False,))
    assert best is models[1]
    lines = [str(w.message) for w in said]
    assert lines == ["SfM (default) found 3 disconnected models; kept the largest (7 of 12 photos)"]
    assert report.details["mapping_attempts"] == [{"options": "default", "models": 3, "registered": 7}]


def test_images_option_is_what_detection_probes(tmp_path):
    F.write_colmap(tmp_path / "proj", 3)
    (tmp_path / "proj" / "images").rename(tmp_path / "proj" / "pics")
    found = detect(tmp_path / "proj")
    assert found.format == "photos"  # the model's images are elsewhere: passed over, and why
    assert "pass --images SUBDIR" in found.rejected[0].problem
    assert detect(tmp_path / "proj", images="pics").format == "colmap"
    scene, report = ingest_any(tmp_path / "proj", tmp_path / "out", options=ImportOptions(images="pics",
                                                                                          progress=False))
    assert report.format == "colmap" and len(scene) == 3
    F.write_llff(tmp_path / "llff", 3)
    (tmp_path / "llff" / "images").rename(tmp_path / "llff" / "photos_small")
    assert detect(tmp_path / "llff").rejected[0].format == "llff"
    assert detect(tmp_path / "llff", images="photos_small").format == "llff"
    F.write_dtu(tmp_path / "dtu", 3)
    (tmp_path / "dtu" / "image").rename(tmp_path / "dtu" / "frames")
    assert detect(tmp_path / "dtu", images="frames").format == "dtu"


@pytest.mark.slow
def test_a_capture_with_only_downscaled_copies_ingests_the_larger(synth_photo_folder, tmp_path):
    capture = tmp_path / "capture"
    shutil.copytree(synth_photo_folder, capture / "images_4")
    (capture / "images_8").mkdir()
    for p in sorted(synth_photo_folder.iterdir()):
        Image.open(p).resize((80, 60)).save(capture / "images_8" / p.name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene, report = ingest_any(capture, tmp_path / "out", sfm=SfMConfig(progress=False, num_threads=1))
    assert report.format == "photos" and len(scene) >= 2
    assert {v.name for v in scene.views} <= {p.name for p in synth_photo_folder.iterdir()}
    assert Path(report.source) == capture / "images_4"  # the larger copy (160x120), not images_8 (80x60)
    assert all(v.width > 80 for v in scene.views)


@pytest.mark.parametrize("exif_width, focal_px", [(None, 160.0), (320, 80.0), (100_000, None)])
def test_exif_focal_length_and_focal_plane_resolution_seed_the_focal(tmp_path, exif_width, focal_px):
    # no 35 mm equivalent: 4 mm at 40 px/mm is 160 px across the 160 px photo, or 80 px when EXIF says
    # the photo was taken 320 px wide; "taken 100000 px wide" gives an implausible focal: no prior
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(2):
        exif = Image.Exif()
        sub = exif.get_ifd(0x8769)
        sub[0x920A], sub[0xA20E], sub[0xA210] = 4.0, 40.0, 4  # FocalLength mm, FocalPlaneXResolution, unit mm
        if exif_width:
            sub[0xA002], sub[0xA003] = exif_width, exif_width * 3 // 4
        rng = np.random.default_rng(k)
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(folder / f"{k}.jpg", exif=exif)
    _, read = extracted_database(sorted(folder.iterdir()), tmp_path, num_threads=1)
    (camera,) = read(lambda database: database.read_all_cameras())
    assert camera.has_prior_focal_length == (focal_px is not None)
    if focal_px is not None:
        assert abs(camera.params[0] - focal_px) < 1e-6


def test_the_readme_lists_every_layout():
    from ingest.detect import FORMATS, NOT_PHOTOS, PHOTO_SUBFOLDERS

    readme = (Path(__file__).resolve().parents[2] / "ingest" / "README.md").read_text()
    table = readme.split("## Layouts accepted", 1)[1].split("\n## ", 1)[0]
    for sub in PHOTO_SUBFOLDERS:
        assert f"`{sub}/`" in table, sub
    marks = {"photos": "JPEG", "video": ".mp4", "colmap": "sparse/0", "transforms_json": "transforms.json",
             "llff": "poses_bounds.npy", "middlebury": "_par.txt", "dtu": "cameras.npz", "re10k": ".torch"}
    assert set(marks) == set(FORMATS)
    for fmt, mark in marks.items():
        assert mark in table, fmt
    assert "database.db" in table and "--images SUBDIR" in table and "sub-folders" in table
    assert {"depth", "masks", "sparse"} <= NOT_PHOTOS and all(f"`{n}/`" in table for n in ("depth", "masks"))
