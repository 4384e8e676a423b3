"""How much worse a render is where a context view's footprint ends (the fly-through seam, issue #17).

For each model (``--models label=checkpoint``, ``shipped`` for the shipped weights) and each capture,
gap-2 neighbour triplets (``spread_index``, as ``pointweave eval``) are rendered at ``--size``. A pixel is
in the *band* when it lies within ``--band`` px of a flip of a retrieval view's validity (W's valid channel
> 0, so a hard mask and a ramp are located the same way); the rest is everything else. PSNR is pooled
over each capture's pixels (mean squared error over all its band pixels, then dB). The seam gap is
rest − band: a seam-free model narrows it without lowering either. The band is split in two: the
*interior* seam (no pixel within ``--band`` + 1 px is unseen; reported also by its one-view and its
two-view side, against the rest of the frame seen by one and by more views) and the *coverage edge* (next
to pixels no context view sees, where the render extrapolates whatever the model does); uncovered pixels
are reported apart. Writes ``seam.json``, ``seam.md`` and ``crops/<capture>.png`` (photo | each model |
each model's band in red) into ``-o``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/seam_metric.py --models shipped \\
        ramp=runs/real3_ramp/last.pt -o out/seam
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from pipelines.evaluation.evaluate import spread_index
from pipelines.sizes import size_type
from pipelines.training.real_split import VALIDATION
from pointweave.images import save_image
from pointweave.views import prepare_views

REPO = Path(__file__).resolve().parents[1]


def band_mask(context: torch.Tensor, band: int) -> torch.Tensor:
    """``(T, 5·V_c, H, W)`` W -> ``(T, H, W)`` bool: within ``band`` px of a flip of any view's validity."""
    valid = (context[:, 3::5] > 0).float()  # (T, V_c, H, W)
    pad = F.pad(valid, (1, 1, 1, 1), mode="replicate")
    flip = ((pad[..., 1:-1, 2:] != valid) | (pad[..., 1:-1, :-2] != valid)
            | (pad[..., 2:, 1:-1] != valid) | (pad[..., :-2, 1:-1] != valid)).float()
    near = F.max_pool2d(flip, 2 * band + 1, stride=1, padding=band) > 0
    return near.any(dim=1)


PARTS = ("interior", "interior_one_view", "interior_more_views", "edge", "uncovered", "rest_one_view",
         "rest_more_views")


def split_band(context: torch.Tensor, band: torch.Tensor, width: int) -> dict[str, torch.Tensor]:
    """Band pixels -> interior seam / coverage edge, and the uncovered pixels, each ``(T, H, W)`` bool.

    ``context`` is W ``(T, 5·V_c, H, W)``; uncovered = no retrieval view valid; edge = band pixels within
    ``width`` + 1 px of an uncovered one (a flip is marked on both of its sides, so the band of a coverage
    border reaches ``width`` px past its covered side).
    """
    reach = width + 1
    covering = (context[:, 3::5] > 0).sum(dim=1)  # (T, H, W) how many retrieval views see the pixel
    uncovered = covering == 0
    near_uncovered = F.max_pool2d(uncovered[:, None].float(), 2 * reach + 1, stride=1, padding=reach)[:, 0] > 0
    interior = band & ~near_uncovered
    return {"interior": interior, "interior_one_view": interior & (covering == 1),
            "interior_more_views": interior & (covering > 1), "edge": band & near_uncovered, "uncovered": uncovered,
            "rest_one_view": ~band & (covering == 1), "rest_more_views": ~band & (covering > 1)}


def db(sq_err: float, count: int) -> float | None:
    return None if count == 0 else -10.0 * math.log10(max(sq_err / count, 1e-12))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["shipped"], help="label=checkpoint, or 'shipped'")
    p.add_argument("--captures", nargs="*", default=list(VALIDATION))
    p.add_argument("--cache", type=Path, default=Path("/work/cache/train_scenes"))
    p.add_argument("--sets", nargs="*", default=[], help="extra Scene or dataset folders")
    p.add_argument("--size", type=size_type(), default=(320, 240), metavar="WxH")
    p.add_argument("--max-entries", type=int, default=8)
    p.add_argument("--band", type=int, default=3)
    p.add_argument("--no-sparse-points", action="store_true",
                   help="do not give a sparse-depth model the captures' SfM points (ablation)")
    p.add_argument("-o", "--out", type=Path, default=REPO / "out" / "seam")
    args = p.parse_args(argv)

    from pipelines.cli.scenes import scene_for
    from pointweave.pretrained import load_model
    from pointweave.scene import Scene

    torch.set_num_threads(1)
    width, height = args.size
    scenes = {name: Scene.load(args.cache / name) for name in args.captures}
    for raw in args.sets:
        scenes[Path(raw).name] = scene_for(Path(raw), REPO / "out" / ".pointweave_scenes")
    models = {}
    for spec in args.models:
        label, _, path = spec.partition("=")
        models[label] = load_model()[0] if label == "shipped" and not path else load_model(None, path)[0]
    t0 = time.perf_counter()
    results: dict[str, dict[str, dict]] = {label: {} for label in models}
    (args.out / "crops").mkdir(parents=True, exist_ok=True)
    with torch.inference_mode():
        for name, scene in scenes.items():
            index = spread_index(scene, 2, args.max_entries)
            acc = {label: [0.0, 0, 0.0, 0] for label in models}
            parts_acc = {label: {k: [0.0, 0] for k in PARTS}
                         for label in models}
            crop_rows = None
            for entry in index.values():
                ctx, tgt, _ = prepare_views(scene, entry["context"], entry["target"], size=(width, height),
                                            sparse_points=not args.no_sparse_points)
                gt = tgt.images[0]
                row_imgs, row_bands = [gt], []
                for label, model in models.items():
                    model.eval()
                    out = model.render(model.encode(ctx), tgt.cameras)
                    image = out.image[0].clamp(0, 1).float()
                    band = band_mask(out.context[0].float(), args.band)
                    sq = ((image - gt) ** 2).mean(dim=1)  # (T, H, W)
                    a = acc[label]
                    a[0] += float(sq[band].sum())
                    a[1] += int(band.sum())
                    a[2] += float(sq[~band].sum())
                    a[3] += int((~band).sum())
                    parts = split_band(out.context[0].float(), band, args.band)
                    for key, mask in parts.items():
                        parts_acc[label][key][0] += float(sq[mask].sum())
                        parts_acc[label][key][1] += int(mask.sum())
                    row_imgs.append(image)
                    shown = image.clone()
                    shown[:, 0][band] = 1.0
                    row_bands.append(shown)
                if crop_rows is None:  # the first entry's first target: photo | renders | bands
                    crop_rows = torch.cat([t[0] for t in row_imgs + row_bands], dim=-1)
            for label, (bs, bn, rs, rn) in acc.items():
                b, r = db(bs, bn), db(rs, rn)
                results[label][name] = {"band_psnr": b, "rest_psnr": r, "all_psnr": db(bs + rs, bn + rn),
                                        "band_share": bn / max(bn + rn, 1),
                                        "gap": None if b is None or r is None else r - b}
                for key, (ps, pn) in parts_acc[label].items():
                    results[label][name][f"{key}_psnr"] = db(ps, pn)
                    results[label][name][f"{key}_share"] = pn / max(bn + rn, 1)
            save_image(args.out / "crops" / f"{name}.png", crop_rows.permute(1, 2, 0).cpu().numpy())
    seconds = time.perf_counter() - t0
    lines = [f"{width}×{height}, gap-2 triplets (≤ {args.max_entries} per capture), band = within {args.band} px "
             "of a retrieval-validity flip; PSNR dB band / rest / all (gap = rest − band)", "",
             "| capture | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for name in scenes:
        cells = []
        for label in models:
            r = results[label][name]
            cells.append("—" if r["band_psnr"] is None else
                         f"{r['band_psnr']:.2f} / {r['rest_psnr']:.2f} / {r['all_psnr']:.2f} (gap {r['gap']:.2f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "The band split: interior seam (another view covers it) / coverage edge (next to pixels no view "
              "sees) / uncovered; the interior seam and the rest of the frame also by how many retrieval views see "
              "the pixel (a seam the renderer adds shows as interior, one view below rest, one view). "
              "PSNR dB (share of pixels %)",
              "", "| capture | model | interior | interior, one view | interior, more views | edge | uncovered "
              "| rest, one view | rest, more views |", "|---|---|---|---|---|---|---|---|---|"]
    for name in scenes:
        for label in models:
            r = results[label][name]
            cells = ["—" if r[f"{k}_psnr"] is None else f"{r[f'{k}_psnr']:.2f} ({100 * r[f'{k}_share']:.1f})"
                     for k in PARTS]
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    meta = {"models": args.models, "captures": list(scenes), "size": [width, height], "band": args.band,
            "max_entries": args.max_entries, "seconds": seconds}
    (args.out / "seam.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    (args.out / "seam.md").write_text(text + "\n")
    print(text)
    print(json.dumps({"meta": meta, "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
