"""Retrieval matching (ingest.retrieval): the vocabulary and VLAD are deterministic, near-duplicates find
each other, the pair list holds name neighbours and no self-pairs, ``auto`` picks it for large unordered
folders, and SfM on retrieval pairs registers a procedural capture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import extracted_database
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest.photos import SfMConfig, ingest_photos
from ingest.retrieval import (
    RetrievalOptions,
    global_descriptors,
    pairs_from_database,
    read_descriptors,
    retrieval_pairs,
    root_sift,
    similarity_matrix,
    train_vocabulary,
    vlad,
)
from ingest.sfm import choose_matching, exhaustive_pairs

SMALL = RetrievalOptions(num_words=16, sample_size=2000, iterations=10)


def _descriptor_sets(seed: int, photos: int, per_photo: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [(rng.random((per_photo, 128)) ** 3 * 255).astype(np.uint8) for _ in range(photos)]


@settings(max_examples=20)
@given(st.integers(0, 2**32 - 1), st.integers(2, 6), st.integers(20, 120))
def test_vocabulary_and_vlad_are_deterministic_for_a_seed(seed, photos, per_photo):
    sets = _descriptor_sets(seed, photos, per_photo)
    rooted = [root_sift(d) for d in sets]
    a = train_vocabulary(rooted, seed, SMALL)
    b = train_vocabulary(rooted, seed, SMALL)
    assert np.array_equal(a, b) and np.isfinite(a).all()
    assert 1 <= len(a) <= SMALL.num_words
    va, vb = global_descriptors(sets, seed, SMALL), global_descriptors(sets, seed, SMALL)
    assert np.array_equal(va, vb)
    assert va.shape == (photos, len(a) * 128)
    assert np.allclose(np.linalg.norm(va, axis=1), 1.0, atol=1e-5)


@given(st.lists(st.integers(0, 255), min_size=128, max_size=128))
def test_root_sift_has_unit_norm(values):
    d = np.array([values], dtype=np.uint8)
    r = root_sift(d)
    assert r.shape == (1, 128) and (r >= 0).all()
    assert np.isclose(np.linalg.norm(r), 1.0 if d.any() else 0.0, atol=1e-5)


def test_vlad_of_no_descriptors_is_zero():
    vocabulary = np.eye(4, 128, dtype=np.float32)
    v = vlad(np.zeros((0, 128), np.float32), vocabulary)
    assert v.shape == (4 * 128,) and not v.any()


@settings(max_examples=15)
@given(st.integers(0, 2**32 - 1), st.integers(3, 8))
def test_each_descriptor_set_is_most_similar_to_its_noisy_copy(seed, photos):
    """Sets of descriptors, each with a copy that keeps 80 % of them with noise: the most similar set of
    each is its copy."""
    rng = np.random.default_rng(seed)
    originals = _descriptor_sets(seed, photos, 80)
    copies = []
    for d in originals:
        kept = d[rng.random(len(d)) < 0.8].astype(np.float64)
        copies.append(np.clip(kept + rng.normal(0, 6, kept.shape), 0, 255).astype(np.uint8))
    sim = similarity_matrix(global_descriptors(originals + copies, seed, SMALL))
    np.fill_diagonal(sim, -np.inf)
    best = sim.argmax(axis=1)
    n = len(originals)
    assert list(best) == [i + n for i in range(n)] + list(range(n))


def _texture(seed: int, h: int = 120, w: int = 160) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for scale in (4, 10, 24):
        small = rng.random((h // scale + 1, w // scale + 1, 3)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / 3
    return (img.clip(0, 1) * 255).astype(np.uint8)


def test_a_photos_most_similar_photo_among_near_duplicates_is_its_duplicate(tmp_path):
    """Six textured photos and a near-duplicate of each (shifted 3 px, brighter, noisy), SIFT as the ingest
    extracts it: each photo's most similar photo is its duplicate."""
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(6):
        img = _texture(100 + k, 126, 166)
        cv2.imwrite(str(folder / f"a{k}.png"), img[:120, :160])
        dup = img[3:123, 3:163].astype(np.float32) * 1.08 + rng.normal(0, 3, (120, 160, 3))
        cv2.imwrite(str(folder / f"b{k}.png"), dup.clip(0, 255).astype(np.uint8))
    paths = sorted(folder.iterdir())
    prepared, _ = extracted_database(paths, tmp_path, num_threads=1)
    names = [p.rel for p in prepared]
    descriptors = read_descriptors(tmp_path / "db.db", names)
    assert all(len(d) > 20 for d in descriptors)
    sim = similarity_matrix(global_descriptors(descriptors, 0))
    np.fill_diagonal(sim, -np.inf)
    stem = [Path(n).stem for n in names]
    for i, j in enumerate(sim.argmax(axis=1)):
        assert stem[i][1:] == stem[j][1:] and stem[i] != stem[j], (stem[i], stem[j])
    pairs, built = pairs_from_database(tmp_path / "db.db", names, 1)
    assert built["k"] == 1 and built["words"] >= 1
    for i in range(len(names)):
        j = next(j for j in range(len(names)) if stem[j][1:] == stem[i][1:] and j != i)
        assert (min(i, j), max(i, j)) in pairs


@st.composite
def _similarities(draw):
    n = draw(st.integers(1, 30))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, n))
    names = [f"{w}.jpg" for w in rng.permutation([f"p{rng.integers(10**6)}_{i}" for i in range(n)])]
    return (s + s.T) / 2, names, draw(st.integers(1, 40)), draw(st.integers(0, 3))


@given(_similarities())
def test_pairs_hold_name_neighbours_and_no_self_pairs(case):
    from ingest.names import natural_key

    sim, names, k, neighbours = case
    n = len(names)
    pairs = retrieval_pairs(sim, k, names, neighbours)
    assert pairs == sorted(set(pairs))
    assert all(0 <= i < j < n for i, j in pairs)
    if k >= n - 1:
        assert pairs == exhaustive_pairs(n)
        return
    order = sorted(range(n), key=lambda i: natural_key(Path(names[i])))
    for pos, i in enumerate(order):
        for d in range(1, neighbours + 1):
            if pos + d < n:
                j = order[pos + d]
                assert (min(i, j), max(i, j)) in pairs
    for i in range(n):  # each photo's k most similar others
        others = sorted((j for j in range(n) if j != i), key=lambda j: (-sim[i, j], j))[:k]
        assert all((min(i, j), max(i, j)) in pairs for j in others)
    assert len(pairs) <= n * k + n * neighbours


@given(st.integers(2, 25), st.integers(0, 50))
def test_k_at_least_the_photos_less_one_is_exhaustive(n, extra):
    k = n - 1 + extra
    rng = np.random.default_rng(n)
    assert retrieval_pairs(rng.random((n, n)), k, [f"x{i}.jpg" for i in range(n)]) == exhaustive_pairs(n)


def test_auto_picks_retrieval_beyond_the_limit_for_unordered_names():
    config = SfMConfig(exhaustive_max_images=5, progress=False)
    rng = np.random.default_rng(0)
    unordered = [Path(f"{rng.integers(16**8):08x}.jpg") for _ in range(9)]
    unordered += [Path("garden.jpg"), Path("porch.jpg")]
    numbered = [Path(f"frame_{i:04d}.png") for i in range(9)]
    assert choose_matching(unordered[:5], config) == "exhaustive"
    assert choose_matching(unordered, config) == "retrieval"
    assert choose_matching(numbered, config) == "sequential"
    assert choose_matching(numbered, config, ordered=False) == "retrieval"
    assert choose_matching(numbered, SfMConfig(matching="retrieval", progress=False)) == "retrieval"


def test_retrieval_k_below_one_is_refused():
    from ingest.errors import IngestError

    with pytest.raises(IngestError, match="retrieval-k"):
        SfMConfig(retrieval_k=0)


def test_retrieval_sfm_registers_the_procedural_photos(tmp_path):
    from synth.scenes import write_photo_folder

    write_photo_folder(0, tmp_path / "photos", num_photos=8, size=(240, 320))
    config = SfMConfig(progress=False, num_threads=1, matching="retrieval", retrieval_k=3, working_size=160)
    scene, report = ingest_photos(tmp_path / "photos", tmp_path / "scene", config)
    assert report.details["matching"] == "retrieval"
    assert report.details["retrieval"]["k"] == 3
    assert report.details["num_pairs"] < len(exhaustive_pairs(8))
    # these photos register only through the relaxed and wide-baseline passes (exhaustive matching too), where
    # SIFT's rounding on another CPU decides the last photo: 8 of 8 on some machines, 7 on others
    assert len(scene) == report.images_registered >= 7
