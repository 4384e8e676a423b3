"""NeRF / instant-ngp / nerfstudio ``transforms.json``: c2w in OpenGL axes, shared or per-frame
intrinsics, optional OpenCV (or fisheye) distortion.

Conversion: ``w2c = inverse(c2w @ diag(1, -1, -1, 1))``. Distorted frames are undistorted with
COLMAP's undistorter (the same one the SfM path uses) so the Scene holds pinhole K only.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from pointweave.atomic import check_output
from pointweave.images import load_image

from ..convert import w2c_from_c2w_opengl
from ..errors import IngestError
from ..report import IngestReport
from ..undistort import camera_from_opencv, pinhole_K, undistort_image, undistorted_camera
from ..writer import PosedImage
from .common import Evidence, ImportOptions, finish, probe_size

__all__ = ["import_transforms_json", "find_transforms", "frame_camera", "probe"]

_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def find_transforms(folder: Path) -> list[Path]:
    """``transforms.json``, else the Blender splits ``transforms_{train,val,test}.json``."""
    if (folder / "transforms.json").is_file():
        return [folder / "transforms.json"]
    splits = [folder / f"transforms_{s}.json" for s in ("train", "val", "test")]
    found = [p for p in splits if p.is_file()]
    if not found:
        raise IngestError(f"{folder}: no transforms.json")
    return found


def _resolve_image(root: Path, file_path: str, where: str = "") -> Path:
    if not isinstance(file_path, str) or not file_path:
        raise IngestError(f"{where}: 'file_path' must be a path string, got {file_path!r}")
    path = (root / file_path).resolve()
    if not path.is_relative_to(root.resolve()):
        # a dataset file must not make us read (and copy) files from elsewhere on the disk
        raise IngestError(f"{where}: file_path {file_path!r} leaves the dataset folder {root}")
    if path.suffix:
        return path
    for suffix in (".png", ".jpg", ".jpeg", ".exr"):
        if path.with_suffix(suffix).is_file():
            return path.with_suffix(suffix)
    return path


def frame_camera(meta: dict, frame: dict, width: int, height: int, where: str):
    """The COLMAP camera of one frame at the actual image size ``(width, height)``.

    Frame keys override the file's; focal from ``fl_x`` or ``camera_angle_x``. If the file's
    ``w``/``h`` differ from the image (downscaled copies), intrinsics scale with the image.
    """
    def get(key, default=None):
        return frame.get(key, meta.get(key, default))

    w_decl = float(get("w", width))
    h_decl = float(get("h", height))
    fx = get("fl_x")
    if fx is None:
        angle = get("camera_angle_x")
        if angle is None:
            raise IngestError(f"{where}: no focal length (fl_x or camera_angle_x)")
        fx = 0.5 * w_decl / math.tan(0.5 * float(angle))
    fy = get("fl_y")
    if fy is None:
        angle_y = get("camera_angle_y")
        fy = 0.5 * h_decl / math.tan(0.5 * float(angle_y)) if angle_y is not None else fx
    cx = float(get("cx", w_decl / 2.0))
    cy = float(get("cy", h_decl / 2.0))
    sx, sy = width / w_decl, height / h_decl
    dist = {k: float(get(k, 0.0)) for k in _DISTORTION}
    fisheye = str(get("camera_model", "OPENCV")).upper() == "OPENCV_FISHEYE"
    return camera_from_opencv(width, height, float(fx) * sx, float(fy) * sy, cx * sx, cy * sy,
                              fisheye=fisheye, **dist)


def read_frames(path: Path) -> tuple[dict, list[dict]]:
    """The file's top-level object and its frames, each checked for ``file_path`` (a string), a
    finite 4x4 / 3x4 ``transform_matrix`` and a focal length (the file's or the frame's)."""
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise IngestError(f"{path}: not valid JSON ({err})") from None
    except OSError as err:
        raise IngestError(f"{path}: cannot read ({err.strerror or err})") from None
    if not isinstance(meta, dict):
        raise IngestError(f"{path}: must hold a JSON object with a 'frames' list, got {type(meta).__name__}")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise IngestError(f"{path}: no 'frames' list")
    for k, frame in enumerate(frames):
        where = f"{path}: frame {k}"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise IngestError(f"{where}: needs 'file_path' and 'transform_matrix'")
        if not isinstance(frame["file_path"], str) or not frame["file_path"]:
            raise IngestError(f"{where}: 'file_path' must be a path string, got {frame['file_path']!r}")
        try:
            c2w = np.array(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            c2w = np.zeros(0)
        if c2w.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(c2w)):
            raise IngestError(f"{where}: transform_matrix must be a finite 4x4 matrix")
        if all(frame.get(key, meta.get(key)) is None for key in ("fl_x", "camera_angle_x")):
            raise IngestError(f"{where}: no focal length (fl_x or camera_angle_x)")
    return meta, frames


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for transforms.json in ``folder`` (None when there is no such file).
    ``images`` (``--images``) is not used: the dataset's own files name their images.
    """
    names = ("transforms.json", "transforms_train.json", "transforms_val.json", "transforms_test.json")
    if not any((folder / n).is_file() for n in names):
        return None
    files = find_transforms(folder)
    present = listed = 0
    for path in files:
        _, frames = read_frames(path)
        listed += len(frames)
        for k, frame in enumerate(frames):
            present += _resolve_image(path.parent, frame["file_path"], f"{path}: frame {k}").is_file()
    if not present:
        raise IngestError(f"{files[0]}: none of the {listed} listed images exist")
    return Evidence("transforms_json", present, tuple(str(p) for p in files))


def import_transforms_json(source: str | os.PathLike, out: str | os.PathLike,
                           options: ImportOptions | None = None, overwrite: bool = False) -> tuple:
    options = options or ImportOptions()
    check_output(out, overwrite)
    source = Path(source)
    files = [source] if source.is_file() else find_transforms(source)
    report = IngestReport(source=str(files[0] if len(files) == 1 else source), format="transforms_json")
    posed = []
    distorted = 0
    with report.stage("read"):
        for path in files:
            meta, frames = read_frames(path)
            report.images_found += len(frames)
            for k, frame in enumerate(frames):
                where = f"{path}: frame {k}"
                image_path = _resolve_image(path.parent, frame["file_path"], where)
                if not image_path.is_file():
                    report.skip(image_path, f"listed in {path.name} but missing")
                    continue
                w2c = w2c_from_c2w_opengl(np.array(frame["transform_matrix"], dtype=np.float64))
                size = probe_size(image_path, report)
                if size is None:
                    continue
                h, w = size
                try:
                    camera = frame_camera(meta, frame, w, h, where)
                except (TypeError, ValueError, ZeroDivisionError, OverflowError):
                    raise IngestError(f"{where}: intrinsics (fl_x, camera_angle_x, cx, cy, w, h, k1...) must "
                                      "be numbers") from None
                pinhole = undistorted_camera(camera)
                if pinhole is not camera:
                    distorted += 1

                    def pixels(image_path=image_path, camera=camera):
                        return undistort_image(load_image(image_path), camera)[0]
                else:
                    pixels = None
                name = str(Path(frame["file_path"]).with_suffix("").as_posix()).lstrip("./") or f"frame{k}"
                posed.append(PosedImage(name, pinhole_K(pinhole), w2c, pinhole.width, pinhole.height,
                                        source=image_path, pixels=pixels,
                                        suffix=image_path.suffix.lower()))
    if not posed:
        raise IngestError(f"{files[0]}: none of the listed images exist")
    report.details["undistorted_views"] = distorted
    provenance = {"importer": "transforms_json", "source": [str(p) for p in files],
                  "convention": "c2w OpenGL -> w2c OpenCV", "undistorted_views": distorted,
                  "options": {"working_size": options.working_size}}
    return finish(posed, out, provenance, report, options, overwrite)
