"""Detection by evidence, fuzzed: folders mixing every supported format's files, strays, empty and
corrupt look-alikes. The detector raises nothing but the project's one-line IngestError, and a
folder holding one complete dataset plus strays and broken look-alikes is still that dataset."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import ingest_folders as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ingest import ingest_any
from ingest.detect import detect
from ingest.errors import IngestError
from ingest.formats import ImportOptions

QUIET = ImportOptions(progress=False, triangulate=False) if "triangulate" in ImportOptions.__dataclass_fields__ \
    else ImportOptions(progress=False)

_file = st.tuples(st.sampled_from(F.LOOKALIKES + F.STRAYS), st.integers(0, 50), st.integers(0, 10 ** 6))
_datasets = st.lists(st.tuples(st.sampled_from(F.DATASETS), st.integers(1, 4)), max_size=3)


def _build(root: Path, datasets, files) -> None:
    for name, n in datasets:
        F.WRITERS[name](root, n)
    for rel, kind, seed in files:
        F.write_file(root, rel, F.corrupt_bytes(kind, seed))


def _one_line(err: IngestError) -> None:
    text = str(err)
    assert text and "\n" not in text and "Traceback" not in text


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(datasets=_datasets, files=st.lists(_file, max_size=8))
def test_detector_raises_only_one_line_errors(datasets, files):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "capture"
        root.mkdir()
        _build(root, datasets, files)
        try:
            found = detect(root)
        except IngestError as err:
            _one_line(err)
            return
        assert found.format in {c.format for c in found.candidates}
        assert all(c.fits for c in found.candidates) and all(e.problem for e in found.rejected)
        for note in found.notes():
            assert "\n" not in note


def _lookalikes_of_others(dataset: str):
    """Broken files named like other formats' evidence (never the dataset's own names)."""
    own = {"transforms_json": ("transforms",), "llff": ("poses_bounds",), "middlebury": ("_par.txt",),
           "dtu": ("cameras.npz", "cameras_sphere"), "re10k": (".torch", "index.json"),
           "colmap": ("sparse/",)}.get(dataset, ())
    return [n for n in F.LOOKALIKES if not any(o in n for o in own)]


@st.composite
def _dataset_with_strays(draw):
    dataset = draw(st.sampled_from(F.DATASETS))
    names = _lookalikes_of_others(dataset) + list(F.STRAYS)
    files = draw(st.lists(st.tuples(st.sampled_from(names), st.integers(0, 50), st.integers(0, 10 ** 6)),
                          max_size=8))
    return dataset, draw(st.integers(2, 4)), files


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=_dataset_with_strays())
def test_one_complete_dataset_among_strays_is_detected(case):
    dataset, n, files = case
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "capture"
        root.mkdir()
        for rel, kind, seed in files:  # strays first: the dataset's own files are written last
            F.write_file(root, rel, F.corrupt_bytes(kind, seed))
        F.WRITERS[dataset](root, n)
        found = detect(root)
        assert found.format == dataset, (found.format, [e.problem for e in found.rejected])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=_dataset_with_strays())
def test_ingesting_what_was_detected_never_tracebacks(case):
    dataset, n, files = case
    if dataset == "photos":
        return  # SfM of noise photos: covered by the photo tests
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "capture"
        root.mkdir()
        for rel, kind, seed in files:
            F.write_file(root, rel, F.corrupt_bytes(kind, seed))
        F.WRITERS[dataset](root, n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene, report = ingest_any(root, Path(tmp) / "scene", options=QUIET)
        assert report.format == dataset
        assert len(scene) == n
