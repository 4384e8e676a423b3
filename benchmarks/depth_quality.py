#!/usr/bin/env python3
"""Depth quality of the shipped backbone on Middlebury templeRing, against SfM points.

The temple photos are reconstructed with the project's own pycolmap ingest (cached in
``OUT/temple_sfm``). For neighbour context pairs, the model's predicted full-resolution context
depth (normalized frame x the normalization scale = the scene's world units) is compared with the
depth of the SfM points each view observes (track points, so occluded points are not counted):

- ``sfm cameras``: the Scene posed by SfM, points in the same frame (the product path);
- ``gt cameras``: the calibrated Middlebury cameras, with the SfM points mapped into their world by
  the Umeyama similarity that aligns the SfM camera centres to the true ones.

Reports the median relative error |d_pred - d_sfm| / d_sfm and the share of points within 5 % and
10 %, next to a trivial reference (every pixel at the view's median SfM depth), and the median
absolute error over the median absolute deviation of the SfM depths ("err/relief": below 1 the
prediction resolves the object's relief better than a flat plane would), so the numbers say what
the backbone adds: the temple is small against its distance, so relative errors alone flatter.
Writes ``depth_quality.json`` and ``depth_<pair>.png`` (image | predicted
depth | relative error at the SfM points), prints a table.

    .venv/bin/python benchmarks/depth_quality.py -o out/depth_quality [--pairs 6] [--size 256]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from ingest import ingest_any
from ingest.photos import ingest_photos
from pointweave.atomic import atomic_file
from pointweave.images import save_image
from pointweave.poses import centres
from pointweave.pretrained import load_model
from pointweave.scene import Scene
from pointweave.views import fit_intrinsics, prepare_views

REPO = Path(__file__).resolve().parents[1]

TEMPLE = REPO / ".." / "shared" / "data" / "middlebury_templeRing"


def _scene(folder: Path, build) -> Scene:
    if (folder / "scene.json").is_file():
        return Scene.load(folder)
    return build(folder)


def observed_points(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Image file stem -> ``(P, 3)`` world positions of the SfM points that image observes."""
    out = {}
    for image in rec.images.values():
        xyz = [rec.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()]
        out[Path(image.name).stem] = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return out


def compare(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray, points: np.ndarray) -> dict:
    """Predicted z-depth ``(H, W)`` vs the z of ``points`` ``(P, 3)`` in a camera (K, w2c)."""
    H, W = depth.shape
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-9
    uv = cam[front] @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    z = z[front]
    u, v = np.round(uv[:, 0] - 0.5).astype(int), np.round(uv[:, 1] - 0.5).astype(int)  # pixel centres at +0.5
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[inside], v[inside], z[inside]
    pred = depth[v, u]
    rel = np.abs(pred - z) / z
    ref = np.abs(np.median(z) - z) / z
    # error against the scene's own depth relief: < 1 means the prediction beats a flat plane
    spread = float(np.median(np.abs(z - np.median(z))))
    return {"points": int(len(z)), "median_rel": float(np.median(rel)), "within_5pct": float(np.mean(rel < 0.05)),
            "within_10pct": float(np.mean(rel < 0.10)), "median_plane_rel": float(np.median(ref)),
            "error_over_relief": float(np.median(np.abs(pred - z)) / max(spread, 1e-12)),
            "median_ratio": float(np.median(pred / z)),  # a global bias (wrong scale) shows here
            "_uv": np.stack([u, v], 1), "_rel": rel}


def _colour_depth(depth: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(depth, [2, 98])
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1] / 255.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--out", default="out/depth_quality")
    parser.add_argument("--pairs", type=int, default=6, help="neighbour context pairs spread over the ring")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    if not TEMPLE.is_dir():
        sys.exit(f"depth_quality: {TEMPLE} not found (needs ../shared/data)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sfm_scene = _scene(out / "temple_sfm", lambda f: ingest_photos(TEMPLE, f)[0])
    gt_scene = _scene(out / "temple_gt", lambda f: ingest_any(TEMPLE, f)[0])
    rec = pycolmap.Reconstruction(str(out / "temple_sfm" / "sparse"))
    observed = observed_points(rec)

    # SfM world -> GT world, from the camera centres of the views both scenes have.
    gt_by_stem = {Path(v.image).stem: v for v in gt_scene.views}
    common = [v for v in sfm_scene.views if Path(v.image).stem in gt_by_stem]
    sim = pycolmap.estimate_sim3d(centres(np.stack([v.w2c for v in common])),
                                  centres(np.stack([gt_by_stem[Path(v.image).stem].w2c for v in common])))
    to_gt = np.asarray(sim.matrix())

    model, info = load_model(checkpoint=args.checkpoint)
    size = (args.size, args.size)
    n = len(sfm_scene)
    firsts = sorted({int(round(x)) for x in np.linspace(0, n - 3, args.pairs)})
    results = {"sfm cameras": [], "gt cameras": []}
    with torch.inference_mode():
        for first in firsts:
            for label, scene in (("sfm cameras", sfm_scene), ("gt cameras", gt_scene)):
                stems = [Path(sfm_scene.views[i].image).stem for i in (first, first + 2)]
                idx = [next(j for j, v in enumerate(scene.views) if Path(v.image).stem == s) for s in stems]
                ctx, _, norm = prepare_views(scene, idx, size=size)
                depth = (model.encode(ctx).depths[0] * norm.scale).numpy()  # (V, H, W) world units
                for v_i, (view_idx, stem) in enumerate(zip(idx, stems, strict=True)):
                    view = scene.views[view_idx]
                    K = fit_intrinsics(view.K, view.height, view.width, *size)
                    pts = observed.get(stem, np.zeros((0, 3)))
                    if label == "gt cameras":
                        pts = pts @ to_gt[:3, :3].T + to_gt[:3, 3]
                    r = compare(depth[v_i], K, view.w2c, pts)
                    if label == "sfm cameras" and v_i == 0:
                        err = np.zeros((*size, 3))
                        for (u, v), e in zip(r["_uv"], r["_rel"], strict=True):
                            err[max(0, v - 1):v + 2, max(0, u - 1):u + 2] = (min(1, e / 0.2), 1 - min(1, e / 0.2), 0)
                        img = ctx.images[0, 0].permute(1, 2, 0).numpy()
                        with atomic_file(out / f"depth_{stem}.png", overwrite=True) as tmp:
                            save_image(tmp, np.concatenate([img, _colour_depth(depth[0]), err], axis=1))
                    results[label].append({"view": stem, "pair_first": stems[0],
                                           **{k: v for k, v in r.items() if not k.startswith("_")}})
    summary = {}
    for label, rows in results.items():
        summary[label] = {k: float(np.median([r[k] for r in rows])) for k in
                          ("median_rel", "within_5pct", "within_10pct", "median_plane_rel", "error_over_relief",
                           "median_ratio")}
        summary[label]["views"] = len(rows)
        summary[label]["points"] = int(sum(r["points"] for r in rows))
    payload = {"checkpoint": info.checkpoint, "trained": info.trained, "size": size, "summary": summary,
               "per_view": results, "sim_scale_sfm_to_gt": float(sim.scale)}
    with atomic_file(out / "depth_quality.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(payload, indent=1))
    print(json.dumps(summary, indent=1))
    print(f"\n{'cameras':<12} {'views':>5} {'points':>7} {'median rel':>10} {'<5%':>6} {'<10%':>6} {'plane ref':>9} "
          f"{'err/relief':>10}")
    for label, s in summary.items():
        print(f"{label:<12} {s['views']:>5} {s['points']:>7} {s['median_rel']:>10.3f} {s['within_5pct']:>6.2f} "
              f"{s['within_10pct']:>6.2f} {s['median_plane_rel']:>9.3f} {s['error_over_relief']:>10.2f}")


if __name__ == "__main__":
    main()
