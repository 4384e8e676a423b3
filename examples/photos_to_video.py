"""A photo folder -> a fly-through video, through the public Python API.

What ``pointweave flythrough PHOTOS -o VIDEO`` does, in two explicit steps:

1. ``ingest.ingest_any`` turns the photos (or a video, or a dataset folder) into a Scene folder:
   pycolmap SfM, OpenCV ``w2c`` and pixel ``K`` per view, near/far, the SfM points. A Scene folder
   given as input is used as it is.
2. ``pipelines.render.flythrough.run_flythrough`` renders a video along the default path with the
   shipped weights (``pointweave.pretrained.load_model``; ``FlythroughConfig(checkpoint=...)`` picks
   others) and writes the contact sheet, ``_cameras.json``, ``_support.png`` and ``_timings.json``
   beside it.

    OMP_NUM_THREADS=1 .venv/bin/python examples/photos_to_video.py PHOTOS VIDEO.mp4 --frames 4 --size 128x96
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ingest import ingest_any
from pipelines.render.config import FlythroughConfig
from pipelines.render.flythrough import run_flythrough
from pipelines.sizes import size_type
from pointweave.scene import SCENE_FILE, Scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input", type=Path, help="a photo folder, a video, a dataset folder or a Scene folder")
    parser.add_argument("output", type=Path, help="the video to write (.mp4)")
    parser.add_argument("--frames", type=int, default=120, help="video frames (default 120)")
    parser.add_argument("--size", type=size_type(), default=None,
                        help="video size WxH (default: the photos' aspect at a long side of 256)")
    args = parser.parse_args()

    if (args.input / SCENE_FILE).is_file():
        scene = Scene.load(args.input)
    else:
        scene_dir = args.output.with_name(args.output.stem + "_scene")
        scene, _report = ingest_any(args.input, scene_dir, overwrite=True)
        print(f"ingested {len(scene)} views into {scene.root}")

    summary = run_flythrough(scene.root, args.output,
                             FlythroughConfig(frames=args.frames, size=args.size, overwrite=True))
    print(f"wrote {args.output}: {summary['frames']} frames in {summary['total_s']:.1f} s")


if __name__ == "__main__":
    main()
