"""Middlebury multi-view stereo sets (Seitz et al. 2006): ``*_par.txt`` beside the images.

Per line ``name k11..k33 r11..r33 t1 t2 t3`` with ``P = K [R | t]``: already OpenCV world-to-camera
and pixel K, so the conversion is a reshape. The README's bounding box, when present, gives
near/far (the depths of its corners), since these sets ship no points.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from pointweave.atomic import check_output

from ..convert import rigid_w2c
from ..errors import IngestError
from ..nearfar import near_far_from_depths, point_depths
from ..report import IngestReport
from ..writer import PosedImage
from .common import Evidence, ImportOptions, finish, probe_size

__all__ = ["import_middlebury", "read_par", "read_bounding_box", "find_par", "probe"]


def find_par(folder: Path) -> Path:
    """The folder's ``*_par.txt``; with several, the one that parses with the most images present
    (a stray or broken second file is passed over)."""
    pars = sorted(folder.glob("*_par.txt"))
    if not pars:
        raise IngestError(f"{folder}: no *_par.txt camera file (Middlebury format)")
    if len(pars) == 1:
        return pars[0]
    scored = []
    for par in pars:
        try:
            scored.append((sum((folder / name).is_file() for name, _, _ in read_par(par)), par))
        except IngestError:
            continue
    best = max((n for n, _ in scored), default=0)
    winners = [par for n, par in scored if n == best and n > 0]
    if len(winners) != 1:
        raise IngestError(f"{folder}: several *_par.txt files ({', '.join(p.name for p in pars)}) and "
                          f"{'none' if not winners else 'more than one'} poses images here; keep one per folder")
    return winners[0]


def read_par(path: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``*_par.txt`` -> ``[(image name, K (3, 3), w2c (4, 4))]``."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise IngestError(f"{path}: not a text file (Middlebury cameras are one text line per image)") from None
    lines = [ln.split() for ln in text.splitlines() if ln.strip()]
    if lines and len(lines[0]) == 1:
        lines = lines[1:]  # the first line holds the number of images
    out = []
    for k, tokens in enumerate(lines, start=1):
        if len(tokens) != 22:
            raise IngestError(f"{path}: camera line {k} has {len(tokens)} fields, expected 22 "
                              "(name, K 3x3, R 3x3, t 3)")
        try:
            values = np.array([float(v) for v in tokens[1:]])
        except ValueError:
            raise IngestError(f"{path}: camera line {k} holds a non-number") from None
        if not np.all(np.isfinite(values)):
            raise IngestError(f"{path}: camera line {k} holds NaN or inf")
        K = values[:9].reshape(3, 3)
        R = values[9:18].reshape(3, 3)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise IngestError(f"{path}: camera line {k} ({tokens[0]}): R is not a rotation")
        out.append((tokens[0], K, rigid_w2c(R, values[18:21])))
    if not out:
        raise IngestError(f"{path}: no camera lines")
    return out


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for Middlebury in ``folder``: one parseable ``*_par.txt`` whose images exist.
    ``images`` (``--images``) is not used: the dataset's own files name their images.
    """
    if not any(folder.glob("*_par.txt")):
        return None
    par = find_par(folder)
    cameras = read_par(par)
    present = sum((folder / name).is_file() for name, _, _ in cameras)
    if not present:
        raise IngestError(f"{par}: none of its {len(cameras)} images exist beside it")
    return Evidence("middlebury", present, (str(par),))


_TRIPLE = re.compile(r"\(\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s*\)")


def read_bounding_box(folder: Path) -> np.ndarray | None:
    """``(2, 3)`` min/max corners from the README's "bounding box" lines, or None."""
    for readme in sorted(folder.glob("README*")):
        text = readme.read_text(errors="replace")
        where = text.lower().find("bounding box")
        if where < 0:
            continue
        triples = _TRIPLE.findall(text[where:])
        if len(triples) >= 2:
            return np.array(triples[:2], dtype=np.float64)
    return None


def _box_corners(box: np.ndarray) -> np.ndarray:
    return np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def import_middlebury(source: str | os.PathLike, out: str | os.PathLike, options: ImportOptions | None = None,
                      overwrite: bool = False) -> tuple:
    options = options or ImportOptions()
    check_output(out, overwrite)
    source = Path(source)
    folder = source if source.is_dir() else source.parent
    par = source if source.is_file() else find_par(folder)
    report = IngestReport(source=str(par), format="middlebury")
    with report.stage("read"):
        cameras = read_par(par)
        box = read_bounding_box(folder)
        corners = None if box is None else _box_corners(box)
        posed = []
        report.images_found = len(cameras)
        for name, K, w2c in cameras:
            path = folder / name
            if not path.is_file():
                report.skip(path, "listed in the camera file but missing")
                continue
            size = probe_size(path, report)
            if size is None:
                continue
            h, w = size
            near = far = None
            if corners is not None:
                nf = near_far_from_depths(point_depths(corners, w2c), options.near_far.__class__(
                    low=0.0, high=100.0, margin=options.near_far.margin))
                if nf is not None:
                    near, far = nf
            posed.append(PosedImage(name, K, w2c, w, h, source=path, suffix=path.suffix.lower(),
                                    near=near, far=far))
    if len(posed) < 1:
        raise IngestError(f"{par}: none of the listed images exist beside it")
    provenance = {"importer": "middlebury", "source": str(par),
                  "bounding_box": None if box is None else box.tolist(),
                  "options": {"working_size": options.working_size}}
    return finish(posed, out, provenance, report, options, overwrite)
