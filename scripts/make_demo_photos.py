"""Write the demo's photo folder: ~24 JPEGs of one procedural room along a smooth arc.

    python scripts/make_demo_photos.py examples/demo_photos [--seed 0] [--num 24] [--size 480 640]

``make demo`` then runs real SfM (pycolmap) on them, so the room is richly and
non-repetitively textured and neighbouring photos overlap strongly.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from synth.scenes import write_photo_folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_dir", type=Path, help="folder to write photo_000.jpg ... into (replaced)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num", type=int, default=24, help="number of photos")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    args = parser.parse_args(argv)
    start = time.perf_counter()
    paths = write_photo_folder(args.seed, args.out_dir, num_photos=args.num, size=tuple(args.size))
    print(f"wrote {len(paths)} photos of {args.size[1]}x{args.size[0]} to {args.out_dir} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
