"""Image retrieval for matching unordered photos: which pairs are worth matching, from the capture itself.

A visual vocabulary is learned from this capture's own SIFT descriptors (k-means, seeded, on a random
sample of RootSIFT descriptors); each photo becomes one VLAD vector (residuals to the nearest word,
intra-normalized per word, signed square root, L2-normalized); photos are compared by cosine
similarity. Each photo is paired with its ``k`` most similar photos and its neighbours in name order
(consecutive shots of a walk usually overlap, whatever the retrieval says). Nothing is downloaded: a
vocabulary trained on the capture fits its textures, and a few hundred photos are enough to train it.

The pairs go through COLMAP's matching and geometric verification like every other pair list
(:func:`ingest.sfm._match`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["RetrievalOptions", "root_sift", "train_vocabulary", "assign_words", "vlad", "global_descriptors",
           "similarity_matrix", "retrieval_pairs", "read_descriptors", "pairs_from_database"]


@dataclass(frozen=True)
class RetrievalOptions:
    """How the vocabulary and the global descriptors are built."""

    num_words: int = 256
    """Vocabulary size (k-means centres); fewer when the sample is small (at least 8 descriptors a word)."""
    sample_size: int = 100_000
    """Descriptors drawn at random (over all photos) to train the vocabulary."""
    iterations: int = 20
    """Lloyd iterations of k-means (it stops earlier once no assignment changes)."""
    name_neighbours: int = 2
    """Each photo is also paired with this many photos either side of it in name order."""


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """``(n, 128)`` SIFT descriptors (COLMAP's uint8 or float) -> RootSIFT, ``(n, 128)`` float32 of unit L2
    norm: L1-normalized then square-rooted, so the Euclidean distance compares them as the Hellinger kernel."""
    x = np.asarray(descriptors, dtype=np.float32)
    x = np.abs(x) / np.maximum(np.abs(x).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(x)


def _nearest(x: np.ndarray, centres: np.ndarray, chunk: int = 16384) -> np.ndarray:
    """Index of the nearest centre of each row of ``x`` ``(n, d)``; ``centres`` ``(k, d)``."""
    half_norms = 0.5 * (centres * centres).sum(axis=1)
    out = np.empty(len(x), dtype=np.int64)
    for s in range(0, len(x), chunk):
        # argmin |x - c|^2 = argmax (x . c - |c|^2 / 2)
        out[s:s + chunk] = np.argmax(x[s:s + chunk] @ centres.T - half_norms, axis=1)
    return out


def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each next centre drawn with probability proportional to the squared distance."""
    centres = np.empty((k, x.shape[1]), dtype=np.float32)
    centres[0] = x[rng.integers(len(x))]
    d2 = ((x - centres[0]) ** 2).sum(axis=1)
    for i in range(1, k):
        total = float(d2.sum())
        j = int(rng.integers(len(x))) if total <= 0 else int(np.searchsorted(np.cumsum(d2), rng.random() * total))
        centres[i] = x[min(j, len(x) - 1)]
        d2 = np.minimum(d2, ((x - centres[i]) ** 2).sum(axis=1))
    return centres


def train_vocabulary(descriptors: Sequence[np.ndarray], seed: int = 0,
                     options: RetrievalOptions = RetrievalOptions()) -> np.ndarray:
    """A vocabulary ``(K, 128)`` float32 from per-photo RootSIFT descriptors ``[(n_i, 128)]``: k-means
    (k-means++ seeding, Lloyd iterations) on ``options.sample_size`` descriptors drawn with ``seed``.
    Empty centres are re-seeded from the farthest sample. The same inputs and seed give the same words."""
    pool = [d for d in descriptors if len(d)]
    if not pool:
        raise ValueError("no descriptors to train a vocabulary on")
    x = np.concatenate(pool).astype(np.float32)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E7]))
    if len(x) > options.sample_size:
        x = x[np.sort(rng.choice(len(x), options.sample_size, replace=False))]
    k = max(1, min(options.num_words, len(x) // 8))
    centres = _kmeans_pp(x, k, rng)
    labels = None
    for _ in range(options.iterations):
        new = _nearest(x, centres)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        empty = counts == 0
        centres = np.where(empty[:, None], centres, sums / np.maximum(counts, 1)[:, None]).astype(np.float32)
        if empty.any():
            d2 = ((x - centres[labels]) ** 2).sum(axis=1)
            far = np.argsort(-d2, kind="stable")[: int(empty.sum())]
            centres[np.flatnonzero(empty)] = x[far]
    return centres


def assign_words(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Nearest word ``(n,)`` of each RootSIFT descriptor ``(n, 128)``."""
    return _nearest(np.asarray(descriptors, dtype=np.float32), vocabulary)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """VLAD ``(K * 128,)`` of one photo's RootSIFT descriptors ``(n, 128)``: per word the sum of the
    residuals to it, each word's block L2-normalized (intra-normalization: bursty textures do not
    dominate), signed square root, then the whole L2-normalized. A photo without descriptors gives zeros."""
    k, d = vocabulary.shape
    if len(descriptors) == 0:
        return np.zeros(k * d, dtype=np.float32)
    x = np.asarray(descriptors, dtype=np.float32)
    words = assign_words(x, vocabulary)
    blocks = np.zeros((k, d), dtype=np.float32)
    np.add.at(blocks, words, x - vocabulary[words])
    norms = np.linalg.norm(blocks, axis=1, keepdims=True)
    blocks = np.where(norms > 0, blocks / np.maximum(norms, 1e-12), 0.0)
    v = (np.sign(blocks) * np.sqrt(np.abs(blocks))).ravel()
    n = float(np.linalg.norm(v))
    return (v / n if n > 0 else v).astype(np.float32)


def global_descriptors(descriptors: Sequence[np.ndarray], seed: int = 0,
                       options: RetrievalOptions = RetrievalOptions()) -> np.ndarray:
    """``(n_photos, K * 128)`` VLAD vectors of the photos' raw SIFT descriptors, with a vocabulary trained on them."""
    rooted = [root_sift(d) if len(d) else np.zeros((0, 128), np.float32) for d in descriptors]
    vocabulary = train_vocabulary(rooted, seed, options)
    return np.stack([vlad(d, vocabulary) for d in rooted])


def similarity_matrix(vectors: np.ndarray) -> np.ndarray:
    """Cosine similarity ``(n, n)`` of the rows of ``vectors`` ``(n, D)`` (zero rows: similarity 0)."""
    v = np.asarray(vectors, dtype=np.float32)
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    v = v / np.where(norms > 0, norms, 1.0)
    return (v @ v.T).astype(np.float64)


def retrieval_pairs(similarity: np.ndarray, k: int, names: Sequence[str] | None = None,
                    name_neighbours: int = 2) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``, sorted and unique: each photo with its ``k`` most similar others (ties by
    index) and with the ``name_neighbours`` photos either side of it in ``names`` order (natural order of
    the names; index order without names). ``k >= n - 1`` gives every pair."""
    sim = np.asarray(similarity, dtype=np.float64)
    n = len(sim)
    if k >= n - 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs: set[tuple[int, int]] = set()
    masked = sim.copy()
    np.fill_diagonal(masked, -np.inf)
    for i in range(n):
        # stable sort on -similarity: equal similarities keep index order
        for j in np.argsort(-masked[i], kind="stable")[:k]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    if names is not None:
        from .names import natural_key

        order = sorted(range(n), key=lambda i: natural_key(Path(names[i])))
    else:
        order = list(range(n))
    for pos, i in enumerate(order):
        for d in range(1, name_neighbours + 1):
            if pos + d < n:
                j = order[pos + d]
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def _descriptor_reader(db: Path, names: Sequence[str]):
    """``(database, read)`` where ``read(i)`` is the ``i``-th named image's SIFT descriptors ``(n_i, 128)``
    (empty when it has none); close the database after use."""
    import pycolmap

    database = pycolmap.Database.open(db)
    ids = {image.name: image.image_id for image in database.read_all_images()}

    def read(i: int) -> np.ndarray:
        image_id = ids.get(names[i])
        if image_id is None or not database.exists_descriptors(image_id):
            return np.zeros((0, 128), np.uint8)
        data = np.asarray(database.read_descriptors(image_id).data)
        return data.reshape(len(data), -1) if data.size else np.zeros((0, 128), np.uint8)

    return database, read


def read_descriptors(db: Path, names: Sequence[str]) -> list[np.ndarray]:
    """Each named image's SIFT descriptors ``(n_i, 128)`` from the COLMAP database (empty when it has none)."""
    database, read = _descriptor_reader(db, names)
    try:
        return [read(i) for i in range(len(names))]
    finally:
        database.close()


def pairs_from_database(db: Path, names: Sequence[str], k: int, seed: int = 0,
                        options: RetrievalOptions = RetrievalOptions()) -> tuple[list[tuple[int, int]], dict]:
    """Retrieval pairs over ``names`` (indices into it) from the descriptors in ``db``, and what was built
    (``{"words", "k", "name_neighbours"}``) for the report.

    The descriptors are read twice, one image at a time, so memory holds a sample and the VLAD vectors
    rather than every descriptor of the capture: first a seeded share of each image's descriptors for
    the vocabulary, then each image's VLAD vector.
    """
    n = len(names)
    built = {"words": 0, "k": k, "name_neighbours": options.name_neighbours}
    if k >= n - 1:
        return retrieval_pairs(np.zeros((n, n)), k), built
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5A3]))
    share = -(-options.sample_size // n)  # per image, so the sample spans the whole capture
    database, read = _descriptor_reader(db, names)
    try:
        sample = []
        for i in range(n):
            d = read(i)
            if len(d) > share:
                d = d[np.sort(rng.choice(len(d), share, replace=False))]
            sample.append(root_sift(d) if len(d) else np.zeros((0, 128), np.float32))
        if not any(len(d) for d in sample):  # no features anywhere: name order is all there is
            vectors = np.zeros((n, 1))
        else:
            vocabulary = train_vocabulary(sample, seed, options)
            del sample
            vectors = np.stack([vlad(root_sift(d) if len(d) else np.zeros((0, 128), np.float32), vocabulary)
                                for d in (read(i) for i in range(n))])
            built["words"] = len(vocabulary)
    finally:
        database.close()
    return retrieval_pairs(similarity_matrix(vectors), k, names, options.name_neighbours), built
