"""Scene: a posed image set on disk (``scene.json`` + its images).

``scene.json`` (schema ``pointweave.scene``, version 1)::

    {
      "schema": "pointweave.scene", "version": 1,
      "provenance": {"importer": "middlebury", "source": "/path/templeR_par.txt", ...},
      "views": [
        {"name": "templeR0001", "image": "images/templeR0001.png", "width": 640, "height": 480,
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],           # pixels
         "w2c": [[...4 rows of 4...]],                          # OpenCV world-to-camera
         "near": 0.4, "far": 1.2,                               # optional, world units, z-depth
         "depth": "depths/templeR0001.npy"}                     # optional (H, W) float z-depth
      ]
    }

Paths are relative to the scene folder and may not leave it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_file
from .errors import SceneError
from .images import image_size, load_image

__all__ = ["View", "Scene", "SCHEMA", "VERSION", "validate_pose", "validate_intrinsics"]

SCHEMA = "pointweave.scene"
VERSION = 1
SCENE_FILE = "scene.json"
ROTATION_TOL = 1e-4


def validate_intrinsics(K: np.ndarray, where: str) -> None:
    """Raise :class:`SceneError` unless ``K`` is a finite pinhole matrix with positive focals."""
    if K.shape != (3, 3):
        raise SceneError(f"{where}: K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise SceneError(f"{where}: K contains NaN or inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SceneError(f"{where}: K has a non-positive focal length (fx={K[0, 0]:g}, fy={K[1, 1]:g}); "
                         "focal lengths are in pixels and must be > 0")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9) or abs(K[1, 0]) > 1e-9:
        raise SceneError(f"{where}: K must have the pinhole form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")


def validate_pose(w2c: np.ndarray, where: str) -> None:
    """Raise :class:`SceneError` unless ``w2c`` is a finite rigid 4x4 transform."""
    if w2c.shape != (4, 4):
        raise SceneError(f"{where}: w2c must be 4x4, got shape {w2c.shape}")
    if not np.all(np.isfinite(w2c)):
        raise SceneError(f"{where}: w2c contains NaN or inf")
    if not np.allclose(w2c[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SceneError(f"{where}: w2c's last row must be [0, 0, 0, 1], got {w2c[3].tolist()}")
    R = w2c[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if err > ROTATION_TOL or det < 0:
        raise SceneError(f"{where}: w2c is not rigid (|R^T R - I| = {err:.2g}, det R = {det:.3g}); "
                         "it must be a rotation and translation in OpenCV world-to-camera form")


def _inside(root: Path, rel: str, where: str) -> Path:
    if os.path.isabs(rel):
        raise SceneError(f"{where}: path {rel!r} must be relative to the scene folder")
    full = (root / rel).resolve()
    if not full.is_relative_to(root.resolve()):
        raise SceneError(f"{where}: path {rel!r} leaves the scene folder {root}")
    return full


@dataclass
class View:
    """One posed image. ``K`` ``(3, 3)`` pixels, ``w2c`` ``(4, 4)`` OpenCV, float64."""

    name: str
    image: str
    width: int
    height: int
    K: np.ndarray
    w2c: np.ndarray
    near: float | None = None
    far: float | None = None
    depth: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "image": self.image, "width": int(self.width),
                               "height": int(self.height), "K": self.K.tolist(), "w2c": self.w2c.tolist()}
        if self.near is not None:
            out["near"] = float(self.near)
        if self.far is not None:
            out["far"] = float(self.far)
        if self.depth is not None:
            out["depth"] = self.depth
        return out


def _number(value: Any, key: str, where: str, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{where}: {key!r} must be a number, got {type(value).__name__}")
    if integer and (not float(value).is_integer() or value < 1):
        raise SceneError(f"{where}: {key!r} must be a positive integer, got {value!r}")
    if not math.isfinite(value):
        raise SceneError(f"{where}: {key!r} is not finite")
    return value


def _matrix(value: Any, key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: {key!r} must be a {shape[0]}x{shape[1]} list of numbers") from None
    if array.shape != shape:
        raise SceneError(f"{where}: {key!r} must be {shape[0]}x{shape[1]}, got shape {array.shape}")
    return array


def _parse_view(entry: Any, index: int, source: Path) -> View:
    if not isinstance(entry, dict):
        raise SceneError(f"{source}: views[{index}] must be an object")
    name = entry.get("name", f"view{index}")
    where = f"{source}: view {index} ({name})"
    for key in ("image", "width", "height", "K", "w2c"):
        if key not in entry:
            raise SceneError(f"{where}: missing required key {key!r}")
    if not isinstance(entry["image"], str):
        raise SceneError(f"{where}: 'image' must be a path string")
    width = int(_number(entry["width"], "width", where, integer=True))
    height = int(_number(entry["height"], "height", where, integer=True))
    K = _matrix(entry["K"], "K", (3, 3), where)
    w2c = _matrix(entry["w2c"], "w2c", (4, 4), where)
    validate_intrinsics(K, where)
    validate_pose(w2c, where)
    near = entry.get("near")
    far = entry.get("far")
    if near is not None:
        near = float(_number(near, "near", where))
    if far is not None:
        far = float(_number(far, "far", where))
    if near is not None and near <= 0:
        raise SceneError(f"{where}: near must be > 0, got {near:g}")
    if near is not None and far is not None and not far > near:
        raise SceneError(f"{where}: far ({far:g}) must be greater than near ({near:g})")
    depth = entry.get("depth")
    if depth is not None and not isinstance(depth, str):
        raise SceneError(f"{where}: 'depth' must be a path string")
    return View(str(name), entry["image"], width, height, K, w2c, near, far, depth)


@dataclass
class Scene:
    """A posed image set rooted at ``root``. Views are in capture order."""

    root: Path
    views: list[View]
    provenance: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.views)

    @property
    def path(self) -> Path:
        return Path(self.root) / SCENE_FILE

    # ------------------------------------------------------------------ IO
    @classmethod
    def load(cls, folder: str | os.PathLike, check_images: bool = True) -> Scene:
        """Load and validate ``folder/scene.json``.

        With ``check_images`` every image must exist and have the declared size.
        Raises :class:`SceneError` naming the file and view on any problem.
        """
        root = Path(folder)
        source = root / SCENE_FILE
        if not source.is_file():
            raise SceneError(f"{source}: not found; create a Scene with `pointweave ingest` first")
        try:
            data = json.loads(source.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise SceneError(f"{source}: not valid JSON ({err})") from None
        if not isinstance(data, dict):
            raise SceneError(f"{source}: top level must be an object")
        if data.get("schema") != SCHEMA:
            raise SceneError(f"{source}: 'schema' must be {SCHEMA!r}, got {data.get('schema')!r}")
        if data.get("version") != VERSION:
            raise SceneError(f"{source}: unsupported version {data.get('version')!r} (this PointWeave reads "
                             f"version {VERSION})")
        views_data = data.get("views")
        if not isinstance(views_data, list) or not views_data:
            raise SceneError(f"{source}: 'views' must be a non-empty list")
        views = [_parse_view(entry, i, source) for i, entry in enumerate(views_data)]
        names = [v.name for v in views]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise SceneError(f"{source}: view name {dup!r} appears more than once")
        provenance = data.get("provenance", {})
        if not isinstance(provenance, dict):
            raise SceneError(f"{source}: 'provenance' must be an object")
        scene = cls(root, views, provenance)
        for i, view in enumerate(views):
            where = f"{source}: view {i} ({view.name})"
            img = _inside(root, view.image, where)
            if view.depth is not None:
                depth = _inside(root, view.depth, where)
                if check_images and not depth.is_file():
                    raise SceneError(f"{where}: depth file {view.depth!r} not found")
            if check_images:
                if not img.is_file():
                    raise SceneError(f"{where}: image {view.image!r} not found")
                h, w = image_size(img)
                if (h, w) != (view.height, view.width):
                    raise SceneError(f"{where}: image {view.image!r} is {w}x{h} but scene.json says "
                                     f"{view.width}x{view.height}; re-run the import or fix width/height")
        return scene

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "version": VERSION, "provenance": self.provenance,
                "views": [v.to_dict() for v in self.views]}

    def save(self, folder: str | os.PathLike | None = None) -> Path:
        """Write ``scene.json`` atomically into ``folder`` (default: ``root``). Images are not copied."""
        root = Path(folder) if folder is not None else Path(self.root)
        root.mkdir(parents=True, exist_ok=True)
        target = root / SCENE_FILE
        with atomic_file(target) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=1))
        return target

    # ----------------------------------------------------------- selection
    def select(self, indices: list[int]) -> Scene:
        """A Scene holding the given views (same root), in the given order."""
        for i in indices:
            if not -len(self.views) <= i < len(self.views):
                raise SceneError(f"{self.path}: view index {i} out of range (scene has {len(self.views)} views)")
        return Scene(self.root, [self.views[i] for i in indices], dict(self.provenance))

    def index_of(self, name: str) -> int:
        for i, view in enumerate(self.views):
            if view.name == name:
                return i
        raise SceneError(f"{self.path}: no view named {name!r}")

    def image_path(self, i: int) -> Path:
        return _inside(Path(self.root), self.views[i].image, f"{self.path}: view {i}")

    def load_image(self, i: int) -> np.ndarray:
        """View ``i`` as ``(H, W, 3)`` float32 RGB in [0, 1]."""
        return load_image(self.image_path(i))

    def K_array(self) -> np.ndarray:
        """``(N, 3, 3)`` intrinsics of all views."""
        return np.stack([v.K for v in self.views])

    def w2c_array(self) -> np.ndarray:
        """``(N, 4, 4)`` world-to-camera of all views."""
        return np.stack([v.w2c for v in self.views])

    def centers(self) -> np.ndarray:
        """``(N, 3)`` camera centres in world coordinates."""
        w2c = self.w2c_array()
        return -np.einsum("nji,nj->ni", w2c[:, :3, :3], w2c[:, :3, 3])
