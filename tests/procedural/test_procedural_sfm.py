"""The demo's photo folder is good SfM input: pycolmap registers every photo, with the right rotations."""

from __future__ import annotations

import numpy as np
import pytest

from synth.scenes import photo_folder_cameras, write_photo_folder

pycolmap = pytest.importorskip("pycolmap")


@pytest.mark.slow
def test_colmap_registers_every_demo_photo(tmp_path):
    num, size = 16, (240, 320)  # smaller than `make demo`'s 24 x 480x640, same scene design
    write_photo_folder(0, tmp_path / "photos", num_photos=num, size=size)
    database = tmp_path / "database.db"
    # one thread and a fixed seed: multi-threaded RANSAC made this test flaky (1 run in 4 converged to a
    # 2° median error under load)
    pycolmap.set_random_seed(0)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    pycolmap.extract_features(database, tmp_path / "photos", camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    (tmp_path / "sparse").mkdir()
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = 1
    mapping.random_seed = 0
    reconstructions = pycolmap.incremental_mapping(database, tmp_path / "photos", tmp_path / "sparse", options=mapping)
    assert reconstructions, "COLMAP reconstructed nothing"
    best = max(reconstructions.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() == num
    _, w2c_gt = photo_folder_cameras(0, num_photos=num, size=size)
    by_name = {image.name: image.cam_from_world().matrix() for image in best.images.values()}
    rotations = [by_name[f"photo_{i:03d}.jpg"][:, :3] for i in range(num)]
    # Relative rotations do not depend on SfM's arbitrary world frame.
    errors = []
    for i in range(num - 1):
        rel_sfm = rotations[i + 1] @ rotations[i].T
        rel_gt = w2c_gt[i + 1, :3, :3] @ w2c_gt[i, :3, :3].T
        cos = (np.trace(rel_sfm.T @ rel_gt) - 1) / 2
        errors.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    assert np.median(errors) < 1.0, errors
