"""The sparse 3D points kept beside a Scene, per view: what each view observes, in the Scene's world.

Two layouts, both written by ``ingest``:

- ``sparse/`` (photo folders): the COLMAP model of the SfM run, image names equal to the file names
  of the Scene's ``images/`` (``ingest.photos.write_colmap_model``); a view observes the points of
  its tracks.
- ``sparse_points.npz`` (imports with known cameras, ``ingest.triangulate``): ``xyz`` ``(P, 3)``,
  ``counts`` ``(V,)`` and the flat ``indices`` of the points each view observes, in ``scene.json``
  order.

Points are keyed by view *name*, so a :meth:`~pointweave.scene.Scene.select`-ed Scene finds its own.
Loading is cached per folder and file time (training draws thousands of samples from one Scene).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from .errors import SceneError

__all__ = ["POINTS_FILE", "COLMAP_DIR", "load_view_points", "scene_view_points", "read_points_npz", "write_points_npz"]

POINTS_FILE = "sparse_points.npz"
COLMAP_DIR = "sparse"


def write_points_npz(path: str | Path, xyz: np.ndarray, observed: list[np.ndarray]) -> None:
    """``sparse_points.npz``: ``xyz`` ``(P, 3)`` and ``observed[v]`` indices into it, views in Scene order."""
    counts = np.array([len(o) for o in observed], dtype=np.int64)
    flat = np.concatenate(observed) if observed else np.zeros(0, np.int64)
    np.savez_compressed(path, xyz=np.asarray(xyz, np.float32), counts=counts, indices=flat.astype(np.int64))


def read_points_npz(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """``(xyz (P, 3) float64, observed[v])`` of a ``sparse_points.npz``; :class:`SceneError` if malformed."""
    try:
        with np.load(path) as data:
            xyz, counts, flat = data["xyz"].astype(np.float64), data["counts"], data["indices"]
    except (OSError, ValueError, KeyError, EOFError) as err:
        raise SceneError(f"{path}: unreadable sparse points ({err}); delete it or re-run the import") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3 or counts.ndim != 1 or flat.ndim != 1 or int(counts.sum()) != len(flat) \
            or (len(flat) and (flat.min() < 0 or flat.max() >= len(xyz))) or (counts < 0).any():
        raise SceneError(f"{path}: inconsistent sparse points (xyz {xyz.shape}, counts {counts.shape}, "
                         f"indices {flat.shape}); delete it or re-run the import")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return xyz, [flat[bounds[i]:bounds[i + 1]] for i in range(len(counts))]


@functools.lru_cache(maxsize=64)
def _load(root: str, stamp: tuple) -> dict[str, np.ndarray]:
    folder = Path(root)
    npz = folder / POINTS_FILE
    if npz.is_file():
        xyz, observed = read_points_npz(npz)
        names = [v["name"] for v in json.loads((folder / "scene.json").read_text())["views"]]
        if len(observed) != len(names):
            raise SceneError(f"{npz}: points for {len(observed)} views, the Scene has {len(names)}; "
                             "delete it or re-run the import")
        return {name: xyz[idx] for name, idx in zip(names, observed, strict=True)}
    model = folder / COLMAP_DIR
    if (model / "points3D.bin").is_file() or (model / "points3D.txt").is_file():
        import PIL.Image  # noqa: F401  (first: pycolmap's own zlib breaks Pillow's PNG writer otherwise)
        import pycolmap  # lazily: only Scenes with a COLMAP model need it

        try:
            rec = pycolmap.Reconstruction(str(model))
        except Exception as err:  # pycolmap raises plain RuntimeErrors on bad files
            raise SceneError(f"{model}: unreadable COLMAP model ({err}); delete it or re-run the import") from None
        by_file = {Path(v["image"]).name: v["name"]
                   for v in json.loads((folder / "scene.json").read_text())["views"]}
        out = {}
        for image in rec.images.values():
            name = by_file.get(image.name)
            if name is None:
                continue
            ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
            out[name] = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
        return out
    return {}


def _stamp(folder: Path) -> tuple:
    paths = [folder / POINTS_FILE, folder / COLMAP_DIR / "points3D.bin", folder / COLMAP_DIR / "points3D.txt"]
    return tuple(p.stat().st_mtime_ns if p.exists() else 0 for p in paths)


def load_view_points(root: str | Path) -> dict[str, np.ndarray]:
    """``{view name: (P, 3) world points it observes}`` of the Scene folder ``root`` ({} when none)."""
    folder = Path(root)
    return _load(str(folder.resolve()), _stamp(folder))


def scene_view_points(scene, indices: list[int]) -> list[np.ndarray] | None:
    """The points each of ``scene.views[indices]`` observes (``(0, 3)`` where a view has none), or None
    when the Scene has no sparse points at all."""
    points = load_view_points(scene.root)
    if not points:
        return None
    empty = np.zeros((0, 3))
    return [points.get(scene.views[i].name, empty) for i in indices]
