"""What lifts the registered fraction of photo-folder SfM? One capture at a time, one variant at a time.

    python benchmarks/bench_registration.py CAPTURE [CAPTURE ...] [--variants default fallback ...]
        [-o out/registration]

CAPTURE is a photo folder (a capture folder with its photos in ``images/`` works too). Each variant is
a set of :class:`ingest.photos.SfMConfig` fields (see :data:`VARIANTS`); every run ingests into a
temporary folder, single-threaded and seeded. Prints a table (registered / photos, mean reprojection
error, seconds) and writes ``registration.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from ingest.errors import IngestError
from ingest.photos import SfMConfig, ingest_photos, scan_images
from pointweave.errors import PointWeaveError

VARIANTS: dict[str, dict] = {
    "default": {},
    "fallback": {"structure_less_fallback": True},
    "affine_dsp": {"affine_dsp": True},
    "ratio0.9": {"max_ratio": 0.9},
    "features16k": {"max_num_features": 16384, "peak_threshold": 0.004},
    "guided": {"guided_matching": True},
    "all": {"structure_less_fallback": True, "affine_dsp": True, "max_ratio": 0.9, "guided_matching": True},
    "ratio+guided+fallback": {"structure_less_fallback": True, "max_ratio": 0.9, "guided_matching": True},
    "dsp+ratio+guided": {"affine_dsp": True, "max_ratio": 0.9, "guided_matching": True},
}


def photo_folder(capture: Path) -> Path:
    return capture / "images" if (capture / "images").is_dir() else capture


def run(capture: Path, variant: str, work: Path) -> dict:
    folder = photo_folder(capture)
    photos = len(scan_images(folder)[0])
    cfg = SfMConfig(progress=False, num_threads=1, seed=0, **VARIANTS[variant])
    t0 = time.perf_counter()
    try:
        scene, report = ingest_photos(folder, work / f"{capture.name}_{variant}", cfg, overwrite=True)
        d = report.to_dict() if hasattr(report, "to_dict") else vars(report)
        details = d.get("details", {})
        registered = len(scene)
        error = details.get("mean_reprojection_error")
        status = "ok"
    except (IngestError, PointWeaveError) as err:
        registered, error, status = 0, None, str(err).splitlines()[0]
    return {"capture": capture.name, "variant": variant, "photos": photos, "registered": registered,
            "reprojection_error": error, "seconds": time.perf_counter() - t0, "status": status}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("captures", nargs="+", type=Path)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("-o", "--out", default="out/registration")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="registration_") as tmp:
        for capture in args.captures:
            for variant in args.variants:
                rows.append(run(capture, variant, Path(tmp)))
                r = rows[-1]
                print(f"{r['capture']:<18} {r['variant']:<12} {r['registered']:>3}/{r['photos']:<3} "
                      f"{r['seconds']:6.1f} s  {r['status']}", flush=True)
                (out / "registration.json").write_text(json.dumps(rows, indent=1))
    print("| capture | " + " | ".join(args.variants) + " |")
    print("|---|" + "---|" * len(args.variants))
    for capture in args.captures:
        cells = []
        for variant in args.variants:
            r = next(x for x in rows if x["capture"] == capture.name and x["variant"] == variant)
            cells.append(f"{r['registered']}/{r['photos']} ({r['seconds']:.0f} s)")
        print(f"| {capture.name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
