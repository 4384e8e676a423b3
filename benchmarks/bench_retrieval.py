"""Retrieval matching against exhaustive matching on one photo folder, from one SIFT extraction.

    OMP_NUM_THREADS=1 python benchmarks/bench_retrieval.py FOLDER --work DIR [--k 5 10 20 30 40]
        [--map-k 20] [--min-inliers 15]

1. the photos are prepared and their SIFT features extracted as ``pointweave ingest`` does (one thread);
2. retrieval pairs for every ``--k`` (:mod:`ingest.retrieval`; the seconds of the vocabulary, VLAD and ranking);
3. every pair is matched and verified through the same pair lists as the ingest (pairs per second);
4. recall: of the verified pairs with at least ``--min-inliers`` inliers, the fraction in each k's pairs,
   and the fraction of photos whose strongest verified partner is among its pairs;
5. incremental mapping as the ingest maps (default, relaxed, and the wide-baseline rules) on the
   exhaustive matches; for each ``--map-k`` the same matched database with the pairs outside that k's
   list deleted is mapped too (default then relaxed): registered photos and mapping seconds.

Writes ``DIR/retrieval.json`` and the exhaustive model to ``DIR/sparse_exhaustive`` (read by
``benchmarks/video_coverage.py`` for view angles). ``DIR`` must be outside the repository.

    OMP_NUM_THREADS=1 python benchmarks/bench_retrieval.py FOLDER --work DIR --ingest retrieval [exhaustive]
        [--retrieval-k 20]

runs the whole photo ingest instead (``pointweave ingest FOLDER -o DIR/scene_MODE --matching MODE``, one
thread), one mode after the other: wall seconds, seconds per stage, pairs, verified pairs, registered
photos and models, into ``DIR/ingest_MODE.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import pycolmap

import ingest.sfm as sfm
import ingest.sfm_prepare as sfm_prepare
from ingest.names import natural_sorted
from ingest.photos import SfMConfig, scan_images
from ingest.report import IngestReport
from ingest.retrieval import pairs_from_database


def _inlier_pairs(db: Path, names: list[str]) -> dict[tuple[int, int], int]:
    """``{(i, j): inliers}`` (indices into ``names``, i < j) of every verified pair in ``db``."""
    database = pycolmap.Database.open(db)
    try:
        index = {im.image_id: names.index(im.name) for im in database.read_all_images()}
        pair_ids, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    out = {}
    for pid, n in zip(pair_ids, inliers, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        i, j = sorted((index[a], index[b]))
        out[(i, j)] = int(n)
    return out


def _keep_only(db: Path, names: list[str], keep: set[tuple[int, int]]) -> None:
    database = pycolmap.Database.open(db)
    try:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                if (i, j) not in keep:
                    database.delete_matches(ids[names[i]], ids[names[j]])
                    database.delete_two_view_geometry(ids[names[i]], ids[names[j]])
    finally:
        database.close()


def _recall(pairs: list[tuple[int, int]], verified: dict[tuple[int, int], int], n: int, min_inliers: int) -> dict:
    strong = {p for p, m in verified.items() if m >= min_inliers}
    chosen = set(pairs)
    best: dict[int, tuple[int, tuple[int, int]]] = {}
    for p, m in verified.items():
        for i in p:
            if m >= min_inliers and (i not in best or m > best[i][0]):
                best[i] = (m, p)
    return {"pairs": len(pairs), "strong_pairs_found": len(strong & chosen), "strong_pairs": len(strong),
            "recall": len(strong & chosen) / max(1, len(strong)),
            "best_partner_recall": sum(1 for _, p in best.values() if p in chosen) / max(1, len(best)),
            "inliers_found": int(sum(verified.get(p, 0) for p in chosen)),
            "inliers_all": int(sum(verified.values()))}


def ingest_modes(folder: Path, work: Path, modes: list[str], k: int) -> int:
    import warnings

    from ingest.photos import ingest_photos

    work.mkdir(parents=True, exist_ok=True)
    for mode in modes:
        config = SfMConfig(progress=False, num_threads=1, seed=0, matching=mode, retrieval_k=k)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scene, report = ingest_photos(folder, work / f"scene_{mode}", config, overwrite=True)
        d = report.details
        row = {"folder": str(folder), "mode": mode, "matching": d.get("matching"), "retrieval": d.get("retrieval"),
               "photos": report.images_found, "registered": len(scene), "wall_s": time.perf_counter() - t0,
               "stage_seconds": report.stage_seconds, "num_pairs": d.get("num_pairs"),
               "num_verified_pairs": d.get("num_verified_pairs"), "mapping_attempts": d.get("mapping_attempts"),
               "wide_num_pairs": d.get("wide_num_pairs"),
               "warnings": [str(w.message) for w in caught if "skipped" not in str(w.message)]}
        (work / f"ingest_{mode}.json").write_text(json.dumps(row, indent=1))
        print(json.dumps(row), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--work", type=Path, required=True, help="working folder (outside the repository)")
    ap.add_argument("--k", type=int, nargs="+", default=[5, 10, 20, 30, 40])
    ap.add_argument("--map-k", type=int, nargs="*", default=[20])
    ap.add_argument("--min-inliers", type=int, default=15)
    ap.add_argument("--ingest", nargs="+", default=None, choices=("retrieval", "exhaustive", "auto"))
    ap.add_argument("--retrieval-k", type=int, default=SfMConfig().retrieval_k)
    args = ap.parse_args(argv)
    if args.ingest:
        return ingest_modes(args.folder, args.work, args.ingest, args.retrieval_k)
    pycolmap.logging.minloglevel = 3
    work = args.work
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    config = SfMConfig(progress=False, num_threads=1, seed=0)
    paths = natural_sorted(scan_images(args.folder)[0])
    report = IngestReport(source=str(args.folder), format="photos")
    result: dict = {"folder": str(args.folder), "photos": len(paths), "threads": 1}
    t0 = time.perf_counter()
    prepared = sfm_prepare._prepare(paths, work / "images", config, report)
    names = [p.rel for p in prepared]
    features = work / "features.db"
    sfm._extract(features, work / "images", prepared, config, report)
    result["extract_s"] = time.perf_counter() - t0

    retrieval = {}
    for k in args.k:
        t0 = time.perf_counter()
        pairs, built = pairs_from_database(features, names, k, config.seed)
        retrieval[k] = pairs
        result.setdefault("retrieval", {})[str(k)] = {"pairs": len(pairs), "seconds": time.perf_counter() - t0,
                                                      **built}
        print(f"k={k}: {len(pairs)} pairs in {time.perf_counter() - t0:.1f} s", flush=True)

    db = work / "exhaustive.db"
    shutil.copy2(features, db)
    t0 = time.perf_counter()
    sfm._match(db, work, prepared, "exhaustive", config, report)
    match_s = time.perf_counter() - t0
    verified = _inlier_pairs(db, names)
    n_pairs = len(prepared) * (len(prepared) - 1) // 2
    result["exhaustive"] = {"pairs": n_pairs, "match_s": match_s, "pairs_per_s": n_pairs / match_s,
                            "verified_pairs": sum(1 for m in verified.values() if m > 0)}
    print(f"exhaustive: {n_pairs} pairs in {match_s:.0f} s ({n_pairs / match_s:.1f} pairs/s)", flush=True)
    for k, pairs in retrieval.items():
        result["retrieval"][str(k)].update(_recall(pairs, verified, len(prepared), args.min_inliers))
        print(f"k={k}: recall {result['retrieval'][str(k)]['recall']:.3f}", flush=True)
    (work / "retrieval.json").write_text(json.dumps(result, indent=1))

    matched = work / "matched.db"
    shutil.copy2(db, matched)
    t0 = time.perf_counter()
    best = sfm.map_with_retries(db, features, work / "images", work, prepared, "exhaustive", config, report)
    registered = 0 if best is None else best.num_reg_images()
    result["exhaustive"].update({"map_s": time.perf_counter() - t0, "registered": registered,
                                 "mapping_attempts": report.details.get("mapping_attempts")})
    if best is not None:
        (work / "sparse_exhaustive").mkdir()
        best.write(work / "sparse_exhaustive")
    print(f"exhaustive: {registered}/{len(prepared)} registered", flush=True)
    (work / "retrieval.json").write_text(json.dumps(result, indent=1))

    for k in args.map_k:
        pairs = retrieval.get(k) or pairs_from_database(features, names, k, config.seed)[0]
        pruned = work / f"retrieval_{k}.db"
        shutil.copy2(matched, pruned)
        _keep_only(pruned, names, set(pairs))
        sub = IngestReport(source=str(args.folder), format="photos")
        maps = work / f"maps_k{k}"
        maps.mkdir()
        t0 = time.perf_counter()
        best = sfm._map(pruned, work / "images", maps, len(prepared), config, sub)
        registered = 0 if best is None else best.num_reg_images()
        result["retrieval"].setdefault(str(k), {}).update({
            "map_s": time.perf_counter() - t0, "registered": registered,
            "match_s_estimate": len(pairs) / result["exhaustive"]["pairs_per_s"]})
        print(f"k={k}: {registered}/{len(prepared)} registered from the exhaustive matches of its pairs", flush=True)
        (work / "retrieval.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
