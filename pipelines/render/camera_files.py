"""Camera-path files, in the normalized frame (OpenCV w2c 4x4, pixel K).

- :func:`read_camera_path` / :func:`load_camera_path` / :func:`save_camera_path`: nerfstudio
  ``camera_path.json`` (either viewer's), with :func:`camera_path_fps` / :func:`trajectory_fps`
  for the frame rate a file plays at.
- :func:`save_cameras_json` / :func:`load_cameras_json`: our own camera list, in the input
  world when a :class:`~pointweave.normalize.Similarity` is given.

The path geometry (interpolation, orbits, spirals) is :mod:`pipelines.render.trajectories`.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from torch import Tensor

from pipelines.render.trajectories import interpolate
from pointweave.atomic import atomic_file
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity
from pointweave.poses import as_numpy as _np
from pointweave.poses import as_tensor as _out

__all__ = [
    "CAMERAS_SCHEMA",
    "CameraPathError",
    "CameraPathFile",
    "camera_path_fps",
    "load_camera_path",
    "load_cameras_json",
    "read_camera_path",
    "save_camera_path",
    "save_cameras_json",
    "trajectory_fps",
]

CAMERAS_SCHEMA = "pointweave.cameras"

# OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class CameraPathError(PointWeaveError):
    """A camera path or camera list file that is missing, malformed or holds unusable cameras."""


# nerfstudio's camera_path.json stores OpenGL camera-to-world matrices and a vertical FOV.
# This module is the import edge for camera paths, so the conversion to OpenCV w2c + pixel K
# happens here (and nowhere else in pipelines/).

def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise CameraPathError(f"{path}: camera path file not found")
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CameraPathError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}); "
                              "fix or re-export the file") from None
    if not isinstance(data, dict):
        raise CameraPathError(f"{path}: expected a JSON object at the top level")
    return data


def _finite_number(value, what: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CameraPathError(f"{path}: {what} must be a finite number, got {value!r}")
    return float(value)


def _rigid(matrix: np.ndarray, what: str, path: Path) -> np.ndarray:
    """Check a 4x4 rigid transform and snap its rotation to the nearest orthonormal one."""
    if not np.all(np.isfinite(matrix)):
        raise CameraPathError(f"{path}: {what} contains NaN or inf")
    R = matrix[:3, :3]
    if not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6) or np.abs(R.T @ R - np.eye(3)).max() > 1e-3 \
            or np.linalg.det(R) <= 0:
        raise CameraPathError(f"{path}: {what} is not a rigid transform (rotation + translation)")
    U, _, Vt = np.linalg.svd(R)
    out = matrix.copy()
    out[:3, :3] = U @ Vt
    return out


@dataclass
class CameraPathFile:
    """A nerfstudio ``camera_path.json`` as read by :func:`read_camera_path`.

    Attributes:
        w2c: ``(F, 4, 4)`` OpenCV w2c of the ``camera_path`` frames (normalized frame with a similarity).
        K: ``(F, 3, 3)`` pixel intrinsics at ``size`` (vertical FOV per frame, centred principal point).
        size: ``(H, W)``.
        fov_deg, aspect: ``(F,)`` each frame's vertical FOV and its ``aspect`` (NaN where absent).
        fps, seconds: the file's frame rate and duration (None where absent).
        keyframes: the editor keyframes (``keyframes``: the legacy viewer's matrix strings, column-major,
            or the viser viewer's row-major lists): ``{"w2c": (4, 4), "fov": deg or None, "aspect": w/h or
            None}``, in the same frame as ``w2c``.
        layout: ``"viser"`` (keyframes as lists), ``"legacy"`` (keyframes as strings) or ``"plain"``.
        data: the whole JSON object (fields this project does not use, e.g. ``crop``, are kept there).
        notes: what was read past (malformed ``keyframes`` beside a usable ``camera_path``: nerfstudio's
            renderer reads only the latter, so does the fly-through).
    """

    w2c: Tensor
    K: Tensor
    size: tuple[int, int]
    fov_deg: np.ndarray
    aspect: np.ndarray
    fps: float | None
    seconds: float | None
    keyframes: list[dict]
    layout: str
    data: dict
    notes: list[str] = field(default_factory=list)


def _positive(data: dict, key: str, path: Path) -> float | None:
    if data.get(key) is None:
        return None
    value = _finite_number(data[key], key, path)
    if value <= 0:
        raise CameraPathError(f"{path}: {key} must be positive, got {value:g}")
    return value


def _matrix(value, what: str, path: Path, column_major: bool = False) -> np.ndarray:
    """A 4x4 from 16 numbers (row-major, or three.js column-major), a nested 4x4, or (legacy) their JSON text."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            raise CameraPathError(f"{path}: {what} is a string but not a JSON list of 16 numbers") from None
    if isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) and len(r) == 4 for r in value):
        value = [x for r in value for x in r]
    if not isinstance(value, list) or len(value) != 16:
        raise CameraPathError(f"{path}: {what} must be 16 numbers (a row-major 4x4)")
    M = np.array([_finite_number(v, f"{what} entry", path) for v in value]).reshape(4, 4)
    return M.T if column_major else M


def _fov(value, what: str, path: Path) -> float:
    fov = _finite_number(value, what, path)
    if not 0 < fov < 180:
        raise CameraPathError(f"{path}: {what} must be in (0, 180) degrees, got {fov:g}")
    return fov


def _keyframes(data: dict, path: Path) -> tuple[list[dict], str]:
    raw = data.get("keyframes")
    if raw is None:
        return [], "plain"
    if not isinstance(raw, list):
        raise CameraPathError(f"{path}: 'keyframes' must be a list")
    out, legacy = [], False
    for i, key in enumerate(raw):
        what = f"keyframes[{i}]"
        if not isinstance(key, dict) or "matrix" not in key:
            raise CameraPathError(f"{path}: {what} needs a 'matrix'")
        legacy = legacy or isinstance(key["matrix"], str)
        # the legacy viewer wrote three.js Matrix4.toArray() (column-major) as text; the viser one a row-major list
        c2w_gl = _rigid(_matrix(key["matrix"], f"{what}.matrix", path, column_major=isinstance(key["matrix"], str)),
                        f"{what}.matrix", path)
        fov = None if key.get("fov") is None else _fov(key["fov"], f"{what}.fov", path)
        aspect = None if key.get("aspect") is None else _finite_number(key["aspect"], f"{what}.aspect", path)
        out.append({"w2c": np.linalg.inv(c2w_gl @ _GL_TO_CV), "fov": fov, "aspect": aspect})
    return out, "legacy" if legacy else "viser"


def read_camera_path(path: str | os.PathLike, image_size: tuple[int, int] | None = None,
                     similarity: Similarity | None = None) -> CameraPathFile:
    """Read a nerfstudio ``camera_path.json`` (either viewer's) as OpenCV cameras: :class:`CameraPathFile`.

    The file has ``camera_path``: a list of ``{"camera_to_world": 16 numbers (row-major OpenGL
    c2w), "fov": vertical degrees, "aspect": w/h}``, ``render_height``/``render_width``, ``fps`` and
    ``seconds``; the legacy viewer adds ``keyframes`` whose ``matrix`` is a string (three.js column-major)
    and ``crop``, the viser viewer ``keyframes`` with row-major lists. Intrinsics follow nerfstudio:
    ``fx = fy = H / (2 tan(fov / 2))``, principal point at the image centre; a frame's ``aspect`` is
    the viewer's, and gives the width when ``render_width`` is missing. A file with keyframes and no
    ``camera_path`` is interpolated through them to ``round(fps * seconds)`` frames. ``image_size``
    ``(H, W)`` overrides the file's size. With ``similarity`` the file is taken to be in the input
    world and the cameras are returned in the normalized frame.

    Raises:
        CameraPathError: naming the file, for anything malformed, missing or non-finite.
    """
    path = Path(path)
    data = _read_json(path)
    if data.get("camera_type", "perspective") != "perspective":
        raise CameraPathError(f"{path}: camera_type {data['camera_type']!r} is not supported; "
                              "only 'perspective' paths can be rendered")
    fps, seconds = _positive(data, "fps", path), _positive(data, "seconds", path)
    frames = data.get("camera_path")
    notes: list[str] = []
    try:
        keyframes, layout = _keyframes(data, path)
    except CameraPathError as err:
        if not (isinstance(frames, list) and frames):
            raise
        keyframes, layout = [], "plain"
        notes.append(f"{err}; its keyframes were skipped (camera_path is used)")
    if frames is None and keyframes:
        frames = []
    elif not isinstance(frames, list) or not frames:
        raise CameraPathError(f"{path}: 'camera_path' must be a non-empty list of cameras")
    aspects = []
    for i, frame in enumerate(frames):
        if isinstance(frame, dict) and frame.get("aspect") is not None:
            aspects.append(_finite_number(frame["aspect"], f"camera_path[{i}].aspect", path))
    aspects += [k["aspect"] for k in keyframes if k["aspect"] is not None]
    if image_size is None:
        height = None if data.get("render_height") is None else _finite_number(data["render_height"],
                                                                               "render_height", path)
        width = None if data.get("render_width") is None else _finite_number(data["render_width"],
                                                                             "render_width", path)
        if height is not None and width is None and aspects and aspects[0] > 0:
            width = float(max(1, round(height * aspects[0])))
        if height is None or width is None:
            raise CameraPathError(f"{path}: render_height/render_width missing; add them or pass an image size")
    else:
        height, width = image_size
    if height < 1 or width < 1 or int(height) != height or int(width) != width:
        raise CameraPathError(f"{path}: image size must be positive integers, got {height}x{width}")
    height, width = int(height), int(width)
    w2c = np.zeros((len(frames), 4, 4))
    fovs = np.zeros(len(frames))
    aspect = np.full(len(frames), np.nan)
    for i, frame in enumerate(frames):
        what = f"camera_path[{i}]"
        if not isinstance(frame, dict) or "camera_to_world" not in frame or "fov" not in frame:
            raise CameraPathError(f"{path}: {what} needs 'camera_to_world' and 'fov'")
        c2w_gl = _rigid(_matrix(frame["camera_to_world"], f"{what}.camera_to_world", path),
                        f"{what}.camera_to_world", path)
        fovs[i] = _fov(frame["fov"], f"{what}.fov", path)
        if frame.get("aspect") is not None:
            aspect[i] = float(frame["aspect"])
        w2c[i] = np.linalg.inv(c2w_gl @ _GL_TO_CV)
    if not frames:  # keyframes only: interpolate them over the file's duration
        default_fov = data.get("default_fov", 50.0)
        default_fov = _fov(default_fov, "default_fov", path)
        count = max(len(keyframes), int(round((fps or 30.0) * (seconds or len(keyframes) / (fps or 30.0)))), 2)
        key_w2c = np.stack([k["w2c"] for k in keyframes])
        key_fov = np.array([k["fov"] if k["fov"] is not None else default_fov for k in keyframes])
        key_K = np.zeros((len(keyframes), 3, 3))
        key_K[:, 0, 0] = key_K[:, 1, 1] = 1.0 / np.tan(np.radians(key_fov) / 2.0)
        key_K[:, 2, 2] = 1.0
        w2c_t, K_t = interpolate(key_w2c, key_K, count)
        w2c = w2c_t.numpy()
        fovs = np.degrees(2.0 * np.arctan(1.0 / K_t.numpy()[:, 1, 1]))
        aspect = np.full(count, np.nan)
    w2c[:, 3] = [0.0, 0.0, 0.0, 1.0]
    focal = height / (2.0 * np.tan(np.radians(fovs) / 2.0))
    K = np.zeros((len(w2c), 3, 3))
    K[:, 0, 0], K[:, 1, 1] = focal, focal
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = width / 2.0, height / 2.0, 1.0
    w2c_t = _out(w2c)
    for key in keyframes:
        key["w2c"] = _out(key["w2c"])
    if similarity is not None:
        w2c_t = similarity.w2c_to_normalized(w2c_t)
        for key in keyframes:
            key["w2c"] = similarity.w2c_to_normalized(key["w2c"][None])[0]
    return CameraPathFile(w2c_t, _out(K), (height, width), fovs, aspect, fps, seconds, keyframes, layout, data, notes)


def load_camera_path(path: str | os.PathLike, image_size: tuple[int, int] | None = None,
                     similarity: Similarity | None = None) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """Read a nerfstudio ``camera_path.json`` as OpenCV cameras (see :func:`read_camera_path`).

    Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` (float64) and ``(H, W)``.
    Raises:
        CameraPathError: naming the file, for anything malformed, missing or non-finite.
    """
    cp = read_camera_path(path, image_size=image_size, similarity=similarity)
    return cp.w2c, cp.K, cp.size


def camera_path_fps(cp: CameraPathFile, default: float) -> tuple[float, str | None]:
    """The frame rate a video of ``cp``'s frames plays at, and a note when the file disagrees with itself.

    Every ``camera_path`` entry is one frame. With ``fps`` and ``seconds`` that agree with the frame
    count (``round(fps * seconds)``, within one frame) the file's ``fps``; when they disagree, nerfstudio's
    own rule (``ns-render``: frames / seconds), which keeps the duration; ``fps`` alone, or frames /
    ``seconds`` alone; ``default`` when the file has neither.
    """
    n = int(cp.w2c.shape[0])
    if cp.fps is not None and cp.seconds is not None:
        if abs(round(cp.fps * cp.seconds) - n) <= 1:
            return cp.fps, None
        return n / cp.seconds, (f"fps {cp.fps:g} x seconds {cp.seconds:g} is {round(cp.fps * cp.seconds)} frames but "
                                f"the file has {n} cameras; playing them over {cp.seconds:g} s at {n / cp.seconds:.3g} "
                                "fps (as nerfstudio does)")
    if cp.fps is not None:
        return cp.fps, None
    if cp.seconds is not None:
        return n / cp.seconds, None
    return float(default), None


def trajectory_fps(spec: str | os.PathLike, frames: int, default: float) -> float:
    """The fly-through's frame rate for trajectory ``spec``: a nerfstudio ``camera_path.json``'s own
    (:func:`camera_path_fps`; a disagreement is warned about), else ``default``."""
    path = Path(str(spec))
    if path.suffix.lower() != ".json" or not path.is_file():
        return float(default)
    try:
        head = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError):
        return float(default)
    if not isinstance(head, dict) or head.get("schema") == CAMERAS_SCHEMA:
        return float(default)
    cp = read_camera_path(path)
    if cp.w2c.shape[0] != frames:
        return float(default)
    fps, note = camera_path_fps(cp, default)
    if note:
        warnings.warn(f"{path}: {note}", stacklevel=2)
    return fps


def _to_world(w2c, similarity: Similarity | None) -> np.ndarray:
    w2c_t = _out(_np(w2c))
    if similarity is not None:
        w2c_t = similarity.w2c_to_world(w2c_t)
    return w2c_t.numpy()


def save_camera_path(path: str | os.PathLike, w2c, K, size: tuple[int, int], fps: float = 30.0,
                     similarity: Similarity | None = None, seconds: float | None = None,
                     keyframes: list[dict] | None = None, extra: dict | None = None) -> Path:
    """Write cameras ``(F, 4, 4)``/``(F, 3, 3)`` as a nerfstudio ``camera_path.json``, atomically.

    nerfstudio keeps only a vertical FOV (from ``fy``) and a centred principal point, so an
    off-centre ``cx, cy`` or ``fx != fy`` does not survive the round trip. ``size`` is ``(H, W)``;
    with ``similarity`` the cameras are written in the input world. ``seconds`` defaults to
    frames / ``fps``. ``keyframes`` (``{"w2c": (4, 4), "fov": deg, "aspect": w/h}``, same frame as
    ``w2c``) are written as the viser nerfstudio viewer writes them (row-major OpenGL c2w lists), so
    its editor can load them; ``extra`` fields (``crop``, ``is_cycle``, ...) are written as given.
    """
    height, width = size
    w2c_world, K = _to_world(w2c, similarity), _np(K)
    if K.ndim == 2:
        K = np.broadcast_to(K, (w2c_world.shape[0], 3, 3))
    frames = []
    for M, Ki in zip(w2c_world, K, strict=True):
        c2w_gl = np.linalg.inv(M) @ _GL_TO_CV  # _GL_TO_CV is its own inverse
        fov = math.degrees(2.0 * math.atan(height / (2.0 * Ki[1, 1])))
        frames.append({"camera_to_world": c2w_gl.reshape(-1).tolist(), "fov": fov, "aspect": width / height})
    data = {k: v for k, v in (extra or {}).items()}
    data.update({"camera_type": "perspective", "render_height": int(height), "render_width": int(width),
                 "fps": float(fps), "seconds": float(seconds) if seconds is not None else len(frames) / float(fps)})
    if keyframes is not None:
        key_world = _to_world(np.stack([_np(k["w2c"]) for k in keyframes]), similarity) if keyframes else []
        data["keyframes"] = [{"matrix": (np.linalg.inv(M) @ _GL_TO_CV).reshape(-1).tolist(),
                              "fov": float(k.get("fov") or 50.0), "aspect": float(k.get("aspect") or width / height)}
                             for M, k in zip(key_world, keyframes, strict=True)]
    data["camera_path"] = frames
    with atomic_file(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(data, indent=1))
    return Path(path)


def save_cameras_json(path: str | os.PathLike, w2c, K, size: tuple[int, int],
                      similarity: Similarity | None = None, per_camera: list[dict] | None = None,
                      meta: dict | None = None) -> Path:
    """Write a camera list (OpenCV w2c, pixel K) atomically.

    Cameras are given in the normalized frame; with ``similarity`` they are written in the
    input world (``frame: "world"``), else as they are (``frame: "normalized"``). ``size`` is
    ``(H, W)``. Format: ``{"schema": "pointweave.cameras", "version": 1, "frame", "height",
    "width", "cameras": [{"w2c": 4x4, "K": 3x3}, ...]}``. ``per_camera`` entries (the fly-through's
    support figures and context sets) are merged into each camera, ``meta`` into the top level;
    :func:`load_cameras_json` ignores both.
    """
    height, width = size
    w2c_out, K = _to_world(w2c, similarity), _np(K)
    if K.ndim == 2:
        K = np.broadcast_to(K, (w2c_out.shape[0], 3, 3))
    data = {"schema": CAMERAS_SCHEMA, "version": 1, "frame": "normalized" if similarity is None else "world",
            "height": int(height), "width": int(width),
            "cameras": [{"w2c": M.tolist(), "K": Ki.tolist()} for M, Ki in zip(w2c_out, K, strict=True)]}
    if per_camera is not None:
        if len(per_camera) != len(data["cameras"]):
            raise ValueError(f"per_camera has {len(per_camera)} entries for {len(data['cameras'])} cameras")
        for entry, extra in zip(data["cameras"], per_camera, strict=True):
            entry.update({k: v for k, v in extra.items() if k not in ("w2c", "K")})
    data.update({k: v for k, v in (meta or {}).items() if k not in data})
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))
    return Path(path)


def load_cameras_json(path: str | os.PathLike) -> tuple[Tensor, Tensor, tuple[int, int], str]:
    """Read :func:`save_cameras_json`'s file: w2c ``(F, 4, 4)``, K ``(F, 3, 3)``, ``(H, W)``, frame."""
    path = Path(path)
    data = _read_json(path)
    if data.get("schema") != CAMERAS_SCHEMA or not isinstance(data.get("cameras"), list):
        raise CameraPathError(f"{path}: not a {CAMERAS_SCHEMA} file (schema/cameras missing)")
    try:
        w2c = np.array([c["w2c"] for c in data["cameras"]], dtype=np.float64)
        K = np.array([c["K"] for c in data["cameras"]], dtype=np.float64)
        size = (int(data["height"]), int(data["width"]))
    except (KeyError, TypeError, ValueError):
        raise CameraPathError(f"{path}: every camera needs a 4x4 'w2c' and a 3x3 'K', plus height/width") from None
    if w2c.ndim != 3 or w2c.shape[1:] != (4, 4) or K.shape != (w2c.shape[0], 3, 3) or len(w2c) == 0:
        raise CameraPathError(f"{path}: every camera needs a 4x4 'w2c' and a 3x3 'K'")
    if not (np.all(np.isfinite(w2c)) and np.all(np.isfinite(K))):
        raise CameraPathError(f"{path}: cameras contain NaN or inf")
    return _out(w2c), _out(K), size, str(data.get("frame", "normalized"))
