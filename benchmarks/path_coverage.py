"""Coverage of ``--trajectory auto``: how far its frames stray from the photos, per capture.

    python benchmarks/path_coverage.py SCENE_OR_DATASET [...] [-o out/coverage] [--frames 120] [--arcs]

Each input is a Scene folder or any folder ``pointweave ingest`` takes (ingested into a temporary
folder first). ``--arcs`` adds synthetic captures on arcs of 90°, 180° and 360° (24 cameras looking
at the centre, a little height and radius jitter). For each capture it prints and writes
(``coverage.json``, ``coverage.md``, ``<name>_support.png``) the kind ``auto`` chose, and its p95
distance to the nearest photo in capture spacings and p95 viewing-direction difference, next to the
previous ``auto`` (layout classification → orbit / spiral / interpolation) for comparison.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import torch

from pipelines.render.auto_path import auto_path
from pipelines.render.support import MAX_ANGLE_DEG, MAX_SPACINGS, capture_geometry, frame_support, save_support_png
from pipelines.render.trajectories import auto_trajectory
from pointweave.poses import look_at_w2c, world_up


def synthetic_arc(degrees: float, n: int = 24, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` cameras on an arc of ``degrees`` round the origin (radius 4 ± 3 %, height 1 ± 0.1)."""
    rng = np.random.default_rng(seed)
    end = math.radians(degrees) * (1 - 1 / n if degrees >= 360 else 1)
    theta = np.linspace(0.0, end, n)
    r = 4.0 * (1 + 0.03 * rng.standard_normal(n))
    eyes = np.stack([r * np.cos(theta), 1.0 + 0.1 * rng.standard_normal(n), r * np.sin(theta)], -1)
    w2c = torch.from_numpy(look_at_w2c(eyes, np.zeros_like(eyes), np.array([0.0, -1.0, 0.0])))  # world y down
    K = torch.tensor([[200.0, 0, 128], [0, 200.0, 128], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    return w2c, K


def scene_cameras(source: str) -> tuple[torch.Tensor, torch.Tensor]:
    from pointweave.scene import SCENE_FILE, Scene

    path = Path(source)
    if not (path / SCENE_FILE).is_file():
        from ingest import ingest_any
        from ingest.photos import SfMConfig

        tmp = Path(tempfile.mkdtemp(prefix="coverage_"))
        scene, _ = ingest_any(path, tmp / "scene", sfm=SfMConfig(progress=False), overwrite=True)
    else:
        scene = Scene.load(path, check_images=False)
    return torch.from_numpy(scene.w2c_array()), torch.from_numpy(scene.K_array())


def measure(name: str, w2c: torch.Tensor, K: torch.Tensor, frames: int, out: Path) -> dict:
    capture = capture_geometry(w2c)
    new_w2c, _, kind, support = auto_path(w2c, K, frames)
    old_w2c, _, old_kind = auto_trajectory(w2c, K, frames)
    old = frame_support(old_w2c, capture)
    save_support_png(out / f"{name}_support.png", capture, new_w2c, support, up=world_up(w2c))
    return {"capture": name, "cameras": len(w2c), "auto": kind, "p95_spacings": support.p95_distance_spacings,
            "p95_angle_deg": support.p95_angle_deg, "supported": support.supported, "before": old_kind,
            "before_p95_spacings": old.p95_distance_spacings, "before_p95_angle_deg": old.p95_angle_deg}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="*")
    ap.add_argument("-o", "--out", default="out/coverage")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--arcs", action="store_true", help="add synthetic arcs of 90, 180 and 360 degrees")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for source in args.inputs:
        w2c, K = scene_cameras(source)
        rows.append(measure(Path(source).name, w2c, K, args.frames, out))
    if args.arcs:
        for deg in (90, 180, 360):
            rows.append(measure(f"arc{deg}", *synthetic_arc(deg), args.frames, out))
    (out / "coverage.json").write_text(json.dumps(rows, indent=1))
    head = (f"| capture | cameras | auto | p95 spacings (<= {MAX_SPACINGS:g}) | p95 angle (<= {MAX_ANGLE_DEG:g}°) | "
            "before: auto | p95 spacings | p95 angle |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(f"| {r['capture']} | {r['cameras']} | {r['auto']} | {r['p95_spacings']:.2f} | "
                     f"{r['p95_angle_deg']:.1f} | {r['before']} | {r['before_p95_spacings']:.2f} | "
                     f"{r['before_p95_angle_deg']:.1f} |")
    table = "\n".join(lines)
    (out / "coverage.md").write_text(table + "\n")
    print(table)
    print(json.dumps(rows))
    return 0 if all(r["supported"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
