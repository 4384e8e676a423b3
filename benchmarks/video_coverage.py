"""Frames kept from a video by coverage against the old even selection, and how far apart they are.

    OMP_NUM_THREADS=1 python benchmarks/video_coverage.py PHOTO_FOLDER --work DIR [--model SPARSE]
        [--names NAMES.json] [--steps 0.05 0.1 0.2] [--even 60] [--ingest] [--eval]

The photos of ``PHOTO_FOLDER``, sorted by name (a capture walked in order), are written one per frame
into ``DIR/clip.mp4`` (H.264, 10 fps, at most 1024 px). The frames are scored once, then selected
with ``frame_selection="coverage"`` at each ``--steps`` and with ``"even"`` at ``--max-frames``
``--even``. For each selection: frames kept, frames the motion asked for, and the angle
(:func:`pointweave.capture_gaps.pair_angle`: the angle the two camera centres subtend at what they look
at) between consecutive kept frames, from the poses of the COLMAP model ``SPARSE`` (a model of the same
photos, e.g. ``DIR/sparse_exhaustive`` of ``benchmarks/bench_retrieval.py``; ``--names`` maps its image
names to the photo names when that run used renamed copies; without ``--model`` the angles come only from
the ingested Scenes). ``--ingest`` also ingests the clip with each selection (default step) and reports
registered frames, seconds and the mean angle between consecutive frames from that Scene's own poses;
``--eval`` then runs ``pointweave eval`` on each Scene (built-in index, ``--eval-gap`` 2: frames i and i+2 as
context, i+1 the target; ``--eval-entries`` 10) and reports the model's and the nearest view's PSNR, SSIM and
edge scores. Writes ``DIR/video_coverage.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
import pycolmap

from ingest.names import natural_sorted
from ingest.photos import SfMConfig, scan_images
from ingest.video import VideoConfig, ingest_video, score_frames, select_frames
from pointweave.capture_gaps import pair_angle, scene_depths
from pointweave.scene import Scene


def write_clip(photos: list[Path], path: Path, long_side: int = 1024, fps: int = 10) -> None:
    first = cv2.imread(str(photos[0]))
    h, w = first.shape[:2]
    s = min(1.0, long_side / max(h, w))
    size = (int(round(w * s / 16)) * 16, int(round(h * s / 16)) * 16)
    writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps, codec="libx264", output_params=["-crf", "16"],
                                         macro_block_size=16)
    writer.send(None)
    for p in photos:
        bgr = cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA)
        writer.send(np.ascontiguousarray(bgr[..., ::-1]))
    writer.close()


def model_poses(sparse: Path, names: dict[str, str] | None) -> dict[str, tuple[np.ndarray, float]]:
    """``{photo file name: (w2c (4, 4), median z-depth of its points)}`` of a COLMAP model; ``names`` maps the
    model's image names (matched by stem: the ingest's working copies may be PNG) to the photo names."""
    rec = pycolmap.Reconstruction(str(sparse))
    out = {}
    for image in rec.images.values():
        w2c = np.eye(4)
        w2c[:3] = image.cam_from_world().matrix()
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()])
        depth = float(np.median((xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2])) if len(xyz) else float("nan")
        stem = Path(image.name).stem
        by_stem = {Path(k).stem: v for k, v in (names or {}).items()}
        out[Path(by_stem[stem]).name if stem in by_stem else Path(image.name).name] = (w2c, depth)
    return out


def neighbour_angles(kept_photos: list[str], poses: dict) -> list[float]:
    by_stem = {Path(n).stem: v for n, v in poses.items()}
    posed = [by_stem[Path(n).stem] for n in kept_photos if Path(n).stem in by_stem]
    if len(posed) < 2:
        return []
    w2c = np.stack([p[0] for p in posed])
    depths = np.array([p[1] for p in posed])
    return [pair_angle(w2c, depths, i, i + 1) for i in range(len(posed) - 1)]


def scene_neighbour_angles(folder: Path) -> list[float]:
    """Angles between consecutive views (capture order) of the Scene in ``folder``, from its own poses."""
    scene = Scene.load(folder, check_images=False)
    w2c = np.stack([np.asarray(v.w2c, dtype=np.float64) for v in scene.views])
    depths, _ = scene_depths(scene)
    return [pair_angle(w2c, depths, i, i + 1) for i in range(len(scene) - 1)]


def eval_scene(folder: Path, out: Path, gap: int, entries: int) -> dict:
    """``pointweave eval`` of the Scene in ``folder`` (model and nearest view): their mean metrics."""
    command = [sys.executable, "-m", "pipelines.cli.entry", "eval", str(folder), "-o", str(out), "--overwrite",
               "--gap", str(gap), "--max-entries", str(entries), "--methods", "model", "nearest", "--quiet"]
    subprocess.run(command, check=True)
    summary = json.loads((out / "summary.json").read_text())
    return summary.get("methods", summary)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--names", type=Path, default=None)
    ap.add_argument("--steps", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    ap.add_argument("--even", type=int, default=60)
    ap.add_argument("--ingest", action="store_true")
    ap.add_argument("--eval", action="store_true", help="also pointweave eval each ingested Scene (implies --ingest)")
    ap.add_argument("--eval-gap", type=int, default=2)
    ap.add_argument("--eval-entries", type=int, default=10)
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    photos = natural_sorted(scan_images(args.folder)[0])
    clip = args.work / "clip.mp4"
    write_clip(photos, clip)
    names = json.loads(args.names.read_text()) if args.names else None
    poses = model_poses(args.model, names) if args.model else {}
    scores = score_frames(clip, VideoConfig(), progress=False)
    result: dict = {"folder": str(args.folder), "frames": len(scores), "posed_photos": len(poses), "selections": []}
    configs = [("coverage", VideoConfig(coverage_step=s)) for s in args.steps]
    configs.append(("even", VideoConfig(frame_selection="even", max_frames=args.even)))
    for label, config in configs:
        t0 = time.perf_counter()
        kept, counts = select_frames(scores, config)
        seconds = time.perf_counter() - t0
        angles = neighbour_angles([photos[i].name for i in kept], poses)
        row = {"selection": label, "step": config.coverage_step if label == "coverage" else None,
               "max_frames": config.max_frames, "kept": len(kept), "counts": counts, "select_s": seconds,
               "mean_neighbour_angle": float(np.mean(angles)) if angles else None,
               "median_neighbour_angle": float(np.median(angles)) if angles else None,
               "max_neighbour_angle": float(np.max(angles)) if angles else None}
        result["selections"].append(row)
        print(json.dumps(row), flush=True)
    if args.ingest or args.eval:
        sfm = SfMConfig(progress=False, num_threads=1, seed=0)
        for label, config in (("coverage", VideoConfig()),
                              ("even", VideoConfig(frame_selection="even", max_frames=args.even))):
            t0 = time.perf_counter()
            scene, report = ingest_video(clip, args.work / f"scene_{label}", replace(config), sfm, overwrite=True)
            angles = scene_neighbour_angles(args.work / f"scene_{label}")
            row = {"frames_kept": report.images_found, "registered": report.images_registered,
                   "seconds": time.perf_counter() - t0, "stages": report.stage_seconds,
                   "scene_mean_neighbour_angle": float(np.mean(angles)) if angles else None,
                   "scene_median_neighbour_angle": float(np.median(angles)) if angles else None}
            if args.eval:
                row["eval"] = eval_scene(args.work / f"scene_{label}", args.work / f"eval_{label}",
                                         args.eval_gap, args.eval_entries)
            result.setdefault("ingest", {})[label] = row
            print(label, result["ingest"][label], flush=True)
    (args.work / "video_coverage.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
