"""DTU as prepared by IDR / NeuS / MVSNet-style loaders: ``cameras.npz`` with ``world_mat_i``
(the 4x4 projection ``K [R | t]``) and ``scale_mat_i`` (unit sphere -> world), images in ``image/``.

The Scene uses IDR's normalized world (``P = world_mat @ scale_mat``: the object inside the unit
sphere), so near/far follow from each camera's distance to the origin. P is split into K, R, t
by an RQ decomposition with the signs fixed so that K has a positive diagonal and R is a rotation.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import scipy.linalg

from pointweave.atomic import check_output

from ..convert import rigid_w2c
from ..errors import IngestError
from ..report import IngestReport
from ..writer import PosedImage
from .common import Evidence, ImportOptions, find_images_dir, finish, probe_size, sorted_images

__all__ = ["import_dtu", "decompose_projection", "CAMERA_FILES", "read_cameras", "probe"]

CAMERA_FILES = ("cameras.npz", "cameras_sphere.npz", "cameras_large.npz")


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(3, 4)`` or ``(4, 4)`` projection (any scale or sign) -> pixel K ``(3, 3)``, w2c ``(4, 4)``.

    Raises ValueError when the left 3x3 block is singular.
    """
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, np.abs(M).max()) ** 3:
        raise ValueError("projection matrix has a singular 3x3 block")
    K, R = scipy.linalg.rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    if np.linalg.det(R) < 0:  # P is only defined up to scale, sign included
        R, P = -R, -P
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], rigid_w2c(R, t)


def _index(key: str) -> int:
    return int(re.findall(r"\d+", key)[-1])


def read_cameras(path: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    """``cameras.npz`` -> its arrays and the ``world_mat_<i>`` keys in index order."""
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise IngestError(f"{path}: a single array, not an .npz archive of world_mat_<i> arrays")
        with archive:
            data = {k: archive[k] for k in archive.files}
    except IngestError:
        raise
    except Exception as err:  # numpy raises OSError, ValueError, EOFError, BadZipFile, ... on foreign files
        raise IngestError(f"{path}: cannot read ({type(err).__name__}: {err})") from None
    keys = sorted((k for k in data if re.fullmatch(r"world_mat_\d+", k)), key=_index)
    if not keys:
        raise IngestError(f"{path}: no world_mat_<i> arrays")
    return data, keys


def camera_file(folder: Path) -> Path | None:
    """The first of :data:`CAMERA_FILES` present that reads (else the first present, else None)."""
    present = [folder / f for f in CAMERA_FILES if (folder / f).is_file()]
    for path in present:
        try:
            read_cameras(path)
            return path
        except IngestError:
            continue
    return present[0] if present else None


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for DTU / IDR in ``folder``: a readable camera archive and as many images (in
    ``images``, the ``--images`` sub-folder, if given)."""
    path = camera_file(folder)
    if path is None:
        return None
    _, keys = read_cameras(path)
    images = find_images_dir(folder, ImportOptions(images=images), ("image", "images", "rgb"), "DTU")
    n = len(sorted_images(images))
    if n != len(keys):
        raise IngestError(f"{path}: {len(keys)} cameras but {n} images in {images}")
    return Evidence("dtu", n, (str(path), str(images)))


def import_dtu(source: str | os.PathLike, out: str | os.PathLike, options: ImportOptions | None = None,
               overwrite: bool = False) -> tuple:
    options = options or ImportOptions()
    check_output(out, overwrite)
    source = Path(source)
    if source.is_file():
        path, root = source, source.parent
    else:
        root = source
        path = camera_file(root)
        if path is None:
            raise IngestError(f"{root}: no cameras.npz (DTU/IDR format)")
    report = IngestReport(source=str(path), format="dtu")
    with report.stage("read"):
        data, keys = read_cameras(path)
        folder = find_images_dir(root, options, ("image", "images", "rgb"), "DTU")
        images = sorted_images(folder)
        if len(images) != len(keys):
            raise IngestError(f"{path}: {len(keys)} cameras but {len(images)} images in {folder}")
        report.images_found = len(images)
        normalized = all(f"scale_mat_{_index(k)}" in data for k in keys)
        posed = []
        for key, image in zip(keys, images, strict=True):
            i = _index(key)
            P = np.asarray(data[key], dtype=np.float64) if data[key].dtype.kind in "fiu" else np.zeros(0)
            S = data.get(f"scale_mat_{i}") if normalized else None
            if P.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(P)):
                raise IngestError(f"{path}: {key} must be a finite 3x4 or 4x4 projection, got shape {P.shape}")
            if S is not None:
                S = np.asarray(S, dtype=np.float64) if S.dtype.kind in "fiu" else np.zeros(0)
                if S.shape != (4, 4) or not np.all(np.isfinite(S)):
                    raise IngestError(f"{path}: scale_mat_{i} must be a finite 4x4 matrix, got shape {S.shape}")
                P = (P if P.shape == (4, 4) else np.vstack([P, [0.0, 0.0, 0.0, 1.0]])) @ S
            try:
                K, w2c = decompose_projection(P)
            except ValueError as err:
                raise IngestError(f"{path}: {key}: {err}") from None
            size = probe_size(image, report)
            if size is None:
                continue
            h, w = size
            near = far = None
            if normalized:
                # The object lies in the unit sphere of this frame.
                dist = float(np.linalg.norm(w2c[:3, 3]))
                near, far = max(dist - 1.0, 0.05 * dist), dist + 1.0
            posed.append(PosedImage(image.name, K, w2c, w, h, source=image, suffix=image.suffix.lower(),
                                    near=near, far=far))
    provenance = {"importer": "dtu", "source": str(path), "images": folder.name,
                  "world": "IDR normalized (world_mat @ scale_mat, object in the unit sphere)" if normalized
                  else "world_mat frame",
                  "options": {"working_size": options.working_size}}
    return finish(posed, out, provenance, report, options, overwrite)
