"""Walk a binary COLMAP model's records before pycolmap reads it.

pycolmap's binary reader trusts the counts in the files: a truncated or bit-flipped
``points3D.bin`` made it loop and allocate past 6 GB in 10 minutes (measured here), where a user
should get one line. This walk only checks that every record fits in the file (counts, camera
models, name terminators); the values are read by pycolmap afterwards.
"""

from __future__ import annotations

import struct
from pathlib import Path

from ..errors import IngestError

__all__ = ["check_binary_model", "CAMERA_MODEL_PARAMS"]

# COLMAP camera model id -> number of parameters (pycolmap's CameraModelId values).
CAMERA_MODEL_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16,
                       12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 2}


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise IngestError(f"{self.path}: truncated or corrupt at byte {self.pos} (reading {what}); "
                              "re-export the COLMAP model")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u64(self, what: str) -> int:
        return struct.unpack("<Q", self.take(8, what))[0]

    def count(self, what: str, min_record: int) -> int:
        n = self.u64(f"the number of {what}")
        if n * min_record > len(self.data) - self.pos:
            raise IngestError(f"{self.path}: claims {n} {what} but holds {len(self.data)} bytes; "
                              "the file is truncated or corrupt")
        return n

    def done(self) -> None:
        if self.pos != len(self.data):
            raise IngestError(f"{self.path}: {len(self.data) - self.pos} bytes after the last record; "
                              "the file is corrupt")


def _cameras(path: Path) -> None:
    r = _Reader(path)
    for k in range(r.count("cameras", 24)):
        _, model_id, w, h = struct.unpack("<IiQQ", r.take(24, f"camera {k}"))
        if model_id not in CAMERA_MODEL_PARAMS:
            raise IngestError(f"{path}: camera {k} has an unknown camera model id {model_id}")
        if not (0 < w < 1 << 20 and 0 < h < 1 << 20):
            raise IngestError(f"{path}: camera {k} has an implausible size {w}x{h}")
        r.take(8 * CAMERA_MODEL_PARAMS[model_id], f"camera {k}'s parameters")
    r.done()


def _images(path: Path) -> None:
    r = _Reader(path)
    for k in range(r.count("images", 73)):
        r.take(64, f"image {k}'s pose")
        end = r.data.find(b"\0", r.pos)
        if end < 0:
            raise IngestError(f"{path}: image {k}'s name is not terminated; the file is truncated")
        r.take(end + 1 - r.pos, f"image {k}'s name")
        r.take(24 * r.count(f"2D points of image {k}", 24), f"image {k}'s 2D points")
    r.done()


def _points(path: Path) -> None:
    r = _Reader(path)
    for k in range(r.count("3D points", 51)):
        r.take(43, f"point {k}")
        r.take(8 * r.count(f"track entries of point {k}", 8), f"point {k}'s track")
    r.done()


def check_binary_model(folder: Path) -> None:
    """Raise :class:`IngestError` naming the file when a ``.bin`` model's records do not fit."""
    for name, walk in (("cameras.bin", _cameras), ("images.bin", _images), ("points3D.bin", _points)):
        if (folder / name).is_file():
            walk(folder / name)
