#!/usr/bin/env python3
"""Quality at the output size: working-resolution render + detail from the photos, against the same
render upscaled bicubically and against the model rendered directly at the output size.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/detail_probe.py /work/cache/sets/fox ... \\
        --long 512 --entries 6 --out out/detail_probe

For each Scene, neighbour triplets (context i, i + 2; the photo between them is the target, never a
context or support photo): the context is encoded at the working size (long side ``--work``, the
photos' aspect), the target rendered there, then lifted to the output size (long side ``--long``)
three ways: ``bicubic`` (today's render upscaled), ``direct`` (the model rendered at the output size
from the same points), ``detail`` (:func:`pointweave.model.detail.transfer_detail` with the context
photos at the output size). PSNR, SSIM, sharpness ratio and edge precision/recall against the target
photo at the output size; a PNG strip per scene (photo | bicubic | direct | detail | gate). Not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from pipelines.evaluation.evaluate import spread_index
from pipelines.evaluation.metrics import edge_scores, psnr, sharpness_ratio, ssim
from pipelines.render.photo_cache import fit_photo
from pointweave.cameras import Cameras
from pointweave.model.detail import DetailConfig, transfer_detail
from pointweave.model.refine import support_count
from pointweave.pretrained import load_model
from pointweave.scene import Scene
from pointweave.views import fit_image, prepare_views, prepare_with_support

METHODS = ["bicubic", "direct", "detail"]


def _size(scene: Scene, long: int) -> tuple[int, int]:
    v = scene.views[0]
    if v.width >= v.height:
        return max(8, int(round(long * v.height / v.width / 8)) * 8), long
    return long, max(8, int(round(long * v.width / v.height / 8)) * 8)


def _name(scene: Scene) -> str:
    path = Path(scene.path)
    return path.parent.name if path.suffix == ".json" else path.name


def _scores(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    pred = pred.clamp(0, 1)
    p, r = edge_scores(pred, gt)
    return {"psnr": float(psnr(pred, gt)), "ssim": float(ssim(pred, gt)), "sharp": float(sharpness_ratio(pred, gt)),
            "edge_p": float(p), "edge_r": float(r)}


def _photos(scene: Scene, context: list[int], ctx_hi, long: int, scale: float, enlarge: str):
    """The context photos at ``scale`` times the output size (``enlarge``: how a smaller Scene photo is
    enlarged; ``cap``: never larger than the Scene's photo; ``band``: fitted to the output size, then
    enlarged with Lanczos, as the fly-through fetches them, ``pipelines/render/photo_cache.py``, but at the
    output size even where the Scene's photo is smaller), with their cameras."""
    if enlarge == "band":  # as the fly-through does: fitted to the output size, then enlarged with Lanczos
        photos = [fit_photo(scene.load_image(i), scene.views[i].K, (ctx_hi.cameras.height, ctx_hi.cameras.width),
                            scale) for i in context]
        size = photos[0][0].shape[:2]
        return (torch.stack([torch.from_numpy(p[0]).permute(2, 0, 1) for p in photos])[None],
                Cameras(torch.stack([torch.from_numpy(p[1]).float() for p in photos])[None], ctx_hi.cameras.w2c,
                        *size))
    size = _size(scene, round(long * scale))
    if enlarge == "cap":
        view = scene.views[context[0]]
        size = _size(scene, min(round(long * scale), max(view.width, view.height)))
    if size == (ctx_hi.cameras.height, ctx_hi.cameras.width):
        return ctx_hi.images, ctx_hi.cameras
    images, Ks = [], []
    for i in context:
        image, K = fit_image(scene.load_image(i), scene.views[i].K, *size,
                             enlarge="lanczos" if enlarge == "lanczos" else "bilinear")
        images.append(torch.from_numpy(image).permute(2, 0, 1))
        Ks.append(torch.from_numpy(K).float())
    return torch.stack(images)[None], Cameras(torch.stack(Ks)[None], ctx_hi.cameras.w2c, *size)


def probe_scene(model, scene: Scene, args, config: DetailConfig, strip_dir: Path | None) -> list[dict]:
    lo, hi = _size(scene, args.work), _size(scene, args.long)
    index = spread_index(scene, gap=2, count=args.entries)
    rows, strip = [], []
    for key, entry in index.items():
        options = args.options
        ctx_lo, tgt_lo, support, _ = prepare_with_support(scene, entry["context"], entry["target"][:1],
                                                          support_count=support_count(options), size=lo,
                                                          exclude=entry["target"])
        ctx_hi, tgt_hi, _ = prepare_views(scene, entry["context"], entry["target"][:1], size=hi)
        with torch.inference_mode():
            points = model.encode(ctx_lo, options, support)
            t0 = time.perf_counter()
            out_lo = model.render(points, tgt_lo.cameras, options)
            t_lo = time.perf_counter() - t0
            t0 = time.perf_counter()
            direct = (model.render(points, tgt_hi.cameras, options).image[:, 0] if not args.no_direct
                      else torch.zeros_like(tgt_hi.images[:, 0]))
            t_direct = time.perf_counter() - t0
            t0 = time.perf_counter()
            photos, photo_cameras = _photos(scene, entry["context"], ctx_hi, args.long, config.photo_scale, "band")
            lifted, gate = transfer_detail(out_lo.image[:, 0], out_lo.depth[:, 0], tgt_hi.cameras[:, 0], photos,
                                           photo_cameras, points.depths, points.cameras, config)
            t_detail = time.perf_counter() - t0
            extra = []
            for other, enlarge in zip(args.others, args.enlarge, strict=True):
                photos, photo_cameras = _photos(scene, entry["context"], ctx_hi, args.long, other.photo_scale, enlarge)
                extra.append(transfer_detail(out_lo.image[:, 0], out_lo.depth[:, 0], tgt_hi.cameras[:, 0], photos,
                                             photo_cameras, points.depths, points.cameras, other)[0])
            bicubic, _ = transfer_detail(out_lo.image[:, 0], out_lo.depth[:, 0], tgt_hi.cameras[:, 0],
                                         ctx_hi.images, ctx_hi.cameras, points.depths, points.cameras,
                                         dataclasses.replace(config, mode="off"))
        gt = tgt_hi.images[:, 0]
        row = {"scene": _name(scene), "entry": key, "size": list(hi), "gate_mean": float(gate.mean()),
               "seconds": {"render_work": t_lo, "direct": t_direct, "detail": t_detail}}
        for name, img in zip(METHODS, (bicubic, direct, lifted, *extra), strict=True):
            row[name] = _scores(img, gt)
        rows.append(row)
        if len(strip) < 3:
            strip.append(torch.cat([gt, bicubic.clamp(0, 1), direct.clamp(0, 1), lifted.clamp(0, 1),
                                    gate.expand_as(gt)], dim=-1)[0])
    if strip_dir is not None and strip:
        import imageio.v3 as iio

        sheet = torch.cat(strip, dim=-2).permute(1, 2, 0).numpy()
        iio.imwrite(strip_dir / f"{_name(scene)}.png", (sheet * 255 + 0.5).astype(np.uint8))
    return rows


def _value(name: str, text: str):
    """A DetailConfig field's value from the command line."""
    kind = {f.name: f.type for f in dataclasses.fields(DetailConfig)}[name]
    if kind == "bool":
        return text.lower() in ("1", "true", "yes")
    return int(text) if kind == "int" else float(text) if kind == "float" else text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--work", type=int, default=256, help="working long side (encode and network render)")
    ap.add_argument("--long", type=int, default=512, help="output long side")
    ap.add_argument("--entries", type=int, default=6)
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="DetailConfig overrides")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--also", nargs="*", default=[], metavar="'FIELD=VALUE ...'",
                    help="more DetailConfigs (on top of --set), scored as detail1, detail2, ...")
    ap.add_argument("--defaults", action="store_true",
                    help="the commands' default depth refinement and agreement filter (else feed-forward)")
    ap.add_argument("--no-direct", action="store_true", help="skip the (slow) direct render at the output size")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    overrides = {}
    for item in args.set:
        name, value = item.split("=", 1)
        overrides[name] = _value(name, value)
    config = DetailConfig(**overrides)
    args.others, args.enlarge = [], []
    for i, text in enumerate(args.also, 1):
        more, enlarge = dict(overrides), "band"
        for item in text.split():
            name, value = item.split("=", 1)
            if name == "enlarge":  # how photo_scale's copy is made: lanczos, bilinear, or cap (Scene photo size)
                enlarge = value
            else:
                more[name] = _value(name, value)
        args.enlarge.append(enlarge)
        args.others.append(DetailConfig(**more))
        METHODS.append(f"detail{i}")
        print(f"detail{i}: {text}")
    model, info = load_model("cpu-sparse") if args.defaults else load_model("cpu-sparse", refine="off",
                                                                             agreement="off")
    args.options = info.options
    print(f"geometry: {'the commands defaults (refine, agreement)' if args.defaults else 'feed-forward'}")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for path in args.scenes:
        rows += probe_scene(model, Scene.load(path, check_images=False), args, config, args.out)
    print(f"{'scene':<28} {'method':<8} {'PSNR':>6} {'SSIM':>6} {'sharp':>6} {'edgeP':>6} {'edgeR':>6}")
    summary = {}
    for scene in dict.fromkeys(r["scene"] for r in rows):
        mine = [r for r in rows if r["scene"] == scene]
        summary[scene] = {}
        for m in METHODS:
            mean = {k: float(np.mean([r[m][k] for r in mine])) for k in mine[0][m]}
            summary[scene][m] = mean
            print(f"{scene:<28} {m:<8} {mean['psnr']:6.2f} {mean['ssim']:6.3f} {mean['sharp']:6.2f} "
                  f"{mean['edge_p']:6.3f} {mean['edge_r']:6.3f}")
        print(f"{'':<28} gate {np.mean([r['gate_mean'] for r in mine]):.2f}, seconds "
              + ", ".join(f"{k} {np.mean([r['seconds'][k] for r in mine]):.2f}" for k in mine[0]["seconds"]))
    if args.out:
        (args.out / "detail_probe.json").write_text(json.dumps({"config": dataclasses.asdict(config),
                                                                  "summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
