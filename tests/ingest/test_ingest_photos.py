"""Photo folder -> Scene: bad input handling (generated in code) and real SfM on the temple sets."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import extracted_database, shared_set
from PIL import Image

from ingest.accuracy import pose_accuracy
from ingest.errors import IngestError
from ingest.formats import ImportOptions
from ingest.formats.colmap_model import import_colmap
from ingest.formats.middlebury import read_par
from ingest.photos import SfMConfig, ingest_photos
from ingest.report import REPORT_FILE, IngestReport
from ingest.sfm import choose_matching
from ingest.sfm_prepare import _prepare
from pipelines.cli import main
from pointweave.errors import OutputExistsError
from pointweave.images import load_image

QUIET = SfMConfig(progress=False)


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.random((h // 6, w // 6, 3))
    return (cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


# ------------------------------------------------------------------------------------- bad input
def test_empty_folder_is_one_clear_error(tmp_path):
    (tmp_path / "photos").mkdir()
    with pytest.raises(IngestError, match=r"photos: the folder is empty"):
        ingest_photos(tmp_path / "photos", tmp_path / "scene", QUIET)
    assert not (tmp_path / "scene").exists()


def test_only_non_image_files_is_an_error_naming_how_many_were_ignored(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "notes.txt").write_text("hello")
    (folder / "data.csv").write_text("1,2")
    with pytest.raises(IngestError, match="no image files .* 2 other file"):
        ingest_photos(folder, tmp_path / "scene", QUIET)


def test_truncated_and_unreadable_images_are_skipped_then_too_few_is_an_error(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(_texture(120, 160, 0)).save(folder / "good.jpg", quality=90)
    data = (folder / "good.jpg").read_bytes()
    (folder / "truncated.jpg").write_bytes(data[: len(data) // 3])
    (folder / "garbage.png").write_bytes(b"\x89PNG not really")
    (folder / "readme.md").write_text("ignored")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(IngestError, match=r"only 1 readable image\(s\) of 3"):
            ingest_photos(folder, tmp_path / "scene", QUIET)
    messages = " ".join(str(w.message) for w in caught)
    assert "truncated.jpg: skipped" in messages and "garbage.png: skipped" in messages
    assert not (tmp_path / "scene").exists()


def test_images_that_do_not_overlap_say_how_many_registered(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(3):  # unrelated random textures: features, but no geometry in common
        Image.fromarray(_texture(240, 320, 100 + k)).save(folder / f"{k}.png")
    with pytest.raises(IngestError, match=r"registered [01] of 3 images.*Try:"):
        ingest_photos(folder, tmp_path / "scene", QUIET)
    assert not (tmp_path / "scene").exists()
    assert not any(p.name.startswith(".scene") for p in tmp_path.iterdir())  # no partial folder left


def test_existing_output_is_refused_before_any_work(tmp_path):
    (tmp_path / "scene").mkdir()
    with pytest.raises(OutputExistsError, match="--overwrite"):
        ingest_photos(tmp_path / "missing", tmp_path / "scene", QUIET)


def test_cli_turns_errors_into_exit_code_2_and_writes_nothing(tmp_path, capsys):
    (tmp_path / "photos").mkdir()
    rc = main(["ingest", str(tmp_path / "photos"), "-o", str(tmp_path / "scene"), "--format", "photos", "--quiet"])
    assert rc == 2
    assert "the folder is empty" in capsys.readouterr().err
    assert not (tmp_path / "scene").exists()


def test_modes_exif_rotation_and_sizes_are_normalized_before_sfm(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    rgb = _texture(60, 80, 1)
    Image.fromarray(rgb).convert("L").save(folder / "gray.png")
    Image.fromarray(np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])).save(folder / "rgba.png")
    cv2.imwrite(str(folder / "deep.png"), (rgb[..., ::-1].astype(np.uint16) * 257))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise for display
    Image.fromarray(rgb).save(folder / "rotated.jpg", exif=exif, quality=95)
    Image.fromarray(_texture(300, 400, 2)).save(folder / "big.png")
    paths = sorted(folder.iterdir())
    report = IngestReport(source=str(folder), format="photos")
    prepared = _prepare(paths, tmp_path / "work", SfMConfig(max_image_size=200, progress=False), report)
    by_name = {p.name: p for p in prepared}
    assert not report.skipped and len(prepared) == 5
    for p in prepared:
        copy = np.asarray(Image.open(tmp_path / "work" / p.rel))
        assert copy.dtype == np.uint8 and copy.ndim == 3 and copy.shape[2] == 3, p.name
        assert (copy.shape[1], copy.shape[0]) == (p.width, p.height)
    assert (by_name["rotated.jpg"].width, by_name["rotated.jpg"].height) == (60, 80)  # EXIF applied
    assert (by_name["big.png"].width, by_name["big.png"].height) == (200, 150) and by_name["big.png"].scale == 0.5
    deep = np.asarray(Image.open(tmp_path / "work" / by_name["deep.png"].rel)).astype(int)
    assert np.abs(deep - rgb.astype(int)).max() <= 1  # 16-bit scaled to 8-bit, not clipped
    # Photos of different sizes get separate cameras; equal sizes share one.
    groups = {p.rel.split("/")[0] for p in prepared}
    assert len(groups) == 3  # 80x60 (gray, rgba, deep), 60x80 (rotated), 200x150 (big)


def test_matching_mode_is_chosen_from_count_and_names(tmp_path):
    many = [Path(f"frame_{i:04d}.png") for i in range(100)]
    unordered = [Path(f"{name}.jpg") for name in np.random.default_rng(0).choice(10**6, 100, replace=False)]
    assert choose_matching(many[:60], SfMConfig()) == "exhaustive"
    assert choose_matching(many, SfMConfig()) == "sequential"
    assert choose_matching(unordered, SfMConfig()) == "retrieval"
    assert choose_matching(many, SfMConfig(matching="exhaustive")) == "exhaustive"
    with pytest.raises(IngestError, match="--matching"):
        SfMConfig(matching="vocab")


# ------------------------------------------------------------------------------------- real SfM
def _gt(folder: Path) -> dict[str, np.ndarray]:
    return {name: w2c for name, _, w2c in read_par(next(folder.glob("*_par.txt")))}


@pytest.mark.slow
@pytest.mark.shared_data
def test_sfm_on_temple_sparse_ring_registers_all_is_accurate_and_reimports(tmp_path):
    """The hard real set (16 views 22° apart: COLMAP's defaults register 13) through the whole path."""
    src = shared_set("middlebury_templeSparseRing")
    scene, report = ingest_photos(src, tmp_path / "scene", SfMConfig(working_size=320, progress=False))
    assert report.images_registered == 16 == len(scene), report.details["mapping_attempts"]
    assert len(report.ignored) == 3  # README.txt, *_par.txt, *_ang.txt
    gt = _gt(src)
    acc = pose_accuracy(scene.w2c_array(), np.stack([gt[v.name] for v in scene.views]))
    assert acc.median_rotation_deg < 1.0 and acc.median_center_pct < 2.0, acc.to_dict()
    assert all(max(v.width, v.height) == 320 for v in scene.views)
    # near/far hold the sparse points each view sees.
    rec = pycolmap.Reconstruction(tmp_path / "scene" / "sparse")
    by_file = {Path(v.image).name: v for v in scene.views}
    for image in rec.images.values():
        view = by_file[image.name]
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()])
        z = xyz @ view.w2c[2, :3] + view.w2c[2, 3]
        assert 0 < view.near < view.far and np.mean((z > view.near) & (z < view.far)) > 0.97, view.name
        # The written model's 2D points were rescaled with the images: they reproject onto them.
        uv = np.array([p.xy for p in image.points2D if p.has_point3D()])
        proj = (xyz @ view.w2c[:3, :3].T + view.w2c[:3, 3]) @ view.K.T
        assert np.median(np.linalg.norm(proj[:, :2] / proj[:, 2:] - uv, axis=1)) < 1.0
    saved = json.loads((tmp_path / "scene" / REPORT_FILE).read_text())
    assert set(saved["stage_seconds"]) >= {"load", "extract", "match", "map", "undistort", "write"}
    assert saved["images_registered"] == 16 and saved["mean_reprojection_error_px"] < 1.0
    # The pinhole COLMAP model written beside the Scene re-imports to the same cameras.
    again, _ = import_colmap(tmp_path / "scene", tmp_path / "again", ImportOptions(progress=False))
    assert [v.name for v in again.views] == [Path(v.image).name for v in scene.views]
    np.testing.assert_allclose(again.K_array(), scene.K_array(), atol=1e-6)
    np.testing.assert_allclose(again.w2c_array(), scene.w2c_array(), atol=1e-6)
    for a, b in zip(again.views, scene.views, strict=True):
        assert abs(a.near - b.near) < 1e-6 * b.far and abs(a.far - b.far) < 1e-6 * b.far
    assert np.abs(load_image(again.image_path(0)) - load_image(scene.image_path(0))).max() < 0.02


def test_exif_35mm_focal_becomes_the_initial_focal(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(2):
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = 28  # FocalLengthIn35mmFilm
        Image.fromarray(_texture(120, 160, k)).save(folder / f"{k}.jpg", exif=exif, quality=95)
    prepared, read = extracted_database(sorted(folder.iterdir()), tmp_path)
    assert [p.f35 for p in prepared] == [28.0, 28.0]
    (camera,) = read(lambda database: database.read_all_cameras())
    assert camera.has_prior_focal_length
    assert abs(camera.params[0] - 28 / 36 * 160) < 1e-6


def test_known_intrinsics_need_one_photo_size(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(_texture(120, 160, 0)).save(folder / "a.png")
    Image.fromarray(_texture(90, 160, 1)).save(folder / "b.png")
    with pytest.raises(IngestError, match="--intrinsics needs photos of one size"):
        ingest_photos(folder, tmp_path / "scene", SfMConfig(progress=False, intrinsics=(100.0, 100.0, 80.0, 60.0)))
    with pytest.raises(IngestError, match="fx,fy,cx,cy"):
        SfMConfig(intrinsics=(0.0, 100.0, 80.0, 60.0))


@pytest.mark.slow
@pytest.mark.shared_data
def test_sfm_registers_unordered_flickr_photos_of_mixed_sizes(tmp_path):
    src = shared_set("sacre_coeur") / "mapping"
    scene, report = ingest_photos(src, tmp_path / "scene",
                                  SfMConfig(max_image_size=1000, working_size=320, progress=False))
    assert report.images_registered >= 8 and report.images_found == 10, report.details["mapping_attempts"]
    assert report.details["matching"] == "exhaustive" and report.details["num_cameras"] >= 2
    assert 0 < report.details["num_verified_pairs"] <= report.details["num_pairs"] == 45
    assert all(v.near is not None and v.far > v.near for v in scene.views)


@pytest.mark.parametrize("frames", [32, 16])
def test_principal_point_is_refined_only_for_well_observed_shared_cameras(frames):
    from ingest.photos import _refine_principal_point

    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, frames, 300
    options.camera_params = [1280.0, 560.0, 400.0, 0.0]  # principal point 48 px, 16 px off-centre
    rec = pycolmap.synthesize_dataset(options)
    (camera_id,) = list(rec.cameras)
    camera = rec.cameras[camera_id]
    camera.params = np.array([1280.0, 512.0, 384.0, 0.0])  # what SfM starts from: the centre
    report = IngestReport(source="synthetic", format="photos")
    out = _refine_principal_point(rec, SfMConfig(progress=False), report)
    refined = out.cameras[camera_id]
    if frames >= SfMConfig().principal_point_min_images:
        assert report.details["principal_point_refined"]
        assert abs(refined.principal_point_x - 560) < 3 and abs(refined.principal_point_y - 400) < 3
        assert rec.cameras[camera_id].principal_point_x == 512  # the input is left untouched
    else:
        assert not report.details["principal_point_refined"] and out is rec


@pytest.mark.slow
@pytest.mark.shared_data
def test_wide_baseline_retry_registers_a_sparse_object_ring(tmp_path):
    # 8 photos round a cake slice, ~45 degrees apart over repetitive grass: the default and relaxed
    # passes pose 2 of them; matching again with a looser ratio test and guided matching, then the
    # structure-less fallback, poses all 8 (benchmarks/bench_registration.py)
    src = shared_set("train/cake") / "images"
    scene, report = ingest_photos(src, tmp_path / "scene", SfMConfig(progress=False, num_threads=1))
    attempts = {a["options"]: a["registered"] for a in report.details["mapping_attempts"]}
    assert attempts["default"] < 8 and "wide-baseline" in attempts, attempts
    assert report.images_registered == len(scene) >= 6, attempts
    assert report.mean_reprojection_error_px < 1.5
    centres = scene.centers()
    assert np.linalg.norm(centres - centres.mean(0), axis=-1).min() > 0  # distinct, finite poses
    assert np.all(np.isfinite(centres))
