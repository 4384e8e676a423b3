"""A folder of several unrelated scenes (two buildings' photos merged): the disconnected models are taken as
separate scenes, the largest kept with one line saying so, and neither retry (relaxed mapping, the
wide-baseline re-match) is spent trying to join them; one capture the mapper split still gets both."""

from __future__ import annotations

import warnings

import pycolmap
from hypothesis import given, settings
from hypothesis import strategies as st

import ingest.sfm as sfm
from ingest.photos import SfMConfig
from ingest.report import IngestReport
from ingest.sfm import LINK_MIN_INLIERS, SEPARATE_MIN_REGISTERED, map_with_retries, separate_scenes


class _Model:
    def __init__(self, ids: list[int]) -> None:
        self.ids = ids

    def num_reg_images(self) -> int:
        return len(self.ids)

    def reg_image_ids(self) -> list[int]:
        return list(self.ids)


def test_models_with_no_strong_pair_between_them_are_separate_scenes():
    models = [range(1, 101), range(101, 201)]
    within = [(1, 2, 900), (150, 151, 700)]
    assert separate_scenes(models, within, 200)
    # pairs across the models that verification passed weakly (repeated windows) do not link them
    assert separate_scenes(models, within + [(3, 140, LINK_MIN_INLIERS - 1)], 200)
    assert not separate_scenes(models, within + [(3, 140, LINK_MIN_INLIERS)], 200)


def test_one_model_or_many_photos_left_out_is_not_separate_scenes():
    assert not separate_scenes([range(1, 201)], [], 200)
    assert not separate_scenes([], [], 200)
    held = int(SEPARATE_MIN_REGISTERED * 200)
    assert separate_scenes([range(1, 101), range(101, held + 1)], [], 200)
    assert not separate_scenes([range(1, 101), range(101, held)], [], 200)  # photos out: a retry may place them
    # a strong pair to a photo no model holds does not link two models
    assert separate_scenes([range(1, 101), range(101, 201)], [(5, 250, 999)], 200)


def test_models_that_share_a_photo_are_pieces_of_one_scene():
    # the relaxed pass can return overlapping models (seen on procedural photos): one scene broken up
    assert not separate_scenes([range(1, 101), range(100, 201)], [], 200)
    assert separate_scenes([range(1, 101), range(101, 201)], [], 200)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=2, max_size=40),
       st.lists(st.tuples(st.integers(0, 39), st.integers(0, 39), st.integers(0, 2 * LINK_MIN_INLIERS)),
                max_size=60))
def test_separate_exactly_when_no_strong_pair_crosses(assignment, pairs):
    n = len(assignment)
    models = [[i for i, m in enumerate(assignment) if m == k] for k in range(4)]
    models = [ids for ids in models if ids]
    pairs = [(a, b, c) for a, b, c in pairs if a < n and b < n]
    crossing = any(c >= LINK_MIN_INLIERS and assignment[a] != assignment[b] for a, b, c in pairs)
    assert separate_scenes(models, pairs, n) == (len(models) >= 2 and not crossing)


def _run(tmp_path, monkeypatch, models, pairs, n):
    calls = []

    def mapping(db, image_dir, out, options=None, **kwargs):
        calls.append(out.name)
        return models

    monkeypatch.setattr(pycolmap, "incremental_mapping", mapping)
    monkeypatch.setattr(sfm, "_verified_pairs", lambda db: pairs)
    monkeypatch.setattr(sfm, "_wide_baseline_pass", lambda *a, **k: calls.append("wide") or None)
    report = IngestReport(source="photos", format="photos")
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        best = map_with_retries(tmp_path / "db.db", tmp_path / "features.db", tmp_path, tmp_path,
                                [object()] * n, "retrieval", SfMConfig(progress=False), report)
    return best, calls, [str(w.message) for w in said], report


def test_separate_scenes_skip_both_retries_and_keep_the_largest(tmp_path, monkeypatch):
    models = {0: _Model(list(range(1, 101))), 1: _Model(list(range(101, 221))), 2: _Model(list(range(221, 301)))}
    best, calls, lines, report = _run(tmp_path, monkeypatch, models, [(1, 2, 500), (150, 160, 300)], 300)
    assert best is models[1]
    assert calls == ["sparse_default"]
    assert report.details["separate_scenes"] == [120, 100, 80]
    assert lines == ["SfM (default): the photos are 3 separate scenes (120 + 100 + 80 photos, no matched pair "
                     "links them); kept the largest (120 of 300 photos): ingest each scene's photos as their "
                     "own folder to keep the others"]


def test_one_capture_split_by_the_mapper_still_gets_both_retries(tmp_path, monkeypatch):
    models = {0: _Model(list(range(1, 101))), 1: _Model(list(range(101, 201)))}
    best, calls, lines, report = _run(tmp_path, monkeypatch, models, [(40, 160, 200)], 200)
    assert calls == ["sparse_default", "sparse_relaxed", "wide"]
    assert "separate_scenes" not in report.details
    assert all("disconnected models" in line for line in lines)
