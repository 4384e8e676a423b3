"""The options of photo-folder and video ingest by structure from motion (:class:`SfMConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import pycolmap

from .errors import IngestError
from .nearfar import NearFarConfig

__all__ = ["SfMConfig", "Matching", "MATCHING_MODES", "CameraModel"]

#: How image pairs are chosen for matching (:func:`ingest.sfm.choose_matching`).
Matching = Literal["auto", "exhaustive", "sequential", "retrieval"]
MATCHING_MODES: tuple[Matching, ...] = get_args(Matching)
#: COLMAP's camera models (``pycolmap.CameraModelId`` without ``INVALID``); the one self-calibrated.
CameraModel = Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL",
                      "RADIAL_FISHEYE", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV", "FOV", "THIN_PRISM_FISHEYE",
                      "RAD_TAN_THIN_PRISM_FISHEYE", "SIMPLE_DIVISION", "DIVISION", "SIMPLE_FISHEYE", "FISHEYE",
                      "EUCM", "EQUIRECTANGULAR"]


@dataclass
class SfMConfig:
    """Options of photo-folder ingest. Sizes are long-side pixels."""

    max_image_size: int = 1600
    """Long side of the copies SfM runs on (``--max-image-size``); larger photos are downscaled."""
    working_size: int | None = 1024
    """Long side of the images the Scene is written at; None keeps the SfM size."""
    matching: Matching = "auto"
    """``auto``: exhaustive up to ``exhaustive_max_images`` photos, beyond that sequential for ordered
    (numbered) frames and retrieval for unordered photos; or always ``exhaustive`` / ``sequential`` /
    ``retrieval`` (each photo with its ``retrieval_k`` most similar photos by a vocabulary learned from
    the capture, and its name neighbours; :mod:`ingest.retrieval`)."""
    exhaustive_max_images: int = 60
    """The most photos ``auto`` matches exhaustively."""
    retrieval_k: int = 20
    """Retrieval matching: each photo with this many most similar photos (plus two name neighbours either
    side); ``k`` of at least the photo count less one matches every pair."""
    sequential_overlap: int = 10
    """Sequential matching: each frame with its next this many frames (and frames ``2^k`` ahead)."""
    camera_model: CameraModel = "SIMPLE_RADIAL"
    """The COLMAP camera model self-calibrated (ignored with ``intrinsics``)."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Known ``(fx, fy, cx, cy)`` in pixels of the input photos (EXIF-upright); they are scaled with the
    photos and held fixed (PINHOLE), which is more accurate than self-calibration."""
    camera_per_image: bool = False
    """Never share intrinsics between photos (default: photos of one size, EXIF camera and folder share)."""
    max_num_features: int = 8192
    """SIFT features per image at most."""
    peak_threshold: float = 0.02 / 3
    """SIFT's peak threshold (COLMAP's default); lower finds more features on flat photos."""
    guided_matching: bool = False
    """Guided matching in the first pass; opt-in since it multiplies the matching time."""
    affine_dsp: bool = False
    """SIFT with affine shape estimation and domain-size pooling (COLMAP's option for wide baselines and
    viewpoint change)."""
    max_ratio: float = 0.8
    """Lowe's ratio test (COLMAP's default)."""
    relaxed_retry: bool = True
    """When mapping leaves photos out, map again with relaxed thresholds and keep the larger model."""
    structure_less_fallback: bool = False
    """The relaxed retry also registers photos from 2D-2D matches when no pose can be found from 2D-3D ones
    (COLMAP 4's structure-less fallback)."""
    wide_baseline_retry: bool = True
    """When photos are still left out: match again with a looser ratio test (0.9) and guided matching, map
    with the relaxed options and the structure-less fallback, keep the larger model. Captures that register
    fully never pay for it."""
    wide_baseline_max_exhaustive: int = 60
    """No wide-baseline pass after an exhaustive first pass over more photos than this: mapping that many
    again is slow and gains few photos. After a sequential first pass the wide pass matches exhaustively,
    which is what rescues captures whose file order is not their path."""
    principal_point_min_images: int = 30
    """A final bundle adjustment also refines the principal point for cameras shared by at least this many
    registered photos (0: never); fewer photos do not pin it down."""
    min_registered: int | float = 2
    """Registered photos demanded (``--min-registered``): an int is a count, a float in (0, 1] a fraction of
    the readable photos. 2 (the default) accepts any model that poses two photos."""
    seed: int = 0
    """Seed of SfM's random sampling (RANSAC, mapping)."""
    num_threads: int = -1
    """COLMAP's threads (-1: all cores)."""
    near_far: NearFarConfig = field(default_factory=NearFarConfig)
    """How each view's near/far come from the sparse points it sees."""
    progress: bool = True
    """Show progress bars."""
    verbose: bool = False
    """Show COLMAP's own log."""

    def __post_init__(self) -> None:
        if self.matching not in MATCHING_MODES:
            raise IngestError(f"--matching must be one of {', '.join(MATCHING_MODES)}, got {self.matching!r}")
        if self.retrieval_k < 1:
            raise IngestError(f"--retrieval-k must be at least 1, got {self.retrieval_k}")
        if self.max_image_size < 64:
            raise IngestError(f"--max-image-size must be at least 64 px, got {self.max_image_size}")
        models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
        if self.camera_model not in models:
            raise IngestError(f"--camera-model must be a COLMAP model ({', '.join(models)}), got {self.camera_model!r}")
        need = self.min_registered
        if isinstance(need, bool) or not isinstance(need, (int, float)) or (
                isinstance(need, float) and not 0.0 < need <= 1.0) or (isinstance(need, int) and need < 1):
            raise IngestError(f"--min-registered must be a fraction in (0, 1] (e.g. 0.8) or a count >= 1 "
                              f"(e.g. 20), got {need!r}")
        if self.intrinsics is not None and (len(self.intrinsics) != 4 or min(self.intrinsics[:2]) <= 0):
            raise IngestError(f"--intrinsics must be fx,fy,cx,cy with positive focals, got {self.intrinsics}")
