"""Registration before/after, per capture, from two caches of ingested Scenes (their ingest_report.json).

    python benchmarks/compare_registration.py [--before /work/cache/train_scenes] [--after /work/cache/train_scenes_new]
        [--data ../shared/data/train] [-o out/registration_table]

One row per capture of ``--data``: photos, registered before and after, cameras, mean reprojection
error, ingest seconds (from the reports' stage times: CPU-bound, one thread; wall time on a shared
machine) and which mapping passes ran. A capture missing from ``--after`` keeps its "before" figures
and is marked "not re-run". Prints JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ingest.detect import find_photos


def _report(cache: Path, capture: str) -> dict | None:
    path = cache / capture / "ingest_report.json"
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", type=Path, default=Path("/work/cache/train_scenes"))
    ap.add_argument("--after", type=Path, default=Path("/work/cache/train_scenes_new"))
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "train")
    ap.add_argument("-o", "--out", type=Path, default=Path("out/registration_table"))
    args = ap.parse_args(argv)
    rows = []
    for capture in sorted(p.name for p in args.data.iterdir() if p.is_dir()):
        before, after = _report(args.before, capture), _report(args.after, capture)
        now = after or before or {}
        details = now.get("details") or {}
        rows.append({"capture": capture, "photos": len(find_photos(args.data / capture).files),
                     "before": None if before is None else before.get("images_registered"),
                     "after": None if after is None else after.get("images_registered"),
                     "rerun": after is not None, "cameras": details.get("num_cameras"),
                     "reproj_px": now.get("mean_reprojection_error_px"), "seconds": now.get("total_seconds"),
                     "passes": [a["options"] for a in details.get("mapping_attempts") or []]})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "registration.json").write_text(json.dumps(rows, indent=1))
    print(json.dumps(rows, indent=1))
    print("| capture | photos | registered before | registered after | cameras | reproj. (px) | seconds | passes |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        after = r["after"] if r["rerun"] else f"{r['before']} (not re-run)"
        print(f"| {r['capture']} | {r['photos']} | {r['before']} | {after} | {r['cameras']} | {r['reproj_px']} | "
              f"{r['seconds']:.0f} | {', '.join(r['passes'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
