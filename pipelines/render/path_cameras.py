"""The fly-through's cameras: a generated path (auto, interpolate, orbit, spiral) through the
Scene's cameras, or a camera path file, in the normalized frame, and the video's frame rate."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipelines.render.camera_files import CameraPathError, load_camera_path, load_cameras_json, trajectory_fps
from pipelines.render.config import DEFAULT_FPS, MAX_KEYS, TRAJECTORY_KINDS, FlythroughConfig, FlythroughError
from pipelines.render.trajectories import interpolate, orbit, spiral
from pointweave.normalize import Similarity
from pointweave.scene import Scene
from pointweave.views import fit_intrinsics

__all__ = ["PathCameras", "frame_rate", "read_trajectory_file", "scene_cameras", "trajectory_cameras"]


@dataclass
class PathCameras:
    """A fly-through's path: ``w2c (F, 4, 4)``, ``K (F, 3, 3)`` (float64, normalized frame), the
    video's ``(H, W)`` and the kind used (``auto:<how>``, ``orbit``, ..., ``file:<name>``)."""

    w2c: Tensor
    K: Tensor
    size: tuple[int, int]
    kind: str

    @property
    def frames(self) -> int:
        return int(self.w2c.shape[0])


def scene_cameras(scene: Scene, similarity: Similarity, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """All of the Scene's cameras in the normalized frame, fitted to ``size`` ``(H, W)``:
    w2c ``(N, 4, 4)`` and K ``(N, 3, 3)``, float64."""
    w2c = similarity.w2c_to_normalized(torch.from_numpy(scene.w2c_array()))
    K = np.stack([fit_intrinsics(v.K, v.height, v.width, *size) for v in scene.views])
    return w2c, torch.from_numpy(K)


def subsample_keys(n: int, frames: int) -> np.ndarray:
    """Indices of at most :data:`MAX_KEYS` of ``n`` key cameras, evenly spread, for ``interpolate``."""
    keep = max(2, min(n, MAX_KEYS, frames // 4 if frames >= 8 else 2))
    return np.unique(np.round(np.linspace(0, n - 1, keep)).astype(np.int64))


def read_trajectory_file(spec: str | os.PathLike, size: tuple[int, int] | None, similarity: Similarity
                         ) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """A nerfstudio ``camera_path.json`` or a ``pointweave.cameras`` file (input world) → normalized
    w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` at ``size`` (default: the file's) and that size; one-line
    errors for anything else."""
    path = Path(spec)
    if path.suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {spec!r}: use one of {', '.join(TRAJECTORY_KINDS)} or a "
                              "camera_path.json / cameras.json file")
    if not path.is_file():
        raise CameraPathError(f"{path}: camera path file not found")
    try:
        head = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CameraPathError(f"{path}: not valid JSON ({err}); fix or re-export the file") from None
    if isinstance(head, dict) and head.get("schema") == "pointweave.cameras":
        w2c, K, file_size, frame = load_cameras_json(path)
        if frame == "world":
            w2c = similarity.w2c_to_normalized(w2c)
        out_size = size or file_size
        K = torch.from_numpy(np.stack([fit_intrinsics(k.numpy(), *file_size, *out_size) for k in K]))
    elif isinstance(head, dict) and ("camera_path" in head or "keyframes" in head):
        w2c, K, out_size = load_camera_path(path, image_size=size, similarity=similarity)
    else:
        raise CameraPathError(f"{path}: unknown trajectory format: expected a nerfstudio camera_path.json "
                              "('camera_path' list) or a pointweave.cameras file ('schema')")
    return w2c, K, out_size


def _generated(spec: str, key_w2c: Tensor, key_K: Tensor, frames: int, near: float | None,
               far: float | None) -> tuple[Tensor, Tensor, str]:
    if frames < 2:
        raise FlythroughError(f"--frames must be at least 2, got {frames}")
    try:
        if spec == "auto":
            from pipelines.render.auto_path import auto_path

            w2c, K, kind, _ = auto_path(key_w2c, key_K, frames)
            return w2c, K, f"auto:{kind}"
        if spec == "orbit":
            w2c, K = orbit(key_w2c, key_K, frames)
        elif spec == "spiral":
            w2c, K = spiral(key_w2c, key_K, frames, near=near, far=far)
        else:
            keys = subsample_keys(len(key_w2c), frames)
            w2c, K = interpolate(key_w2c[keys], key_K[keys], frames)
    except ValueError as err:
        raise FlythroughError(f"cannot build a {spec} trajectory from these cameras ({err}); "
                              "try --trajectory interpolate") from None
    return w2c, K, spec


def trajectory_cameras(spec: str, key_w2c: Tensor, key_K: Tensor, frames: int, size: tuple[int, int],
                       similarity: Similarity, near: float | None = None, far: float | None = None,
                       file_size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor, tuple[int, int], str]:
    """The fly-through's cameras in the normalized frame.

    Args:
        spec: a kind in :data:`TRAJECTORY_KINDS`, or a ``.json`` file: nerfstudio ``camera_path.json``
            or a ``pointweave.cameras`` list, in the input world.
        key_w2c, key_K: ``(N, 4, 4)``, ``(N, 3, 3)`` key cameras (normalized frame, capture order,
            intrinsics at ``size``).
        frames: frame count for the generated kinds.
        size: ``(H, W)`` of the generated kinds' output.
        similarity: world → normalized, for files.
        file_size: ``(H, W)`` a file's cameras are refitted to (default: the file's own size).
    Returns:
        w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` (float64), the output size and the kind used.
    """
    if spec in TRAJECTORY_KINDS:
        w2c, K, spec = _generated(spec, key_w2c, key_K, frames, near, far)
        out_size = size
    else:
        w2c, K, out_size = read_trajectory_file(spec, file_size, similarity)
        spec = f"file:{Path(spec).name}"
    if not (torch.isfinite(w2c).all() and torch.isfinite(K).all()):
        raise CameraPathError(f"trajectory {spec!r} produced non-finite cameras; check the input cameras")
    return w2c, K, out_size, spec


def frame_rate(cfg: FlythroughConfig, kind: str, frames: int) -> float:
    """``--fps`` when given, else a camera path file's own rate (its frames are its cameras), else
    :data:`DEFAULT_FPS`."""
    if cfg.fps is not None:
        return float(cfg.fps)
    if kind.startswith("file:"):
        return float(trajectory_fps(cfg.trajectory, frames, DEFAULT_FPS))
    return DEFAULT_FPS
