"""Context-depth error against SfM points, by distance to the context image's border (issue #17's seam).

The seam band's two-view side sits just inside a context view's footprint, where that view's own pixels
are near its image border. This measures whether the backbone's depth is worse there: for gap-2 neighbour
triplets of each capture (``spread_index``, as ``pointweave eval``), the predicted full-resolution context
depth is compared with the depth of the SfM points each context view observes (rasterized by
``prepare_views``), binned by the point's distance in pixels to the nearest image border. Reports the
median relative error and the share of points off by more than 10 % per bin, with and without the points
as input. Writes ``border_depth.json`` and ``border_depth.md`` into ``-o``, prints the table.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/border_depth.py --models shipped -o out/border_depth
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from pipelines.evaluation.evaluate import spread_index
from pipelines.sizes import size_type
from pipelines.training.real_split import VALIDATION
from pointweave.atomic import atomic_file
from pointweave.views import prepare_views

REPO = Path(__file__).resolve().parents[1]
BINS = ((0, 4), (4, 8), (8, 16), (16, 32), (32, 10**6))


def border_distance(H: int, W: int) -> torch.Tensor:
    """``(H, W)`` long: each pixel's distance in pixels to the nearest image border (0 on the border)."""
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return torch.minimum(torch.minimum(xx, W - 1 - xx), torch.minimum(yy, H - 1 - yy))


def binned_errors(pred: torch.Tensor, points: torch.Tensor, distance: torch.Tensor) -> dict[int, torch.Tensor]:
    """Relative depth errors ``|pred - z| / z`` at the points (``points > 0``), per bin start of ``BINS``.

    ``pred`` and ``points`` ``(V, H, W)``; ``distance`` ``(H, W)`` from :func:`border_distance`.
    """
    known = points > 0
    rel = (pred - points).abs() / points.clamp_min(1e-12)
    out = {}
    for lo, hi in BINS:
        in_bin = known & ((distance >= lo) & (distance < hi))[None]
        out[lo] = rel[in_bin]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["shipped"], help="label=checkpoint, or 'shipped'")
    p.add_argument("--captures", nargs="*", default=list(VALIDATION))
    p.add_argument("--cache", type=Path, default=Path("/work/cache/train_scenes"))
    p.add_argument("--size", type=size_type(), default=(320, 240), metavar="WxH")
    p.add_argument("--max-entries", type=int, default=8)
    p.add_argument("-o", "--out", type=Path, default=REPO / "out" / "border_depth")
    args = p.parse_args(argv)

    from pointweave.pretrained import load_model
    from pointweave.scene import Scene

    torch.set_num_threads(1)
    width, height = args.size
    distance = border_distance(height, width)
    models = {}
    for spec in args.models:
        label, _, path = spec.partition("=")
        models[label] = load_model()[0] if label == "shipped" and not path else load_model(None, path)[0]
    results: dict[str, dict] = {}
    with torch.inference_mode():
        for name in args.captures:
            scene = Scene.load(args.cache / name)
            errors = {(label, inp): {lo: [] for lo, _ in BINS} for label in models for inp in ("points", "none")}
            for entry in spread_index(scene, 2, args.max_entries).values():
                ctx, _, _ = prepare_views(scene, entry["context"], None, size=(height, width))
                if ctx.sparse_depth is None:
                    continue
                bare = dataclasses.replace(ctx, sparse_depth=None)
                for label, model in models.items():
                    model.eval()
                    for inp, views in (("points", ctx), ("none", bare)):
                        pred = model.encode(views).depths[0].float()
                        for lo, rel in binned_errors(pred, ctx.sparse_depth[0].float(), distance).items():
                            errors[(label, inp)][lo].append(rel)
            for (label, inp), bins in errors.items():
                row = {}
                for lo, parts in bins.items():
                    rel = torch.cat(parts) if parts else torch.zeros(0)
                    row[str(lo)] = {"n": int(rel.numel()),
                                    "median": float(rel.median()) if rel.numel() else None,
                                    "over_10pct": float((rel > 0.1).float().mean()) if rel.numel() else None}
                results.setdefault(name, {})[f"{label}/{inp}"] = row
    heads = [f"[{lo}, {hi})" if hi < 10**6 else f"≥ {lo}" for lo, hi in BINS]
    lines = [f"{width}×{height}, gap-2 context pairs (≤ {args.max_entries} per capture): median relative depth error "
             "at "
             "the SfM points (share > 10 %), by the point's distance in px to its context image's border", "",
             "| capture | model / points input | " + " | ".join(heads) + " |", "|---|---|" + "---|" * len(BINS)]
    for name, rows in results.items():
        for key, row in rows.items():
            cells = ["—" if row[str(lo)]["median"] is None else
                     f"{row[str(lo)]['median']:.3f} ({row[str(lo)]['over_10pct']:.2f})" for lo, _ in BINS]
            lines.append(f"| {name} | {key} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"models": args.models, "captures": args.captures, "size": [width, height], "bins": BINS}
    with atomic_file(args.out / "border_depth.json") as tmp:
        tmp.write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    with atomic_file(args.out / "border_depth.md") as tmp:
        tmp.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
