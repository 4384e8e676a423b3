"""Shared test fixtures: the real photo sets in ../shared/data and hypothesis settings."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()

settings.register_profile(
    "pointweave", deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "pointweave"))


def shared_set(name: str) -> Path:
    """Path of a real photo set, or skip the test with the reason when it is absent."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not found: the real photo sets live in ../shared/data beside the checkout "
                    "(present in CI; absent on a fresh user machine)")
    return path


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"{SHARED_DATA} not found: real photo sets are only present beside the CI checkout")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_photo_folder(tmp_path_factory) -> Path:
    """8 procedural photos (160x120, seed 0) that SfM registers: a photo folder for ingest tests."""
    from synth.scenes import write_photo_folder

    folder = tmp_path_factory.mktemp("synth_photos")
    write_photo_folder(0, folder, num_photos=8, size=(120, 160))
    return folder


def extracted_database(paths, tmp_path: Path, **sfm_options):
    """``paths`` prepared and their SIFT features extracted as the photo ingest does (``ingest.photos``), into
    ``tmp_path / "db.db"``: ``(prepared, read)`` where ``read(fn)`` calls ``fn`` on the opened COLMAP database."""
    import pycolmap

    from ingest.photos import SfMConfig
    from ingest.report import IngestReport
    from ingest.sfm import _extract
    from ingest.sfm_prepare import _prepare

    report = IngestReport(source=str(tmp_path), format="photos")
    config = SfMConfig(progress=False, **sfm_options)
    prepared = _prepare(list(paths), tmp_path / "work", config, report)
    _extract(tmp_path / "db.db", tmp_path / "work", prepared, config, report)

    def read(fn):
        database = pycolmap.Database.open(tmp_path / "db.db")
        try:
            return fn(database)
        finally:
            database.close()

    return prepared, read
