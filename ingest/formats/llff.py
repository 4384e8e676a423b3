"""LLFF ``poses_bounds.npy``: per image a 3x5 block (c2w with columns [down, right, back, centre]
plus [H, W, focal] of the original capture) and the near/far depth bounds.

Conversion: OpenGL c2w = [col1, -col0, col2, centre], then as transforms.json. The focal is for
the original resolution (e.g. 4032x3024): it is scaled to the size of the images actually used.
LLFF's principal point is the image centre. The bounds are z-depth percentiles of the COLMAP
points, so they become near/far directly.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from pointweave.atomic import check_output

from ..convert import c2w_opengl_from_llff, w2c_from_c2w_opengl
from ..errors import IngestError
from ..report import IngestReport
from ..writer import PosedImage
from .common import Evidence, ImportOptions, finish, probe_size, sorted_images

__all__ = ["import_llff", "read_poses_bounds", "probe"]

IMAGE_FOLDERS = ("images", "images_2", "images_4", "images_8")


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> c2w OpenGL ``(N, 4, 4)``, hwf ``(N, 3)`` (original H, W, focal), bounds ``(N, 2)``."""
    try:
        # mmap: a corrupt header claiming a huge shape fails here instead of allocating it
        data = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # a .npz magic opens as a zip
        raise IngestError(f"{path}: cannot read ({type(err).__name__}: {err})") from None
    if not isinstance(data, np.ndarray):  # an .npz archive under the .npy name
        raise IngestError(f"{path}: not a .npy array (an archive?); expected LLFF's (N, 17) poses_bounds")
    if data.ndim != 2 or data.shape[1] != 17 or data.shape[0] == 0:
        raise IngestError(f"{path}: expected an (N, 17) array with N >= 1, got shape {data.shape}")
    if data.dtype.kind not in "fiu" or not np.all(np.isfinite(data)):
        raise IngestError(f"{path}: holds NaN, inf or non-numbers; re-export the LLFF poses")
    data = np.array(data, dtype=np.float64)
    blocks = data[:, :15].reshape(-1, 3, 5)
    if np.any(blocks[:, :, 4] <= 0):
        raise IngestError(f"{path}: image height, width and focal (column 5 of each 3x5 block) must be positive")
    c2w = np.stack([c2w_opengl_from_llff(b[:, :4]) for b in blocks])
    return c2w, blocks[:, :, 4], data[:, 15:17]


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for LLFF in ``folder``: a readable poses_bounds.npy and an image folder (``images``,
    the ``--images`` sub-folder, if given) holding as many images as it has cameras (None without
    poses_bounds.npy)."""
    path = folder / "poses_bounds.npy"
    if not path.is_file():
        return None
    c2w, _, _ = read_poses_bounds(path)
    images, _ = _pick_folder(folder, len(c2w), ImportOptions(images=images))
    return Evidence("llff", len(c2w), (str(path), str(images)))


def _pick_folder(root: Path, n: int, options: ImportOptions) -> tuple[Path, list[Path]]:
    names = [options.images] if options.images else list(IMAGE_FOLDERS)
    tried = []
    for name in names:
        folder = root / name
        if folder.is_dir():
            images = sorted_images(folder)
            if len(images) == n:
                return folder, images
            tried.append(f"{name} ({len(images)} images)")
    raise IngestError(f"{root}: poses_bounds.npy has {n} cameras but no image folder holds {n} images "
                      f"(found: {', '.join(tried) or 'none of ' + ', '.join(names)}); pass --images SUBDIR")


def import_llff(source: str | os.PathLike, out: str | os.PathLike, options: ImportOptions | None = None,
                overwrite: bool = False) -> tuple:
    options = options or ImportOptions()
    check_output(out, overwrite)
    source = Path(source)
    path = source if source.is_file() else source / "poses_bounds.npy"
    root = path.parent
    report = IngestReport(source=str(path), format="llff")
    with report.stage("read"):
        c2w, hwf, bounds = read_poses_bounds(path)
        folder, images = _pick_folder(root, len(c2w), options)
        report.images_found = len(images)
        posed = []
        for i, image in enumerate(images):
            size = probe_size(image, report)
            if size is None:
                continue
            h, w = size
            H0, W0, focal = hwf[i]
            sx, sy = w / W0, h / H0
            if abs(sx - sy) > 0.02 * max(sx, sy):
                raise IngestError(f"{image}: image is {w}x{h} but poses_bounds.npy is for {W0:g}x{H0:g}; "
                                  "the aspect ratios differ")
            K = np.array([[focal * sx, 0.0, w / 2.0], [0.0, focal * sy, h / 2.0], [0.0, 0.0, 1.0]])
            near, far = (float(bounds[i, 0]), float(bounds[i, 1]))
            posed.append(PosedImage(image.name, K, w2c_from_c2w_opengl(c2w[i]), w, h, source=image,
                                    suffix=image.suffix.lower(), near=near, far=far))
    provenance = {"importer": "llff", "source": str(path), "images": folder.name,
                  "convention": "LLFF [down, right, back] -> OpenGL [right, up, back] -> w2c OpenCV",
                  "options": {"working_size": options.working_size}}
    return finish(posed, out, provenance, report, options, overwrite)
