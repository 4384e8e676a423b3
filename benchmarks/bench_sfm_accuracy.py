"""SfM pose accuracy and time per stage of `pointweave ingest` on the real photo sets.

Runs photo-folder ingest (pycolmap, CPU) on middlebury_templeRing and templeSparseRing (against the
calibrated cameras: Umeyama similarity alignment of the centres, then median rotation error and
median centre error as a fraction of the camera-ring diameter), templeRing again with the known
intrinsics, and sacre_coeur (unordered Flickr photos: registration count). Prints JSON, then a table.

    .venv/bin/python benchmarks/bench_sfm_accuracy.py [--sets temple_ring,temple_sparse,...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from ingest.accuracy import pose_accuracy
from ingest.convert import w2c_from_c2w_opengl
from ingest.formats.middlebury import read_par
from ingest.photos import SfMConfig, ingest_photos, reconstruct, scan_images

REPO = Path(__file__).resolve().parents[1]

DATA = (REPO / ".." / "shared" / "data").resolve()
SETS = {
    "temple_ring": ("middlebury_templeRing", False),
    "temple_ring_known_K": ("middlebury_templeRing", True),
    "temple_sparse": ("middlebury_templeSparseRing", False),
    "sacre_coeur": ("sacre_coeur/mapping", False),
    # Not in the default list (several minutes on 2 cores): 67 portrait phone frames, >60 numbered
    # images so auto matching goes sequential; compared with the poses in its transforms.json.
    "fox": ("fox/images", False),
}
DEFAULT_SETS = ("temple_ring", "temple_ring_known_K", "temple_sparse", "sacre_coeur")


def reference_poses(name: str, src: Path) -> dict[str, np.ndarray] | None:
    """Ground-truth (Middlebury calibration) or reference (fox transforms.json) w2c by image name."""
    par = next(src.glob("*_par.txt"), None)
    if par is not None:
        return {n: w2c for n, _, w2c in read_par(par)}
    if name == "fox":
        meta = json.loads((src.parent / "transforms.json").read_text())
        return {Path(f["file_path"]).name: w2c_from_c2w_opengl(f["transform_matrix"]) for f in meta["frames"]}
    return None


def run(name: str, progress: bool) -> dict:
    folder, known = SETS[name]
    src = DATA / folder
    if not src.exists():
        return {"set": name, "skipped": f"{src} not found"}
    par = next(src.glob("*_par.txt"), None)
    config = SfMConfig(progress=progress)
    if known:
        K = read_par(par)[0][1]
        config = SfMConfig(progress=progress, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        if par is not None:
            scene, report = reconstruct(scan_images(src)[0], Path(tmp) / "scene", config, source=src)
        else:
            scene, report = ingest_photos(src, Path(tmp) / "scene", config)
        wall = time.perf_counter() - start
        out = {"set": name, "images": report.images_found, "registered": report.images_registered,
               "mean_reprojection_error_px": report.mean_reprojection_error_px, "points": report.num_points,
               "stage_seconds": report.stage_seconds, "wall_seconds": round(wall, 2),
               "mapping_attempts": report.details.get("mapping_attempts"), "matching": report.details.get("matching"),
               "camera": report.details.get("cameras", [{}])[0]}
        gt = reference_poses(name, src)
        if gt is not None:
            acc = pose_accuracy(scene.w2c_array(), np.stack([gt[v.name] for v in scene.views]))
            out["accuracy"] = acc.to_dict()
            out["reference"] = "calibrated cameras" if par is not None else "transforms.json (COLMAP-derived)"
            out["pass"] = bool(acc.median_rotation_deg < 1.0 and acc.median_center_pct < 2.0
                               and report.images_registered == report.images_found)
        else:
            out["pass"] = report.images_registered >= 8
    return out


def table(results: list[dict]) -> str:
    head = (f"{'set':<22}{'reg':>7}{'rot° med':>10}{'ctr % med':>10}{'reproj':>8}{'points':>8}"
            f"{'load':>7}{'extract':>8}{'match':>7}{'map':>6}{'undist':>7}{'write':>6}{'total s':>8}  pass")
    lines = [head, "-" * len(head)]
    for r in results:
        if "skipped" in r:
            lines.append(f"{r['set']:<22}skipped: {r['skipped']}")
            continue
        acc = r.get("accuracy", {})
        st = r["stage_seconds"]
        rot = f"{acc['median_rotation_deg']:.3f}" if acc else "-"
        ctr = f"{acc['median_center_error_pct_of_extent']:.3f}" if acc else "-"
        lines.append(f"{r['set']:<22}{r['registered']:>3}/{r['images']:<3}{rot:>10}{ctr:>10}"
                     f"{r['mean_reprojection_error_px']:>8.3f}{r['points']:>8}"
                     + "".join(f"{st.get(k, 0):>{w}.1f}" for k, w in
                               (("load", 7), ("extract", 8), ("match", 7), ("map", 6), ("undistort", 7),
                                ("write", 6)))
                     + f"{sum(st.values()):>8.1f}  {'yes' if r['pass'] else 'NO'}")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default=",".join(DEFAULT_SETS), help=f"comma list of {', '.join(SETS)}")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--progress", action="store_true")
    args = parser.parse_args()
    results = [run(name.strip(), args.progress) for name in args.sets.split(",") if name.strip()]
    text = json.dumps(results, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    print(table(results))
    return 0 if all(r.get("pass", True) for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
