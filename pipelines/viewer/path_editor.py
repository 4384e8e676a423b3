"""The camera-path editor's model and its nerfstudio ``camera_path.json`` I/O.

A path is a list of keyframes (OpenCV w2c in the viewer's frame, a vertical FOV, the view's aspect), a
duration, a frame rate, a loop flag and a render size. Its frames are the fly-through's interpolation
through the keyframes (:func:`pipelines.render.trajectories.interpolate`: C2 centres, rotation spline, monotone
FOV), ``round(fps * seconds)`` of them, so what the editor previews is what ``pointweave flythrough
--trajectory camera_path.json`` renders.

Files are nerfstudio's format, written like its viser viewer writes them (``keyframes`` with row-major
``matrix`` lists, ``camera_path`` of every frame, ``fps``, ``seconds``, ``render_width``/``render_height``,
``default_fov``, ``is_cycle``); both viewers' files load (the legacy one's matrix strings and ``crop``
too). Fields this project does not use (``crop``, ``smoothness_value``, ...) are kept and written back.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipelines.render.camera_files import CameraPathError, read_camera_path, save_camera_path
from pipelines.render.trajectories import interpolate
from pointweave.normalize import Similarity

__all__ = ["Keyframe", "PathModel", "MAX_LOADED_KEYS"]

MAX_LOADED_KEYS = 24  # a file with frames but no keyframes: this many of its frames become keyframes
_WRITTEN = {"camera_type", "render_height", "render_width", "fps", "seconds", "keyframes", "camera_path",
            "default_fov", "is_cycle"}


@dataclass
class Keyframe:
    """One keyframe: ``w2c (4, 4)`` OpenCV in the viewer's frame, vertical ``fov`` in degrees, ``aspect`` w/h."""

    w2c: np.ndarray
    fov: float = 50.0
    aspect: float = 1.0

    @property
    def centre(self) -> np.ndarray:
        return -self.w2c[:3, :3].T @ self.w2c[:3, 3]


@dataclass
class PathModel:
    """The editor's path (see the module docstring). Every edit is a method; the UI only calls them."""

    keyframes: list[Keyframe] = field(default_factory=list)
    seconds: float = 4.0
    fps: float = 30.0
    default_fov: float = 50.0
    loop: bool = False
    size: tuple[int, int] = (192, 256)  # (H, W) of the render
    extra: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what loading read past (see CameraPathFile.notes)

    # ------------------------------------------------------------------ edits
    def add(self, w2c, fov: float | None = None, aspect: float | None = None, index: int | None = None) -> int:
        """Insert a keyframe (at the end by default); returns its index."""
        w2c = np.asarray(w2c, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(w2c)):
            raise ValueError("keyframe camera is not finite")
        fov = self.default_fov if fov is None else float(fov)
        self._check_fov(fov)
        key = Keyframe(w2c.copy(), fov, float(aspect) if aspect else self.size[1] / self.size[0])
        index = len(self.keyframes) if index is None else max(0, min(int(index), len(self.keyframes)))
        self.keyframes.insert(index, key)
        return index

    def remove(self, index: int) -> None:
        self._check_index(index)
        del self.keyframes[index]

    def move(self, index: int, offset: int) -> int:
        """Move keyframe ``index`` by ``offset`` places (clamped); returns its new index."""
        self._check_index(index)
        new = max(0, min(len(self.keyframes) - 1, index + int(offset)))
        self.keyframes.insert(new, self.keyframes.pop(index))
        return new

    def clear(self) -> None:
        self.keyframes.clear()

    def set_fov(self, index: int, fov: float) -> None:
        self._check_index(index)
        self._check_fov(fov)
        self.keyframes[index].fov = float(fov)

    def set_timing(self, seconds: float | None = None, fps: float | None = None) -> None:
        if seconds is not None:
            if not (math.isfinite(seconds) and seconds > 0):
                raise ValueError(f"duration must be a positive number of seconds, got {seconds}")
            self.seconds = float(seconds)
        if fps is not None:
            if not (math.isfinite(fps) and 0 < fps <= 240):
                raise ValueError(f"FPS must be in (0, 240], got {fps}")
            self.fps = float(fps)

    @staticmethod
    def _check_fov(fov: float) -> None:
        if not (math.isfinite(fov) and 0 < fov < 180):
            raise ValueError(f"FOV must be in (0, 180) degrees, got {fov}")

    def _check_index(self, index: int) -> None:
        if not 0 <= index < len(self.keyframes):
            raise IndexError(f"no keyframe {index}: the path has {len(self.keyframes)}")

    # ------------------------------------------------------------------ frames
    @property
    def num_frames(self) -> int:
        return max(2, int(round(self.fps * self.seconds)), len(self.keyframes) + (1 if self.loop else 0))

    def cameras(self, size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
        """Every frame of the path: w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` at ``size`` (default the path's)."""
        if not self.keyframes:
            raise ValueError("the path has no keyframes: add some at the current view first")
        H, W = size or self.size
        keys = list(self.keyframes) + ([self.keyframes[0]] if self.loop and len(self.keyframes) > 1 else [])
        w2c = np.stack([k.w2c for k in keys])
        focal = H / (2.0 * np.tan(np.radians([k.fov for k in keys]) / 2.0))
        K = np.zeros((len(keys), 3, 3))
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = focal, focal, W / 2.0, H / 2.0, 1.0
        F = self.num_frames
        if self.loop and len(self.keyframes) > 1:  # the closing key is frame F; drop it, the video loops back
            out_w2c, out_K = interpolate(w2c, K, F + 1)
            return out_w2c[:F], out_K[:F]
        return interpolate(w2c, K, F)

    def fov_deg(self, K: Tensor, size: tuple[int, int] | None = None) -> np.ndarray:
        H = (size or self.size)[0]
        return np.degrees(2.0 * np.arctan(H / (2.0 * K[:, 1, 1].numpy())))

    def at(self, t: float) -> tuple[np.ndarray, float]:
        """The path's camera at ``t`` in [0, 1] (its nearest frame): ``(w2c (4, 4), vertical FOV deg)``."""
        w2c, K = self.cameras()
        i = int(round(float(np.clip(t, 0.0, 1.0)) * (w2c.shape[0] - 1)))
        return w2c[i].numpy(), float(self.fov_deg(K[i : i + 1])[0])

    def curve(self, samples: int = 200) -> np.ndarray:
        """Camera centres ``(n, 3)`` along the path, for the preview curve."""
        if len(self.keyframes) < 2:
            return np.stack([k.centre for k in self.keyframes]) if self.keyframes else np.zeros((0, 3))
        w2c, _ = self.cameras()
        idx = np.unique(np.linspace(0, w2c.shape[0] - 1, min(samples, w2c.shape[0])).round().astype(int))
        M = w2c[idx].numpy()
        return -np.einsum("nji,nj->ni", M[:, :3, :3], M[:, :3, 3])

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, similarity: Similarity | None = None) -> Path:
        """Write ``camera_path.json`` (nerfstudio, viser viewer layout) in the input world (with ``similarity``)."""
        w2c, K = self.cameras()
        keyframes = [{"w2c": torch.from_numpy(k.w2c), "fov": k.fov, "aspect": k.aspect} for k in self.keyframes]
        extra = {k: v for k, v in self.extra.items() if k not in _WRITTEN}
        extra.update({"default_fov": self.default_fov, "is_cycle": bool(self.loop)})
        return save_camera_path(path, w2c, K, self.size, fps=self.fps, similarity=similarity, seconds=self.seconds,
                                keyframes=keyframes, extra=extra)

    @classmethod
    def load(cls, path: str | os.PathLike, similarity: Similarity | None = None) -> PathModel:
        """A path from a nerfstudio ``camera_path.json`` (either viewer's) in the input world.

        Its keyframes when it has them; else up to :data:`MAX_LOADED_KEYS` of its frames, evenly spread.
        Raises :class:`~pipelines.render.camera_files.CameraPathError` (one line naming the file).
        """
        cp = read_camera_path(path, similarity=similarity)
        H, W = cp.size
        default_fov = cp.data.get("default_fov")
        default_fov = float(default_fov) if isinstance(default_fov, (int, float)) and 0 < default_fov < 180 else 50.0
        if cp.keyframes:
            keys = [Keyframe(k["w2c"].numpy(), k["fov"] if k["fov"] is not None else default_fov,
                             k["aspect"] if k["aspect"] else W / H) for k in cp.keyframes]
        else:
            n = cp.w2c.shape[0]
            idx = np.unique(np.linspace(0, n - 1, min(n, MAX_LOADED_KEYS)).round().astype(int))
            keys = [Keyframe(cp.w2c[i].numpy(), float(cp.fov_deg[i]),
                             float(cp.aspect[i]) if np.isfinite(cp.aspect[i]) else W / H) for i in idx]
        if not keys:
            raise CameraPathError(f"{path}: no cameras to edit")
        frames = cp.w2c.shape[0]
        fps = cp.fps or (frames / cp.seconds if cp.seconds else 30.0)
        seconds = cp.seconds or frames / fps
        extra = {k: v for k, v in cp.data.items() if k not in _WRITTEN}
        model = cls(keys, seconds=seconds, fps=fps, default_fov=default_fov, loop=bool(cp.data.get("is_cycle")),
                    size=(H, W), extra=extra)
        model.notes = list(cp.notes)
        return model
