"""Refine the principal point in the final bundle adjustment, or not, or with a pull to the centre?

    OMP_NUM_THREADS=1 python benchmarks/bench_principal_point.py [--sets temple_sparse temple_ring] [-o out/pp]

Each calibrated Middlebury set is mapped ONCE (photo ingest, pycolmap, one thread); the model just
before ``ingest.photos._refine_principal_point`` is kept, and every variant's final bundle
adjustment starts from that same model, so the variants differ only in how the principal point is
treated:

- ``centred``: not refined (the image centre COLMAP starts from; today's default below 30 photos)
- ``free``: refined freely (today's default from 30 photos per camera)
- ``pulled``: refined freely, then moved back towards the centre by ``n / (n + N0)`` of its offset
  (``n`` photos of the camera, ``N0`` = 30: a Gaussian prior worth 30 photos, in closed form), then
  the poses re-adjusted with it held (``--n0`` sets N0)

Accuracy against the calibrated cameras: similarity alignment of the centres, median rotation error,
median centre error in % of the ring, and the principal point's distance from the calibrated one.
Prints JSON and a table.
"""

from __future__ import annotations

import argparse
import copy
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pycolmap

import ingest.photos as photos
from ingest.accuracy import pose_accuracy
from ingest.formats.middlebury import read_par

DATA = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data").resolve()
SETS = {"temple_sparse": "middlebury_templeSparseRing", "temple_ring": "middlebury_templeRing"}


def mapped_model(src: Path) -> pycolmap.Reconstruction:
    """SfM of ``src``'s photos; the model as it enters the principal-point step."""
    kept = {}

    def keep(best, config, report):
        kept["rec"] = copy.deepcopy(best)
        return best

    real = photos._refine_principal_point
    photos._refine_principal_point = keep
    try:
        with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            photos.reconstruct(photos.scan_images(src)[0], Path(tmp) / "scene",
                               photos.SfMConfig(progress=False, num_threads=1), source=src)
    finally:
        photos._refine_principal_point = real
    return kept["rec"]


def _ba(rec: pycolmap.Reconstruction, principal_point: bool) -> None:
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = principal_point
    options.print_summary = False
    level = pycolmap.logging.minloglevel
    pycolmap.bundle_adjustment(rec, options)
    pycolmap.logging.minloglevel = level


def variant(rec: pycolmap.Reconstruction, name: str, n0: float) -> pycolmap.Reconstruction:
    out = copy.deepcopy(rec)
    if name == "centred":
        _ba(out, principal_point=False)  # the same final BA, the point held
        return out
    _ba(out, principal_point=True)
    if name == "pulled":
        counts: dict[int, int] = {}
        for image in out.images.values():
            counts[image.camera_id] = counts.get(image.camera_id, 0) + 1
        for cam_id, camera in out.cameras.items():
            keep = counts[cam_id] / (counts[cam_id] + n0)
            cx, cy = camera.width / 2, camera.height / 2
            camera.principal_point_x = cx + keep * (camera.principal_point_x - cx)
            camera.principal_point_y = cy + keep * (camera.principal_point_y - cy)
        _ba(out, principal_point=False)
    return out


def accuracy(rec: pycolmap.Reconstruction, gt: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    names, est, true, pp_err = [], [], [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        name = Path(image.name).name
        if name not in gt:
            continue
        w2c = np.eye(4)
        w2c[:3] = image.cam_from_world().matrix()
        K, w2c_true = gt[name]
        camera = rec.cameras[image.camera_id]
        names.append(name)
        est.append(w2c)
        true.append(w2c_true)
        pp_err.append(float(np.hypot(camera.principal_point_x - K[0, 2], camera.principal_point_y - K[1, 2])))
    acc = pose_accuracy(np.stack(est), np.stack(true)).to_dict()
    camera = next(iter(rec.cameras.values()))
    return {**acc, "registered": len(names), "principal_point_error_px": round(float(np.median(pp_err)), 2),
            "principal_point": [round(camera.principal_point_x, 2), round(camera.principal_point_y, 2)]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--n0", type=float, default=30.0, help="prior weight in photos (default 30)")
    ap.add_argument("-o", "--out", type=Path, default=Path("out/principal_point"))
    args = ap.parse_args(argv)
    rows = []
    for name in args.sets:
        src = DATA / SETS[name]
        if not src.is_dir():
            print(f"{name}: {src} not found, skipped")
            continue
        par = next(src.glob("*_par.txt"))
        gt = {n: (K, w2c) for n, K, w2c in read_par(par)}
        rec = mapped_model(src)
        true_pp = next(iter(gt.values()))[0][:2, 2]
        for v in ("centred", "free", "pulled"):
            row = {"set": name, "photos": len(gt), "variant": v, "true_principal_point": true_pp.round(2).tolist(),
                   **accuracy(variant(rec, v, args.n0), gt)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "principal_point.json").write_text(json.dumps(rows, indent=1))
    print("| set | variant | registered | median rotation (deg) | median centre (% of extent) | pp error (px) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['set']} ({r['photos']}) | {r['variant']} | {r['registered']} | {r['median_rotation_deg']:.3f} | "
              f"{r['median_center_error_pct_of_extent']:.3f} | {r['principal_point_error_px']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
