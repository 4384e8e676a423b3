"""A Scene -> a GPU trainer's dataset: nerfstudio ``transforms.json`` or a COLMAP text model (gsplat).

The reverse of the importers: PointWeave's conventions (OpenCV world-to-camera ``w2c``, pinhole pixel
``K`` with pixel centres at +0.5) are converted here, at the edge, and nowhere else.

- ``nerfstudio``: ``transforms.json`` as nerfstudio's ``colmap_to_json`` writes it: per frame an
  OpenGL camera-to-world ``transform_matrix`` (``c2w = inverse(w2c)``, then the y and z columns
  negated), ``file_path`` ``images/<name>``; intrinsics ``fl_x fl_y cx cy w h`` at the top level when
  every view shares them, else per frame; ``camera_model`` ``PINHOLE`` (a Scene holds undistorted
  pinhole cameras only: ingest undistorts every distorted input); ``applied_transform`` is the
  identity, because the poses stay in the Scene's input world (nerfstudio's own converter also
  swaps world axes and records that swap there; we do not swap); ``ply_file_path``
  ``sparse_pc.ply`` with the Scene's SfM points when it has any (splatfacto initialises from them).
- ``colmap``: ``sparse/0/{cameras,images,points3D}.txt``: one PINHOLE camera (``fx fy cx cy``) per
  distinct size and intrinsics; per image ``qw qx qy qz tx ty tz`` of the world-to-camera pose
  (COLMAP's ``cam_from_world`` is our OpenCV ``w2c`` unchanged) and an empty 2D-points line; the
  SfM points with empty tracks (a Scene keeps no 2D keypoints). gsplat's ``simple_trainer.py`` and
  ``pycolmap.Reconstruction`` read it.

Both copy the photos into ``images/`` (hard links when on the same file system) and write into a
temporary sibling folder that is renamed into place only when complete.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointweave.atomic import atomic_dir, check_output
from pointweave.scene import Scene
from pointweave.scene_points import COLMAP_DIR, POINTS_FILE, read_points_npz

from .errors import IngestError

__all__ = ["FORMATS", "ExportResult", "export_dataset", "c2w_opengl_from_w2c", "w2c_from_c2w_opengl_exact",
           "scene_points", "write_points_ply", "nerfstudio_transforms", "colmap_text_model"]

FORMATS = ("nerfstudio", "colmap")
PLY_NAME = "sparse_pc.ply"
GREY = 128
# OpenCV camera axes (x right, y down, z forward) -> OpenGL (x right, y up, looking along -z)
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class ExportResult:
    format: str
    frames: int
    points: int
    path: Path

    def to_dict(self) -> dict:
        return {"format": self.format, "frames": self.frames, "points": self.points, "path": str(self.path)}


# ------------------------------------------------------------------ conventions
def c2w_opengl_from_w2c(w2c: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera ``(4, 4)`` -> OpenGL camera-to-world ``(4, 4)`` (nerfstudio's
    ``transform_matrix``): the closed-form rigid inverse, then the y and z columns negated."""
    w2c = np.asarray(w2c, dtype=np.float64)
    R, t = w2c[:3, :3], w2c[:3, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return c2w @ _FLIP_YZ


def w2c_from_c2w_opengl_exact(c2w: np.ndarray) -> np.ndarray:
    """The exact inverse of :func:`c2w_opengl_from_w2c` (no re-orthonormalisation)."""
    c2w = np.asarray(c2w, dtype=np.float64) @ _FLIP_YZ
    R, C = c2w[:3, :3], c2w[:3, 3]
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ C
    return w2c


def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def _pinhole(scene: Scene, i: int) -> tuple[int, int, float, float, float, float]:
    view = scene.views[i]
    K = view.K
    if abs(K[0, 1]) > 1e-9:
        raise IngestError(f"{scene.path}: view {i} ({view.name}) has a skewed K (s={K[0, 1]:g}), which neither "
                          "transforms.json nor a COLMAP PINHOLE camera can hold; re-ingest it without skew")
    return int(view.width), int(view.height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _num(x: float) -> str:
    return repr(float(x))  # shortest round-trip text: w2c and K read back exactly


# ------------------------------------------------------------------ points
def scene_points(scene: Scene) -> tuple[np.ndarray, np.ndarray | None]:
    """All sparse points kept beside the Scene: ``(xyz (P, 3) float64, rgb (P, 3) uint8 or None)``.

    ``sparse_points.npz`` (imports with known cameras) has no colours; a ``sparse/`` COLMAP model
    (photo folders) gives each point its colour. ``(0, 3)`` when the Scene has no points.
    """
    root = Path(scene.root)
    npz = root / POINTS_FILE
    if npz.is_file():
        xyz, _ = read_points_npz(npz)
        return xyz, None
    model = root / COLMAP_DIR
    if (model / "points3D.bin").is_file() or (model / "points3D.txt").is_file():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(model))
        except Exception as err:  # pycolmap raises plain RuntimeErrors on bad files
            raise IngestError(f"{model}: unreadable COLMAP model ({err}); delete it or re-run the import") from None
        ids = sorted(rec.points3D)
        xyz = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
        rgb = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
        return xyz, rgb
    return np.zeros((0, 3)), None


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
    """Binary little-endian PLY: ``x y z`` double, ``red green blue`` uchar (grey without colours)."""
    xyz = np.asarray(xyz, dtype="<f8").reshape(-1, 3)
    rgb = np.full((len(xyz), 3), GREY, np.uint8) if rgb is None else np.asarray(rgb, np.uint8).reshape(-1, 3)
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by pointweave export-dataset\n"
              f"element vertex {len(xyz)}\nproperty double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    record = np.dtype([("xyz", "<f8", 3), ("rgb", "u1", 3)])
    data = np.empty(len(xyz), record)
    data["xyz"], data["rgb"] = xyz, rgb
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())


# ------------------------------------------------------------------ images
def _image_names(scene: Scene) -> list[str]:
    """File names under ``images/``, one per view: the Scene's own names, made unique."""
    names, used = [], set()
    for view in scene.views:
        name = Path(view.image).name
        stem, suffix, k = Path(name).stem, Path(name).suffix, 1
        while name.lower() in used:
            name, k = f"{stem}_{k}{suffix}", k + 1
        used.add(name.lower())
        names.append(name)
    return names


def _place_images(scene: Scene, names: list[str], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        source, target = scene.image_path(i), folder / name
        try:
            os.link(source, target)  # same file system: no copy
        except OSError:
            shutil.copy2(source, target)


# ------------------------------------------------------------------ formats
def nerfstudio_transforms(scene: Scene, names: list[str], has_points: bool) -> dict:
    """The ``transforms.json`` object of ``scene`` (frames in Scene order)."""
    cameras = [_pinhole(scene, i) for i in range(len(scene))]
    shared = len(set(cameras)) == 1
    keys = ("w", "h", "fl_x", "fl_y", "cx", "cy")
    out: dict = {"camera_model": "PINHOLE"}
    if shared:
        out.update(dict(zip(keys, cameras[0], strict=True)))
    frames = []
    for i, view in enumerate(scene.views):
        frame = {"file_path": f"images/{names[i]}", "transform_matrix": c2w_opengl_from_w2c(view.w2c).tolist()}
        if not shared:
            frame.update(dict(zip(keys, cameras[i], strict=True)))
        frames.append(frame)
    out["frames"] = frames
    out["applied_transform"] = np.eye(4)[:3].tolist()
    if has_points:
        out["ply_file_path"] = PLY_NAME
    return out


def colmap_text_model(scene: Scene, names: list[str], xyz: np.ndarray, rgb: np.ndarray | None) -> dict[str, str]:
    """``{file name: text}`` of the COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``)."""
    camera_ids: dict[tuple, int] = {}
    image_lines = []
    for i, view in enumerate(scene.views):
        cam = _pinhole(scene, i)
        cid = camera_ids.setdefault(cam, len(camera_ids) + 1)
        q = _quaternion_wxyz(view.w2c[:3, :3])
        t = view.w2c[:3, 3]
        image_lines.append(" ".join([str(i + 1), *map(_num, q), *map(_num, t), str(cid), names[i]]))
        image_lines.append("")  # no 2D points: a Scene keeps no keypoints
    cameras = [f"{cid} PINHOLE {w} {h} {_num(fx)} {_num(fy)} {_num(cx)} {_num(cy)}"
               for (w, h, fx, fy, cx, cy), cid in camera_ids.items()]
    rgb = np.full((len(xyz), 3), GREY, np.uint8) if rgb is None else rgb
    points = [f"{k + 1} {_num(p[0])} {_num(p[1])} {_num(p[2])} {c[0]} {c[1]} {c[2]} 0"
              for k, (p, c) in enumerate(zip(xyz, rgb, strict=True))]
    return {
        "cameras.txt": "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, "
                       f"PARAMS[]\n# Number of cameras: {len(cameras)}\n" + "".join(f"{c}\n" for c in cameras),
        "images.txt": "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, "
                      "CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                      f"# Number of images: {len(scene)}, mean observations per image: 0\n"
                      + "".join(f"{line}\n" for line in image_lines),
        "points3D.txt": "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, "
                        f"TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: {len(points)}, mean track "
                        "length: 0\n" + "".join(f"{p}\n" for p in points),
    }


def export_dataset(scene: Scene, out: str | os.PathLike, fmt: str, overwrite: bool = False) -> ExportResult:
    """Write ``scene`` as a ``fmt`` (:data:`FORMATS`) dataset folder ``out``, atomically.

    Poses stay in the Scene's input world (``applied_transform`` is the identity). Raises
    :class:`IngestError` on an unknown format or a camera the format cannot hold and
    :class:`~pointweave.errors.OutputExistsError` for an existing ``out`` without ``overwrite``.
    """
    if fmt not in FORMATS:
        raise IngestError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    out = check_output(out, overwrite)
    if out.resolve() == Path(scene.root).resolve() or Path(scene.root).resolve().is_relative_to(out.resolve()):
        raise IngestError(f"{out}: the output would replace the Scene it exports; choose another folder")
    for i in range(len(scene)):
        _pinhole(scene, i)  # refuse before any work
    names = _image_names(scene)
    xyz, rgb = scene_points(scene)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        _place_images(scene, names, tmp / "images")
        if fmt == "nerfstudio":
            if len(xyz):
                write_points_ply(tmp / PLY_NAME, xyz, rgb)
            (tmp / "transforms.json").write_text(json.dumps(nerfstudio_transforms(scene, names, len(xyz) > 0),
                                                            indent=2))
        else:
            model = tmp / "sparse" / "0"
            model.mkdir(parents=True)
            for name, text in colmap_text_model(scene, names, xyz, rgb).items():
                (model / name).write_text(text)
    return ExportResult(fmt, len(scene), len(xyz), out)
