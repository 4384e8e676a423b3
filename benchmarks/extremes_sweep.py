#!/usr/bin/env python3
"""Extremes sweep: render far outside the training range, count NaN/inf (must be 0), plot PSNR.

The scene is one procedural sample (``synth.scenes.generate_sample``, 2 context views and
1 target, photometric effects off so the GT is exact at every size) encoded at ``--size``. Axes:

=====================  ===============================  ============================================
axis                   values                           reference for PSNR
=====================  ===============================  ============================================
``scale``              world × 1e-4 … 1e4, normalized   GT; also the scale-1 render ("ref")
``scale_unnormalized`` the same, normalization off      GT; also the normalized scale-1 render
``fov``                target horizontal FOV 5…150°     GT warped by the homography (valid pixels)
``fov_capture``        whole capture generated at FOV   that capture's own GT (a new framing per FOV)
``anisotropy``         target fx/fy factor 0.25…4       GT warped by the homography (valid pixels)
``roll``               target roll 0…360°               GT warped by the homography (valid pixels)
``size``               output 32…1024 px (square)       GT generated at that size (same scene)
``bf16``               cases above under bf16 autocast  GT; "ref" = the same case in float32
=====================  ===============================  ============================================

World scale multiplies every camera centre, near and far before normalization (the world
scaled about its origin; ``pipelines.evaluation.sweeps.scale_w2c``). Target-camera changes, the warp and
the valid-pixel mask are those of ``pipelines/evaluation/sweeps.py``. Non-finite values are counted in the
encoded points (positions, depths) and in the render (image, depth). Writes ``extremes.json``,
``table.txt``, ``extremes_<axis>.png`` and ``extremes.png`` (all axes) to ``-o``; exits 1 if any
NaN or inf was produced.

    .venv/bin/python benchmarks/extremes_sweep.py -o out/extremes              # shipped weights, 128² context
    .venv/bin/python benchmarks/extremes_sweep.py -o out/extremes --max-size 256 --size 64   # quicker
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor

SCALES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4)
FOVS = (5.0, 10.0, 20.0, 40.0, 60.0, 90.0, 120.0, 150.0)
ANISOTROPY = (0.25, 0.5, 1.0, 2.0, 4.0)
ROLLS = tuple(float(v) for v in range(0, 361, 45))
SIZES = (32, 64, 128, 256, 512, 1024)
BF16_CASES = (("scale", 1.0), ("scale", 1e-4), ("scale", 1e4), ("scale_unnormalized", 1e-4),
              ("scale_unnormalized", 1e4), ("fov", 5.0), ("fov", 150.0), ("anisotropy", 0.25),
              ("anisotropy", 4.0), ("roll", 180.0), ("size", 32.0), ("size", 256.0))
AXIS_LABELS = {"scale": "world scale (normalized)", "scale_unnormalized": "world scale (no normalization)",
               "fov": "target horizontal FOV (degrees)", "fov_capture": "capture horizontal FOV (degrees)",
               "anisotropy": "target fx/fy factor", "roll": "target roll (degrees)",
               "size": "output size (pixels)", "bf16": "case"}
LOG_AXES = {"scale", "scale_unnormalized", "anisotropy", "size"}


@dataclass
class CaseResult:
    """One render. ``psnr_gt`` is over valid pixels; ``psnr_ref`` against the axis's reference."""

    axis: str
    value: float
    label: str
    bf16: bool
    nonfinite: int
    psnr_gt: float | None
    psnr_ref: float | None
    valid_fraction: float
    fov_x_deg: float
    seconds: float


def _clean_sample(seed: int, size: int, fov: float | None = None):
    from synth.scenes import PhotometricConfig, ProceduralConfig, generate_sample

    clean = PhotometricConfig(0.0, 0.0, 0.0, 0.0, 0.0, None, 0.0)
    kwargs = {} if fov is None else {"fov_range_deg": (fov, fov)}
    return generate_sample(seed, ProceduralConfig(size=(size, size), num_context=2, num_target=1, photometric=clean,
                                                  **kwargs))


def _views(sample, world_scale: float = 1.0, normalize: bool = True):
    """Context Views ``(1, 2)``, target Cameras ``(1, 1)`` and target GT ``(1, 3, H, W)`` of a sample,
    its world scaled by ``world_scale`` before (optional) LagerNVS normalization."""
    from pipelines.evaluation.sweeps import scale_w2c
    from pointweave.cameras import Cameras
    from pointweave.normalize import normalize_poses
    from pointweave.views import Views

    ctx, tgt = list(sample.context_idx), list(sample.target_idx)
    w2c = scale_w2c(sample.w2c.to(torch.float64), world_scale)
    near, far = sample.near.double() * world_scale, sample.far.double() * world_scale
    if normalize:
        w_ctx, w_tgt, sim = normalize_poses(w2c[ctx], w2c[tgt])
        near, far = near / sim.scale, far / sim.scale
    else:
        w_ctx, w_tgt = w2c[ctx], w2c[tgt]
    H, W = sample.images.shape[-2:]
    cams = Cameras(sample.K[ctx].float()[None], w_ctx.float()[None], H, W)
    views = Views(sample.images[ctx].float()[None], cams, near[ctx].float()[None], far[ctx].float()[None])
    target = Cameras(sample.K[tgt].float()[None], w_tgt.float()[None], H, W)
    return views, target, sample.images[tgt].float()


def _nonfinite(*tensors: Tensor) -> int:
    return int(sum((~torch.isfinite(t.float())).sum().item() for t in tensors))


def _psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> float | None:
    from pipelines.evaluation.metrics import psnr

    if not torch.isfinite(pred).all():
        return None
    value = float(psnr(pred.float().clamp(0, 1), gt.float(), mask).mean())
    return None if math.isnan(value) else value  # +inf: identical images


def _json_case(r: CaseResult) -> dict:
    """JSON has no inf: an identical reference (PSNR +inf) becomes null with ``ref_identical``."""
    d = asdict(r)
    d["ref_identical"] = r.psnr_ref is not None and math.isinf(r.psnr_ref)
    for key in ("psnr_gt", "psnr_ref"):
        if d[key] is not None and not math.isfinite(d[key]):
            d[key] = None
    return d


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--size", type=int, default=128, help="context (encode) size, square (default 128)")
    parser.add_argument("--max-size", type=int, default=1024, help="largest output size on the size axis")
    parser.add_argument("--seed", type=int, default=0, help="procedural sample seed (default 0)")
    parser.add_argument("--checkpoint", default=None, help="weights (default: the shipped ones)")
    parser.add_argument("--untrained", action="store_true", help="seeded random weights")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    if args.size % 4 or args.size < 16:
        parser.error("--size must be a multiple of 4 and at least 16")

    from tqdm import tqdm

    from pipelines.evaluation.plots import line_plot_image, panel_grid, save_png
    from pipelines.evaluation.sweeps import Setting, transform_cameras, warp_to_camera
    from pointweave.atomic import atomic_file
    from pointweave.cameras import Cameras
    from pointweave.pretrained import load_model

    out = Path(args.out)
    dev = torch.device(args.device)
    model, info = load_model(checkpoint=args.checkpoint, device=dev, allow_untrained=args.untrained)
    S = args.size
    base = _clean_sample(args.seed, S)
    sizes = [s for s in SIZES if s <= args.max_size]
    results: list[CaseResult] = []
    fp32_renders: dict[tuple[str, float], Tensor] = {}
    n_cases = 2 * len(SCALES) + 2 * len(FOVS) + len(ANISOTROPY) + len(ROLLS) + len(sizes)
    n_cases += sum(1 for a, v in BF16_CASES if a != "size" or v <= args.max_size)
    bar = tqdm(total=n_cases, desc="extremes", unit="case")

    def fov_of(cams: Cameras) -> float:
        return float(cams.fov_degrees()[0].flatten()[0])

    def render(views, cams, bf16: bool, points=None):
        """(image (1, 3, H, W) float, non-finite count, points)."""
        views = views.to(dev)
        cams = cams.to(dev)
        with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            pts = points if points is not None else model.encode(views)
            res = model.render(pts, cams)
        bad = _nonfinite(res.image, res.depth) + (_nonfinite(pts.positions, pts.depths) if points is None else 0)
        return res.image[0].float().cpu(), bad, pts

    def camera_case(axis: str, value: float, bf16: bool, base_points):
        """A target-camera change (fov in degrees, anisotropy factor, roll degrees, output size)."""
        views, cams, gt = _views(base)
        mask = None
        if axis == "size":
            size = int(value)
            cams = cams.resized(size, size)
            gt = base_gt_at[size]
        else:
            if axis == "fov":
                # focal for a horizontal FOV of `value` with the principal point where it is
                fx = float(cams.K[0, 0, 0, 0])
                setting = Setting("fov", (0.5 * S / math.tan(math.radians(value) / 2)) / fx)
            else:
                setting = Setting(axis, value)
            cams, Hom = transform_cameras(cams, setting)
            gt, mask = warp_to_camera(gt, Hom[0])
        image, bad, _ = render(views, cams, bf16, None if bf16 else base_points)
        return image, bad, gt, mask, fov_of(cams)

    def record(axis, value, label, bf16, image, bad, gt, mask, fov, t0, ref=None):
        results.append(CaseResult(axis, value, label, bf16, bad, _psnr(image, gt, mask),
                                  None if ref is None else _psnr(image, ref),
                                  1.0 if mask is None else float(mask.float().mean()), fov,
                                  time.perf_counter() - t0))
        bar.update(1)

    # GT at every output size: the same square scene rendered at that size (checked: same cameras)
    base_gt_at = {S: _views(base)[2]}
    for size in sizes:
        if size not in base_gt_at:
            sample = _clean_sample(args.seed, size)
            if not torch.allclose(sample.w2c, base.w2c):
                raise SystemExit(f"procedural seed {args.seed} gives other cameras at {size}px; pick another seed")
            base_gt_at[size] = _views(sample)[2]
    base_views, base_cams, _ = _views(base)
    with torch.inference_mode():
        base_points = model.encode(base_views.to(dev))

    # world scale, with and without normalization; "ref" is the normalized scale-1 render
    scale1 = render(base_views, base_cams, False, base_points)[0]
    for axis, normalize in (("scale", True), ("scale_unnormalized", False)):
        for s in SCALES:
            t0 = time.perf_counter()
            views, cams, gt = _views(base, s, normalize)
            image, bad, _ = render(views, cams, False)
            fp32_renders[(axis, s)] = image
            record(axis, s, f"{s:g}", False, image, bad, gt, None, fov_of(cams), t0, scale1)
    for axis, values in (("fov", FOVS), ("anisotropy", ANISOTROPY), ("roll", ROLLS), ("size", sizes)):
        for v in values:
            t0 = time.perf_counter()
            image, bad, gt, mask, fov = camera_case(axis, float(v), False, base_points)
            fp32_renders[(axis, float(v))] = image
            record(axis, float(v), f"{v:g}", False, image, bad, gt, mask, fov, t0)
    for f in FOVS:  # the whole capture at this FOV: exercises the encoder too
        t0 = time.perf_counter()
        views, cams, gt = _views(_clean_sample(args.seed, S, fov=f))
        image, bad, _ = render(views, cams, False)
        record("fov_capture", f, f"{f:g}", False, image, bad, gt, None, fov_of(cams), t0)
    for k, (axis, v) in enumerate(BF16_CASES):
        if axis == "size" and v > args.max_size:
            continue
        t0 = time.perf_counter()
        if axis.startswith("scale"):
            views, cams, gt = _views(base, v, axis == "scale")
            image, bad, _ = render(views, cams, True)
            mask, fov = None, fov_of(cams)
        else:
            image, bad, gt, mask, fov = camera_case(axis, v, True, base_points)
        record("bf16", float(k), f"{axis} {v:g}", True, image, bad, gt, mask, fov, t0, fp32_renders[(axis, v)])
    bar.close()

    total_bad = sum(r.nonfinite for r in results)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"meta": {"seed": args.seed, "size": S, "max_size": args.max_size, "regime": base.regime,
                        "model": info.to_dict(), "device": str(dev)},
               "nonfinite_total": total_bad, "cases": [_json_case(r) for r in results]}
    with atomic_file(out / "extremes.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(payload, indent=1, allow_nan=False))

    lines = [f"Extremes sweep: procedural seed {args.seed} ({base.regime}), context {S}x{S}; "
             f"PSNR (dB) vs GT over valid pixels, ref as documented",
             f"{'axis':<19} {'setting':<26} {'NaN/inf':>7} {'PSNR gt':>8} {'PSNR ref':>8} {'valid':>6} "
             f"{'fov_x':>6} {'s':>6}"]
    fmt = lambda v: "n/a" if v is None else "inf" if math.isinf(v) else f"{v:.2f}"
    for r in results:
        lines.append(f"{r.axis:<19} {r.label:<26} {r.nonfinite:>7d} {fmt(r.psnr_gt):>8} {fmt(r.psnr_ref):>8} "
                     f"{r.valid_fraction:>6.3f} {r.fov_x_deg:>6.1f} {r.seconds:>6.2f}")
    lines.append(f"non-finite values in total: {total_bad} (must be 0)")
    table = "\n".join(lines)
    with atomic_file(out / "table.txt", overwrite=True) as tmp:
        tmp.write_text(table + "\n")

    panels = []
    for axis in dict.fromkeys(r.axis for r in results):
        rs = [r for r in results if r.axis == axis]
        xs = [r.value for r in rs]
        nan = lambda v: float("nan") if v is None or math.isinf(v) else v
        series = {"vs GT": (xs, [nan(r.psnr_gt) for r in rs])}
        if any(r.psnr_ref is not None for r in rs):
            series["vs ref" if axis != "bf16" else "vs float32"] = (xs, [nan(r.psnr_ref) for r in rs])
        xticks = None
        if axis == "bf16":  # categorical: one tick per case
            xticks = [(r.value, r.label.replace("scale_unnormalized", "raw").replace("anisotropy", "aniso"))
                      for r in rs]
        elif axis in ("size", "anisotropy"):  # log axes whose values are not 1-2-5 numbers
            xticks = [(r.value, r.label) for r in rs]
        style = None
        if axis == "bf16":
            from pipelines.evaluation.plots import PlotStyle

            style = PlotStyle(width=1000, font_scale=0.33)
        img = line_plot_image(series, f"{axis}: NaN/inf = {sum(r.nonfinite for r in rs)}", AXIS_LABELS[axis],
                              "PSNR (dB)", log_x=axis in LOG_AXES, xticks=xticks, style=style)
        save_png(out / f"extremes_{axis}.png", img)
        if axis != "bf16":
            panels.append(img)
    save_png(out / "extremes.png", panel_grid(panels, cols=3))
    print(table)
    print(f"wrote {out}/ (extremes.json, table.txt, extremes_*.png)")
    return 1 if total_bad else 0


if __name__ == "__main__":
    sys.exit(main())
