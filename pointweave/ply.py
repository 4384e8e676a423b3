"""PointSet ⇄ PLY (open3d tensor point cloud) + a sidecar JSON + a companion ``.npz``.

``save_ply(points, "points.ply", similarity, ...)`` writes three files:

``points.ply``
    one vertex per point j, readable by MeshLab, CloudCompare and open3d's legacy reader as a
    coloured point cloud with normals:

    ==========================  =========  ====================================================
    property                    type       meaning
    ==========================  =========  ====================================================
    ``x y z``                   double     p_j in the input world (or the normalized frame)
    ``nx ny nz``                float      n_j, rotated to the same frame
    ``red green blue``          uchar      the point's colour (4x4-cell mean), for viewers
    ``b_0 .. b_{C-1}``          float      b_j
    ``A_0 .. A_{C·R-1}``        float      A_j row-major: ``A_{c·R + r} = A_j[c, r]``
    ``confidence``              float      match confidence
    ``source_view``             int        context view the point was lifted from
    ``model_x .. model_z``      float      p_j exactly as the model holds it (normalized frame)
    ``model_nx .. model_nz``    float      n_j exactly, normalized frame
    ``color_r color_g color_b`` float      the exact float colour in [0, 1]
    ==========================  =========  ====================================================

    The ``model_*``/``color_*`` copies exist because a float32 value mapped to the world and
    back is not always bit-identical (values near 0 pick up 1e-17-sized residues); with them
    the round trip is exact, and comparing them with ``x y z`` checks the sidecar's transform.
    Gaussian-splat names (``f_dc_*``, ``scale_*``, ``rot_*``, ``f_rest_*``, ``opacity``) are
    avoided: open3d would read the file as a splat.

``points.pointweave.json`` (the sidecar)
    preset, C, R, K, stride, the frame, the world → normalized :class:`Similarity`, point and
    view counts, image size, the source image paths and context indices, and the names and
    SHA-256 digests of the PLY and the companion, so a mismatched set is refused.

``points.pointweave.npz`` (the companion, ``np.savez``; read with ``allow_pickle=False``)
    what retrieval needs, exactly: ``images (V, 3, H, W)``, ``K (V, 3, 3)``, ``w2c (V, 4, 4)``,
    ``depths (V, H, W)``, ``near (V,)``, ``far (V,)`` and, when present, ``coarse_depths``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .atomic import atomic_file, check_output
from .cameras import Cameras
from .errors import PointWeaveError
from .model.points import PointSet
from .normalize import Similarity

__all__ = ["PlyError", "PlyInfo", "save_ply", "load_ply", "sidecar_paths", "SCHEMA", "VERSION"]

SCHEMA = "pointweave.points"
VERSION = 1
_SPLAT_PREFIXES = ("f_dc_", "f_rest_", "scale_", "rot_", "opacity")
_COMPANION_KEYS = ("images", "K", "w2c", "depths", "near", "far")
# x y z written as world coordinates are checked against the exact model-frame copy to this
# relative tolerance: well above float64 round-off, far below any real transform mismatch.
_FRAME_CHECK_TOL = 1e-5


class PlyError(PointWeaveError):
    """A PointWeave PLY, sidecar or companion that is missing, malformed or inconsistent."""


@dataclass
class PlyInfo:
    """What the sidecar says about a saved point set (everything but the tensors).

    Attributes:
        preset: the model preset the points were encoded with.
        point_dim, rank: C and R.
        frame: ``"world"`` (``x y z`` in the input world) or ``"normalized"``.
        similarity: world → normalized transform (``Similarity.identity()`` when unknown).
        source_images: paths of the context images, in view order.
        context_indices: their indices in the source Scene, when known.
        extra: any other metadata the writer added (scene path, checkpoint, ...).
    """

    preset: str
    point_dim: int
    rank: int
    frame: str
    similarity: Similarity
    source_images: list[str] = field(default_factory=list)
    context_indices: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


def sidecar_paths(ply_path: str | os.PathLike) -> tuple[Path, Path]:
    """``points.ply`` -> (``points.pointweave.json``, ``points.pointweave.npz``)."""
    ply_path = Path(ply_path)
    stem = ply_path.with_suffix("")
    return stem.with_name(stem.name + ".pointweave.json"), stem.with_name(stem.name + ".pointweave.npz")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _column(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array.reshape(-1, 1))


def _vertex_attributes(points: PointSet, similarity: Similarity, frame: str) -> dict[str, np.ndarray]:
    """One scene's per-point arrays, keyed by PLY property group (see the module docstring)."""
    positions = points.positions[0].detach().cpu()
    dirs = points.dirs[0].detach().cpu()
    if frame == "world":
        shown_positions = similarity.points_to_world(positions.double())
        shown_dirs = similarity.directions_to_world(dirs.double()).float()
    else:
        shown_positions, shown_dirs = positions.double(), dirs.float()
    colors = points.colors[0].detach().cpu().float()
    C, R = points.mats.shape[-2:]
    base = points.base[0].detach().cpu().float().numpy()
    mats = points.mats[0].detach().cpu().float().reshape(-1, C * R).numpy()
    attrs: dict[str, np.ndarray] = {
        "positions": shown_positions.numpy(),
        "normals": shown_dirs.numpy(),
        "colors": np.round(colors.clamp(0, 1).numpy() * 255.0).astype(np.uint8),
    }
    for c in range(C):
        attrs[f"b_{c}"] = _column(base[:, c])
    for k in range(C * R):
        attrs[f"A_{k}"] = _column(mats[:, k])
    attrs["confidence"] = _column(points.confidence[0].detach().cpu().float().numpy())
    attrs["source_view"] = _column(points.source_view[0].detach().cpu().numpy().astype(np.int32))
    model_pos = positions.float().numpy()
    model_dir = dirs.float().numpy()
    for i, axis in enumerate("xyz"):
        attrs[f"model_{axis}"] = _column(model_pos[:, i])
        attrs[f"model_n{axis}"] = _column(model_dir[:, i])
    for i, channel in enumerate("rgb"):
        attrs[f"color_{channel}"] = _column(colors.numpy()[:, i])
    return attrs


def save_ply(points: PointSet, path: str | os.PathLike, similarity: Similarity | None = None, *,
             preset: str, frame: str = "world", source_images: list[str] | None = None,
             context_indices: list[int] | None = None, extra: dict[str, Any] | None = None,
             overwrite: bool = False) -> tuple[Path, Path, Path]:
    """Write one scene's point set as PLY + sidecar JSON + companion npz (all atomically).

    Args:
        points: batch size 1 (use ``points.select(b)`` for one scene of a batch).
        path: the ``.ply`` path; the sidecar and companion go beside it (:func:`sidecar_paths`).
        similarity: world → normalized transform (from ``prepare_views``); None means the points
            are already in the world frame (identity).
        preset: the model preset name (stored; ``load_ply`` callers check it against their model).
        frame: ``"world"`` or ``"normalized"`` for the viewer-facing ``x y z`` / ``nx ny nz``.
    Returns:
        the PLY, sidecar and companion paths.
    """
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise PlyError(f"{path}: the point file must end in .ply")
    if frame not in ("world", "normalized"):
        raise ValueError(f"frame must be 'world' or 'normalized', got {frame!r}")
    if points.batch_size != 1:
        raise PlyError(f"{path}: a PLY holds one scene, the point set has batch {points.batch_size}; "
                       "save points.select(b) per scene")
    similarity = similarity or Similarity.identity()
    sidecar, companion = sidecar_paths(path)
    for target in (path, sidecar, companion):
        check_output(target, overwrite)

    attrs = _vertex_attributes(points, similarity, frame)
    cloud = o3d.t.geometry.PointCloud()
    for name, array in attrs.items():
        cloud.point[name] = o3d.core.Tensor(np.ascontiguousarray(array))

    cams = points.cameras
    arrays = {
        "images": points.images[0].detach().cpu().float().numpy(),
        "K": cams.K[0].detach().cpu().float().numpy(),
        "w2c": cams.w2c[0].detach().cpu().float().numpy(),
        "depths": points.depths[0].detach().cpu().float().numpy(),
        "near": points.near[0].detach().cpu().float().numpy(),
        "far": points.far[0].detach().cpu().float().numpy(),
    }
    if points.coarse_depths is not None:
        arrays["coarse_depths"] = points.coarse_depths[0].detach().cpu().float().numpy()

    with atomic_file(companion, overwrite=overwrite, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:  # a file object: np.savez would otherwise append ".npz" to the name
            np.savez(fh, **arrays)
        companion_sha = _sha256(tmp)
    with atomic_file(path, overwrite=overwrite, suffix=".ply") as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), cloud, write_ascii=False, compressed=False):
            raise PlyError(f"{path}: open3d could not write the PLY (check the folder is writable)")
        ply_sha = _sha256(tmp)

    C, R = points.mats.shape[-2:]
    meta = {
        "schema": SCHEMA,
        "version": VERSION,
        "preset": preset,
        "point_dim": int(C),
        "rank": int(R),
        "num_points": int(points.num_points),
        "num_views": int(points.num_views),
        "height": int(cams.height),
        "width": int(cams.width),
        "frame": frame,
        "similarity": similarity.to_dict(),
        "ply": {"file": path.name, "sha256": ply_sha},
        "companion": {"file": companion.name, "sha256": companion_sha, "keys": sorted(arrays)},
        "source_images": [str(p) for p in (source_images or [])],
        "context_indices": [int(i) for i in (context_indices or [])],
        "extra": extra or {},
    }
    with atomic_file(sidecar, overwrite=overwrite, suffix=".json") as tmp:
        tmp.write_text(json.dumps(meta, indent=1))
    return path, sidecar, companion


# ---------------------------------------------------------------------------------------------- read

def _read_sidecar(path: Path, sidecar: Path) -> dict:
    if not sidecar.is_file():
        raise PlyError(f"{path}: its sidecar {sidecar.name} is missing; export the points again with "
                       "`pointweave export-ply` (it writes the PLY, the sidecar and the .npz together)")
    try:
        meta = json.loads(sidecar.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PlyError(f"{sidecar}: not valid JSON ({err}); export the points again") from None
    if not isinstance(meta, dict) or meta.get("schema") != SCHEMA:
        raise PlyError(f"{sidecar}: not a PointWeave point sidecar (schema {SCHEMA!r} missing)")
    if meta.get("version") != VERSION:
        raise PlyError(f"{sidecar}: sidecar version {meta.get('version')!r} is not supported (expected {VERSION})")
    for key in ("preset", "point_dim", "rank", "num_points", "num_views", "height", "width", "frame",
                "similarity", "ply", "companion"):
        if key not in meta:
            raise PlyError(f"{sidecar}: missing {key!r}; export the points again")
    if meta["frame"] not in ("world", "normalized"):
        raise PlyError(f"{sidecar}: frame must be 'world' or 'normalized', got {meta['frame']!r}")
    return meta


def _take(cloud, name: str, path: Path, num_points: int, columns: int | None = 1) -> np.ndarray:
    if name not in cloud.point:
        raise PlyError(f"{path}: PLY property {name!r} is missing; it was not written by `pointweave export-ply` "
                       "or was edited; export it again")
    array = cloud.point[name].numpy()
    if array.shape[0] != num_points or (columns is not None and array.reshape(num_points, -1).shape[1] != columns):
        raise PlyError(f"{path}: PLY property {name!r} has shape {array.shape}, expected {num_points} points")
    return array.reshape(num_points, -1) if columns is not None else array


def _read_companion(companion: Path, meta: dict, sidecar: Path) -> dict[str, np.ndarray]:
    if not companion.is_file():
        raise PlyError(f"{sidecar}: companion {companion.name} is missing; keep the .npz beside the PLY")
    if _sha256(companion) != meta["companion"].get("sha256"):
        raise PlyError(f"{companion}: does not match its sidecar {sidecar.name} (SHA-256 differs); the files come "
                       "from different exports; export the points again")
    try:
        with np.load(companion, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise PlyError(f"{companion}: cannot read ({err}); export the points again") from None
    for key in _COMPANION_KEYS:
        if key not in arrays:
            raise PlyError(f"{companion}: lacks {key!r}; export the points again")
    V, H, W = int(meta["num_views"]), int(meta["height"]), int(meta["width"])
    expected = {"images": (V, 3, H, W), "K": (V, 3, 3), "w2c": (V, 4, 4), "depths": (V, H, W), "near": (V,),
                "far": (V,)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise PlyError(f"{companion}: {key} has shape {arrays[key].shape}, the sidecar implies {shape}")
    return arrays


def load_ply(path: str | os.PathLike, device: str | torch.device = "cpu",
             verify_checksum: bool = True) -> tuple[PointSet, PlyInfo]:
    """Read :func:`save_ply`'s files back; see :func:`_load_ply`. A sidecar whose fields have the
    wrong types or values (an edited or foreign file) is a :class:`PlyError` too, never a crash."""
    try:
        return _load_ply(path, device, verify_checksum)
    except PlyError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as err:
        sidecar, _ = sidecar_paths(path)
        detail = (str(err).splitlines() or [""])[0][:100]
        raise PlyError(f"{path}: its sidecar {sidecar.name} does not describe this point set "
                       f"({type(err).__name__}: {detail}); export the points again with `pointweave export-ply`"
                       ) from None


def _load_ply(path: str | os.PathLike, device: str | torch.device = "cpu",
              verify_checksum: bool = True) -> tuple[PointSet, PlyInfo]:
    """Read :func:`save_ply`'s files back into a :class:`PointSet` (batch 1) and its :class:`PlyInfo`.

    Every attribute comes back bit-identical. ``verify_checksum`` refuses a PLY whose SHA-256
    differs from the sidecar's (an edited file or one from another export).

    Raises:
        PlyError: one line naming the file for a missing/corrupt PLY, sidecar or companion, a
        missing property, or a sidecar that does not match the PLY.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise PlyError(f"{path}: no such PLY file")
    sidecar, companion = sidecar_paths(path)
    meta = _read_sidecar(path, sidecar)
    if verify_checksum and _sha256(path) != meta["ply"].get("sha256"):
        raise PlyError(f"{path}: does not match its sidecar {sidecar.name} (SHA-256 differs); the PLY was edited "
                       "or comes from another export; export the points again")
    cloud = o3d.t.io.read_point_cloud(str(path))
    M, C, R = int(meta["num_points"]), int(meta["point_dim"]), int(meta["rank"])
    if "positions" not in cloud.point or cloud.point.positions.shape[0] == 0:
        raise PlyError(f"{path}: no vertices could be read; the file is empty or not a PLY")
    if cloud.point.positions.shape[0] != M:
        raise PlyError(f"{path}: has {cloud.point.positions.shape[0]} points, its sidecar {sidecar.name} says {M}")
    for name in list(cloud.point):
        if name.startswith(_SPLAT_PREFIXES):
            raise PlyError(f"{path}: holds Gaussian-splat property {name!r}; it is not a PointWeave point set")

    base = np.concatenate([_take(cloud, f"b_{c}", path, M) for c in range(C)], axis=1)
    mats = np.concatenate([_take(cloud, f"A_{k}", path, M) for k in range(C * R)], axis=1).reshape(M, C, R)
    confidence = _take(cloud, "confidence", path, M)[:, 0]
    source_view = _take(cloud, "source_view", path, M)[:, 0].astype(np.int64)
    positions = np.concatenate([_take(cloud, f"model_{a}", path, M) for a in "xyz"], axis=1)
    dirs = np.concatenate([_take(cloud, f"model_n{a}", path, M) for a in "xyz"], axis=1)
    colors = np.concatenate([_take(cloud, f"color_{c}", path, M) for c in "rgb"], axis=1)
    shown = _take(cloud, "positions", path, M, columns=3).astype(np.float64)
    shown_dirs = _take(cloud, "normals", path, M, columns=3).astype(np.float64)
    _take(cloud, "colors", path, M, columns=3)
    for name, values in (("x y z", shown), ("model_x..z", positions), ("b_*", base), ("A_*", mats)):
        if not np.all(np.isfinite(values)):
            # open3d fills what a cut-short file lacks instead of failing
            raise PlyError(f"{path}: {name} holds NaN or inf: the vertex data is truncated or corrupt; "
                           "export the points again")

    try:
        similarity = Similarity.from_dict(meta["similarity"])
    except (KeyError, TypeError, ValueError):
        raise PlyError(f"{sidecar}: 'similarity' must hold R (3x3), t (3) and scale") from None
    # x y z must be the model-frame points seen through the sidecar's transform
    expect = torch.from_numpy(positions.astype(np.float64))
    if meta["frame"] == "world":
        expect = similarity.points_to_world(expect)
    scale = max(1.0, float(expect.abs().max())) if M else 1.0
    gap = float((expect - torch.from_numpy(shown)).abs().max()) if M else 0.0
    if not gap <= _FRAME_CHECK_TOL * scale:
        raise PlyError(f"{path}: x y z disagree with its sidecar's {meta['frame']} transform by {gap:.3g}; the "
                       f"sidecar {sidecar.name} belongs to another export")
    expect_dirs = torch.from_numpy(dirs.astype(np.float64))
    if meta["frame"] == "world":
        expect_dirs = similarity.directions_to_world(expect_dirs)
    if M and not float((expect_dirs - torch.from_numpy(shown_dirs)).abs().max()) <= 1e-5:
        raise PlyError(f"{path}: normals disagree with its sidecar's {meta['frame']} transform; the sidecar "
                       f"{sidecar.name} belongs to another export")
    V = int(meta["num_views"])
    if M and (source_view.min() < 0 or source_view.max() >= V):
        raise PlyError(f"{path}: source_view must lie in [0, {V}), the sidecar's number of views")

    arrays = _read_companion(companion, meta, sidecar)
    H, W = int(meta["height"]), int(meta["width"])
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).unsqueeze(0)  # noqa: E731
    cams = Cameras(t(arrays["K"]), t(arrays["w2c"]), H, W)
    points = PointSet(
        positions=t(positions.astype(np.float32)),
        base=t(base.astype(np.float32)),
        mats=t(mats.astype(np.float32)),
        dirs=t(dirs.astype(np.float32)),
        colors=t(colors.astype(np.float32)),
        confidence=t(confidence.astype(np.float32)),
        source_view=t(source_view),
        images=t(arrays["images"]),
        cameras=cams,
        depths=t(arrays["depths"]),
        near=t(arrays["near"]),
        far=t(arrays["far"]),
        coarse_depths=t(arrays["coarse_depths"]) if "coarse_depths" in arrays else None,
    ).to(device=device)
    info = PlyInfo(preset=str(meta["preset"]), point_dim=C, rank=R, frame=meta["frame"], similarity=similarity,
                   source_images=list(meta.get("source_images", [])),
                   context_indices=[int(i) for i in meta.get("context_indices", [])],
                   extra=dict(meta.get("extra", {})))
    return points, info
