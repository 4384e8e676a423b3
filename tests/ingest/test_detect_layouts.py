"""The layouts people have: photos in a capture's images/ (and LLFF/Mip-NeRF/other sub-folders), and
an evaluation index.json beside another dataset's files is not RealEstate10K."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA
from PIL import Image

from ingest.detect import PHOTO_SUBFOLDERS, detect_format, find_photos, photo_folder
from ingest.errors import IngestError


def _photos(folder: Path, n: int = 3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(np.full((8, 8, 3), 40 * i, np.uint8)).save(folder / f"p{i}.jpg")
    return folder


@pytest.mark.parametrize("sub", PHOTO_SUBFOLDERS)
def test_photos_in_a_known_subfolder(tmp_path, sub):
    _photos(tmp_path / "capture" / sub)
    (tmp_path / "capture" / "notes.txt").write_text("shot on a phone")
    assert detect_format(tmp_path / "capture") == "photos"
    assert photo_folder(tmp_path / "capture") == tmp_path / "capture" / sub


def test_full_resolution_photos_are_preferred(tmp_path):
    _photos(tmp_path / "c" / "images_4")
    _photos(tmp_path / "c" / "images")
    assert photo_folder(tmp_path / "c") == tmp_path / "c" / "images"
    _photos(tmp_path / "d")  # photos at the top level win over any sub-folder
    _photos(tmp_path / "d" / "images")
    assert photo_folder(tmp_path / "d") == tmp_path / "d"


def test_photos_in_any_subfolder_are_found(tmp_path):
    # one sub-folder of any name is a flat capture; several are one camera each (find_photos)
    _photos(tmp_path / "c" / "holiday")
    assert detect_format(tmp_path / "c") == "photos"
    assert find_photos(tmp_path / "c").folder == tmp_path / "c" / "holiday"
    _photos(tmp_path / "d" / "depth")  # per-view data that is not a photo is never a camera
    with pytest.raises(IngestError, match="no photos and no readable dataset files"):
        detect_format(tmp_path / "d")


def test_an_evaluation_index_does_not_make_realestate10k(tmp_path):
    folder = tmp_path / "nerf"
    _photos(folder / "images")
    (folder / "index.json").write_text(json.dumps({"0": {"context": [0, 2], "target": [1]}}))
    assert detect_format(folder) == "photos"
    (folder / "transforms.json").write_text(json.dumps({"frames": []}))  # no frames: no evidence
    assert detect_format(folder) == "photos"
    (folder / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": [
        {"file_path": f"images/p{i}.jpg", "transform_matrix": np.eye(4).tolist()} for i in range(3)]}))
    assert detect_format(folder) == "transforms_json"
    poses = np.zeros((3, 17))
    poses[:, 4], poses[:, 9], poses[:, 14] = 8, 8, 10  # hwf: 8x8 photos, focal 10
    np.save(tmp_path / "poses_bounds.npy", poses)
    _photos(tmp_path / "images")
    (tmp_path / "index.json").write_text("{}")
    assert detect_format(tmp_path) == "llff"
    chunks = tmp_path / "re10k"
    chunks.mkdir()
    (chunks / "index.json").write_text(json.dumps({"k": "000000.torch"}))
    (chunks / "000000.torch").write_bytes(b"")  # an empty chunk is no evidence
    with pytest.raises(IngestError, match="000000.torch"):
        detect_format(chunks)
    torch.save([], chunks / "000000.torch")  # chunks that are torch files are
    assert detect_format(chunks) == "re10k"


@pytest.mark.shared_data
def test_every_training_capture_is_detected_as_photos():
    train = SHARED_DATA / "train"
    if not train.is_dir():
        pytest.skip(f"{train} not found: the real captures live in ../shared/data/train (present in CI)")
    captures = sorted(p for p in train.iterdir() if p.is_dir())
    assert len(captures) >= 19
    for capture in captures:
        assert detect_format(capture) == "photos", capture
        assert photo_folder(capture) == capture / "images"
