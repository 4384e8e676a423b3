"""Export each Scene as 3D Gaussians and score them with the reference rasterizer.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/splat_report.py SCENE [SCENE ...] [--context 4] [--out DIR]

For each Scene: encode ``--context`` views with the shipped weights, write ``<name>.ply`` (INRIA 3D
Gaussian Splatting layout) and ``<name>.splat`` under ``--out``, print the PLY header, then the PSNR of
:func:`pointweave.splat_raster.render_splats` at every context camera against that photo, beside the same
points drawn as z-buffered 2x2 and 4x4 dots.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.render.config import FlythroughConfig  # noqa: E402
from pipelines.render.inputs import encode_input  # noqa: E402
from pipelines.render.report import new_stages  # noqa: E402
from pointweave.splat_export import SplatOptions, save_splats, splats_from_points  # noqa: E402
from pointweave.splat_raster import psnr, render_dots, render_splats  # noqa: E402


def context_scores(enc, splats) -> list[dict]:
    """PSNR of splats and of dots at each context camera of ``enc`` (world frame)."""
    pts = enc.points
    K = pts.cameras.K[0].double().cpu().numpy()
    w2c = enc.similarity.w2c_to_world(pts.cameras.w2c[0].double().cpu()).numpy()
    H, W = pts.cameras.height, pts.cameras.width
    rows = []
    for v in range(pts.num_views):
        photo = pts.images[0, v].permute(1, 2, 0).double().cpu().numpy()
        rows.append({"view": enc.context[v],
                     "splats": psnr(render_splats(splats, K[v], w2c[v], H, W), photo),
                     "dots2": psnr(render_dots(splats, K[v], w2c[v], H, W, size=2), photo),
                     "dots4": psnr(render_dots(splats, K[v], w2c[v], H, W, size=4), photo)})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="+")
    parser.add_argument("--context", type=int, default=4)
    parser.add_argument("--out", default=None, help="folder for the exports (default: a temporary one)")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="splat_report_"))
    for scene in args.scenes:
        name = Path(scene).resolve().name
        cfg = FlythroughConfig(context=args.context, progress=False)
        t0 = time.perf_counter()
        enc = encode_input(scene, cfg, out / f"{name}_scene", new_stages())
        splats = splats_from_points(enc.points, enc.similarity, SplatOptions(stride=int(enc.model.cfg.stride)))
        ply = save_splats(splats, out / f"{name}.ply", overwrite=True)
        save_splats(splats, out / f"{name}.splat", overwrite=True)
        conf = enc.points.confidence[0].float().cpu().numpy()
        print(f"== {name}: {len(splats)} Gaussians, {splats.dropped} dropped, encode at "
              f"{enc.encode_size[1]}x{enc.encode_size[0]} ({enc.info.preset}, "
              f"{'trained' if enc.info.trained else 'untrained'}) in {time.perf_counter() - t0:.1f} s; "
              f"confidence quartiles {np.round(np.quantile(conf, [0.25, 0.5, 0.75]), 3).tolist()}")
        with open(ply, "rb") as fh:
            head = fh.read(4096)
        print(head[:head.index(b"end_header\n") + len(b"end_header\n")].decode("ascii"), end="")
        rows = context_scores(enc, splats)
        for r in rows:
            print(f"  view {r['view']:>4}: splats {r['splats']:6.2f} dB   dots 2x2 {r['dots2']:6.2f} dB   "
                  f"dots 4x4 {r['dots4']:6.2f} dB")
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("splats", "dots2", "dots4")}
        print(f"  mean     : splats {mean['splats']:6.2f} dB   dots 2x2 {mean['dots2']:6.2f} dB   "
              f"dots 4x4 {mean['dots4']:6.2f} dB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
