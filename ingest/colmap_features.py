"""Which images of a COLMAP ``database.db`` hold features this ingest can match, and the repair of
the others in the work copy (their rows dropped, SIFT extracted here).

Checked with sqlite3 from the row counts and blob lengths alone (no blob is read): COLMAP's
matcher trusts them. Measured on an 8-photo project: keypoints deleted for half the images while
their descriptors stayed made ``match_image_pairs`` segfault in ``EstimateTwoViewGeometry``
(descriptor rows index keypoints that are not there); descriptors deleted for half the images
left those photos out as "too few matches", and for all images mapped nothing, with the
overlap advice of an SfM failure.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from .errors import IngestError

__all__ = ["DatabaseFeatures", "read_features", "repair_features"]

MAX_IMAGE_ID = 2**31 - 1  # COLMAP's pair_id = image_id1 * MAX_IMAGE_ID + image_id2 (id1 < id2)
SIFT_DIM = 128            # uint8 SIFT descriptors, the only kind pycolmap's CPU matcher reads here
KEYPOINT_COLS = (2, 4, 6)  # x, y [, scale, orientation | affine shape]: float32


@dataclass
class DatabaseFeatures:
    """What a database holds per image: ``names`` by image id, ``unusable`` image id -> why its
    features cannot be matched, ``tried`` the image pairs that went through verification (failed
    ones included) and ``verified`` those with geometric inliers."""

    names: dict[int, str]
    unusable: dict[int, str] = field(default_factory=dict)
    tried: set[tuple[int, int]] = field(default_factory=set)
    verified: int = 0

    @property
    def usable(self) -> list[int]:
        return [i for i in self.names if i not in self.unusable]

    def never_matched(self) -> list[int]:
        """Usable images that no verified (or failed) pair includes: their pairs were never tried."""
        seen = {i for pair in self.tried for i in pair}
        return [i for i in self.usable if i not in seen]

    def first_unusable(self) -> str:
        image_id, why = next(iter(self.unusable.items()))
        return f"{self.names[image_id]}: {why}"


def _why_unusable(keypoints: tuple[int, int, int] | None, descriptors: tuple[int, int, int, int] | None) -> str | None:
    """None when keypoints ``(rows, cols, bytes)`` and descriptors ``(type, rows, cols, bytes)`` match."""
    if keypoints is None or keypoints[0] <= 0:
        return "no keypoints"
    rows, cols, size = keypoints
    if cols not in KEYPOINT_COLS or size != rows * cols * 4:
        return f"keypoint rows are {size} bytes for {rows}x{cols} float32"
    if descriptors is None or descriptors[1] <= 0:
        return "keypoints without descriptors"
    kind, d_rows, d_cols, d_size = descriptors
    if kind != int(pycolmap.FeatureExtractorType.SIFT.value) or d_cols != SIFT_DIM:
        return f"descriptors of another extractor (type {kind}, {d_cols} wide), not SIFT"
    if d_rows != rows or d_size != d_rows * d_cols:
        return f"{rows} keypoints but {d_rows} descriptors"
    return None


def read_features(db: Path) -> DatabaseFeatures:
    """The features of ``db``, read-only (sqlite3 ``mode=ro``)."""
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            names = dict(con.execute("SELECT image_id, name FROM images"))
            keypoints = {i: (r, c, s) for i, r, c, s in
                         con.execute("SELECT image_id, rows, cols, length(data) FROM keypoints")}
            columns = {row[1] for row in con.execute("PRAGMA table_info(descriptors)")}
            kind = "type" if "type" in columns else "0"  # databases before COLMAP 3.12 hold SIFT only
            descriptors = {i: (t, r, c, s) for i, t, r, c, s in con.execute(
                f"SELECT image_id, {kind}, rows, cols, length(data) FROM descriptors")}
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            geometries = (list(con.execute("SELECT pair_id, rows FROM two_view_geometries"))
                          if "two_view_geometries" in tables else [])
        finally:
            con.close()
    except sqlite3.Error as err:
        raise IngestError(f"{db}: not a COLMAP database ({err})") from None
    features = DatabaseFeatures({int(i): str(n) for i, n in names.items()})
    for image_id in features.names:
        why = _why_unusable(keypoints.get(image_id), descriptors.get(image_id))
        if why:
            features.unusable[image_id] = why
    for pair_id, rows in geometries:
        features.tried.add((int(pair_id) // MAX_IMAGE_ID, int(pair_id) % MAX_IMAGE_ID))
        features.verified += int(rows > 0)
    return features


def repair_features(work_db: Path, root: Path, features: DatabaseFeatures, extraction: pycolmap.FeatureExtractionOptions
                    ) -> None:
    """Drop the unusable images' features and pairs from ``work_db`` (a copy) and extract SIFT for
    them from their photos under ``root`` (each keeps its camera in the database)."""
    bad = sorted(features.unusable)
    con = sqlite3.connect(work_db)
    try:
        marks = ",".join("?" * len(bad))
        con.execute(f"DELETE FROM keypoints WHERE image_id IN ({marks})", bad)
        con.execute(f"DELETE FROM descriptors WHERE image_id IN ({marks})", bad)
        for table in ("matches", "two_view_geometries"):
            con.execute(f"DELETE FROM {table} WHERE pair_id / {MAX_IMAGE_ID} IN ({marks}) "
                        f"OR pair_id % {MAX_IMAGE_ID} IN ({marks})", bad + bad)
        con.commit()
    finally:
        con.close()
    pycolmap.extract_features(work_db, root, image_names=[features.names[i] for i in bad],
                              extraction_options=extraction, device=pycolmap.Device.cpu)
