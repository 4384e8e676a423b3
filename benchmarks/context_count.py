"""Context for wide gaps: 2, 3 and 4 context views per target, and the pair that brackets it.

    python benchmarks/context_count.py SCENE [SCENE ...] [-o out/context_count] [--entries 8] [--size 256x256]
        [--refine LEVEL] [--agreement TOL|off]

For ``--entries`` targets spread over each Scene, every variant renders the same target photo from the
other photos (never the target itself):

- ``nearest2``: the 2 photos nearest by camera centre (``pointweave eval``'s neighbour pairs);
- ``bracket2``: the nearest photo on each side of the target (left and right in the target camera's x), so
  the target lies between its two context views; the nearest two when one side is empty;
- ``nearest3`` / ``nearest4``: the 3 / 4 nearest photos (the backbone is multi-view; retrieval reads the
  first and the last).

Writes ``context_count.json`` and ``context_count.md`` (per scene and variant: PSNR, SSIM, edge precision and
recall, the mean angle from the target to its nearest context view).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]

VARIANTS = ("nearest2", "bracket2", "nearest3", "nearest4")


def camera_frames(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera centres ``(N, 3)``, right axes ``(N, 3)`` and optical axes ``(N, 3)`` (world, OpenCV cameras)."""
    c2w = np.linalg.inv(np.stack([v.w2c for v in scene.views]).astype(np.float64))
    return c2w[:, :3, 3], c2w[:, :3, 0], c2w[:, :3, 2]


def context_for(scene, target: int, variant: str) -> list[int]:
    """The context views of ``variant`` for ``target`` (never ``target``); nearest first."""
    centers, right, axes = camera_frames(scene)
    dist = np.linalg.norm(centers - centers[target], axis=1)
    tiny = 1e-3 * float(np.ptp(centers, axis=0).max())
    facing = (axes @ axes[target]) > 0
    order: list[int] = []
    for i in np.argsort(dist, kind="stable"):
        # a photo from the target's own spot, or from a chosen one's (a ring's repeated station), is no new view
        if i == target or not facing[i] or dist[i] < tiny:
            continue
        if all(np.linalg.norm(centers[i] - centers[j]) >= tiny for j in order):
            order.append(int(i))
    if variant.startswith("nearest"):
        return order[: int(variant[-1])]
    side = (centers[order] - centers[target]) @ right[target]
    left = [i for i, s in zip(order, side, strict=True) if s < 0]
    right_side = [i for i, s in zip(order, side, strict=True) if s >= 0]
    if left and right_side:
        return [left[0], right_side[0]]
    return order[:2]


def angle_to_nearest(scene, target: int, context: list[int]) -> float:
    """Degrees between the target's optical axis and its nearest context view's."""
    _, _, axes = camera_frames(scene)
    cos = max(float(np.clip(axes[target] @ axes[c], -1, 1)) for c in context)
    return math.degrees(math.acos(cos))


def main(argv: list[str] | None = None) -> int:
    from pipelines.sizes import size_type

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", help="Scene folders or dataset folders")
    ap.add_argument("-o", "--out", default="out/context_count")
    ap.add_argument("--entries", type=int, default=8)
    ap.add_argument("--size", type=size_type(), default=(256, 256), metavar="WxH")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--refine", default=None)
    ap.add_argument("--agreement", default=None)
    args = ap.parse_args(argv)

    from pipelines.cli.scenes import scene_for
    from pipelines.evaluation.evaluate import EvalConfig, evaluate_scene, summarize
    from pointweave.pretrained import load_model

    torch.set_num_threads(1)

    model, info = load_model(refine=args.refine, agreement=args.agreement)
    cfg = EvalConfig(size=tuple(args.size), options=info.options, methods=("model",), grids=0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"refine": args.refine, "agreement": args.agreement, "scenes": {}}
    lines = ["| scene | variant | PSNR | SSIM | edge P | edge R | angle to nearest context |",
             "|---|---|---|---|---|---|---|"]
    for raw in args.scenes:
        scene = scene_for(Path(raw), REPO / "out" / ".pointweave_scenes")
        name = Path(raw).name
        n = len(scene.views)
        targets = sorted({int(round(x)) for x in np.linspace(1, n - 2, args.entries)})
        results["scenes"][name] = {}
        for variant in args.variants:
            index = {f"{t:04d}": {"context": context_for(scene, t, variant), "target": [t]} for t in targets}
            with torch.inference_mode():
                rows = evaluate_scene(model, scene, index, cfg, name)
            s = summarize(rows)["model"]
            angle = float(np.mean([angle_to_nearest(scene, t, e["context"]) for t, e in
                                   zip(targets, index.values(), strict=True)]))
            results["scenes"][name][variant] = {**{k: s.get(k) for k in ("psnr", "ssim", "edge_p", "edge_r")},
                                                "angle": angle, "entries": len(index)}
            r = results["scenes"][name][variant]
            lines.append(f"| {name} | {variant} | {r['psnr']:.2f} | {r['ssim']:.3f} | {r['edge_p']:.3f} | "
                         f"{r['edge_r']:.3f} | {angle:.1f}° |")
            print(lines[-1], flush=True)
    (out / "context_count.json").write_text(json.dumps(results, indent=1))
    (out / "context_count.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
