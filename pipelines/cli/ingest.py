"""`pointweave ingest`: photos, a video or a dataset folder -> a posed Scene folder."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

HELP = "Turn a photo folder, a video or a dataset (COLMAP, transforms.json, LLFF, ...) into a Scene."


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy numbers, got {text!r}") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected 4 numbers fx,fy,cx,cy, got {len(values)}")
    return values  # type: ignore[return-value]


def min_registered_type(text: str) -> int | float:
    """``--min-registered``: a fraction of the photos (``0.8``) or a count (``20``)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if value != value or value <= 0 or (value > 1 and not value.is_integer()) or value > 10**6:
        raise argparse.ArgumentTypeError(f"must be a fraction in (0, 1] (e.g. 0.8) or a count >= 1 (e.g. 20), "
                                         f"got {text!r}")
    return int(value) if value > 1 or "." not in text else value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ingest.detect import FORMATS
    from pipelines.cli.model_args import (
        add_json_argument,
        add_output_argument,
        add_overwrite_argument,
        add_quiet_argument,
        number_in,
        seed_type,
    )

    parser.add_argument("source", help="folder of photos, a video file, or a dataset folder/file")
    add_output_argument(parser, "Scene folder to write")
    parser.add_argument("--format", choices=FORMATS, default=None, help="input kind (default: detected)")
    add_overwrite_argument(parser)
    parser.add_argument("--resolution", type=number_in(int, 16, 16384), default=None,
                        help="long side of the written images (default: 1024 for photos/video, source "
                             "size for datasets)")
    add_quiet_argument(parser)
    add_json_argument(parser, "the ingest report")
    sfm = parser.add_argument_group("photos and video (structure from motion)")
    sfm.add_argument("--max-image-size", type=number_in(int, 64, 16384), default=1600,
                     help="long side for SfM (default 1600)")
    sfm.add_argument("--matching", choices=("auto", "exhaustive", "sequential", "retrieval"), default="auto",
                     help="auto: exhaustive up to 60 photos, beyond that sequential for videos and numbered frames, "
                          "retrieval for unordered photos")
    sfm.add_argument("--retrieval-k", type=number_in(int, 1, 100_000), default=20,
                     help="retrieval matching: pair each photo with this many most similar photos (default 20)")
    sfm.add_argument("--camera-model", default="SIMPLE_RADIAL",
                     help="COLMAP camera model to self-calibrate (SIMPLE_RADIAL, PINHOLE, OPENCV, ...)")
    sfm.add_argument("--intrinsics", type=_intrinsics, default=None, metavar="FX,FY,CX,CY",
                     help="known pinhole intrinsics in pixels of the input photos (held fixed)")
    sfm.add_argument("--camera-per-image", action="store_true", help="never share intrinsics between photos")
    sfm.add_argument("--fixed-principal-point", action="store_true",
                     help="never refine the principal point (default: refined for cameras shared by >= 30 photos)")
    sfm.add_argument("--seed", type=seed_type, default=0, help="seed of SfM's random sampling (default 0)")
    sfm.add_argument("--min-registered", type=min_registered_type, default=2, metavar="FRACTION|COUNT",
                     help="fail unless SfM poses this many photos: a fraction (0.8) or a count (20); default 2")
    sfm.add_argument("--verbose-colmap", action="store_true", help="show COLMAP's own log")
    vid = parser.add_argument_group("video")
    vid.add_argument("--max-frames", type=number_in(int, 2, 100_000), default=150,
                     help="keep at most this many frames (default 150)")
    vid.add_argument("--frame-selection", choices=("coverage", "even"), default="coverage",
                     help="coverage: a frame each time the view has moved enough; even: the sharpest of "
                          "max-frames equal runs (default coverage)")
    vid.add_argument("--blur-fraction", type=number_in(float, 0, 1), default=0.5,
                     help="drop frames less sharp than this fraction of the median (default 0.5)")
    vid.add_argument("--frame-stride", type=number_in(int, 1, 10_000), default=1, help="consider every k-th frame")
    data = parser.add_argument_group("datasets")
    data.add_argument("--images", default=None, help="image sub-folder to use (e.g. images_4)")
    data.add_argument("--scene", default=None, help="RealEstate10K: scene key to import (default: all)")


def run(args: argparse.Namespace) -> int:
    from ingest import ingest_any
    from ingest.formats import ImportOptions
    from ingest.photos import SfMConfig
    from ingest.video import VideoConfig

    progress = not args.quiet
    sfm = SfMConfig(max_image_size=args.max_image_size, matching=args.matching, retrieval_k=args.retrieval_k,
                    camera_model=args.camera_model,
                    intrinsics=args.intrinsics, camera_per_image=args.camera_per_image, seed=args.seed,
                    min_registered=args.min_registered,
                    **({"principal_point_min_images": 0} if args.fixed_principal_point else {}),
                    progress=progress, verbose=args.verbose_colmap,
                    **({"working_size": args.resolution} if args.resolution else {}))
    video = VideoConfig(max_frames=args.max_frames, blur_fraction=args.blur_fraction, stride=args.frame_stride,
                        frame_selection=args.frame_selection)
    options = ImportOptions(working_size=args.resolution, images=args.images, scene=args.scene, progress=progress)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda message, *a, **k: print(f"pointweave ingest: warning: {message}",
                                                              file=sys.stderr)
        scene, report = ingest_any(args.source, args.output, args.format, sfm=sfm, video=video, options=options,
                                   overwrite=args.overwrite)
    if args.json:
        print(json.dumps(report.to_dict(), indent=1))
    else:
        print(report.format_text())
        print(f"wrote {len(scene)} views to {args.output}")
    return 0
