"""Camera trajectories for fly-throughs, in the normalized frame (OpenCV w2c 4x4, pixel K).

- :func:`interpolate`: a smooth path through the input cameras in capture order. Centres
  follow a C2 cubic spline, rotations scipy's ``RotationSpline`` (C2 in angular rate), so
  there is no kink at the keys, which a piecewise slerp would have. Intrinsics follow a
  monotone PCHIP (no focal overshoot). Every key is a frame of the output.
- :func:`orbit`: a circle around the look-at point (object captures).
- :func:`spiral`: LLFF's ``render_path_spiral`` (forward-facing captures).
- :func:`classify_layout` / :func:`auto_trajectory` pick one of the three from the cameras.
- :func:`load_camera_path` / :func:`save_camera_path`: nerfstudio ``camera_path.json``.
- :func:`save_cameras_json` / :func:`load_cameras_json`: our own camera list, in the input
  world when a :class:`~pointweave.normalize.Similarity` is given.

Tensors in, float64 tensors out; the work is on a few hundred 4x4 matrices, so it runs in
numpy/scipy on the CPU.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.spatial.transform import Rotation, RotationSpline
from torch import Tensor

from pipelines.render.pose_math import as_numpy as _np
from pipelines.render.pose_math import as_tensor as _out
from pipelines.render.pose_math import centres_of as _centres
from pipelines.render.pose_math import w2c_from as _w2c_from
from pointweave.atomic import atomic_file
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity

__all__ = [
    "CameraPathError",
    "CameraPathFile",
    "LAYOUTS",
    "auto_trajectory",
    "camera_path_fps",
    "capture_order",
    "classify_layout",
    "interpolate",
    "key_frame_indices",
    "load_camera_path",
    "load_cameras_json",
    "look_at_point",
    "look_at_w2c",
    "world_up",
    "orbit",
    "read_camera_path",
    "save_camera_path",
    "save_cameras_json",
    "spiral",
    "trajectory_fps",
]

LAYOUTS = ("object", "forward", "walk")
CAMERAS_SCHEMA = "pointweave.cameras"

# OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class CameraPathError(PointWeaveError):
    """A camera path or camera list file that is missing, malformed or holds unusable cameras."""


# ----------------------------------------------------------------------------------------------
# small geometry helpers (numpy, float64)

def _forward(w2c: np.ndarray) -> np.ndarray:
    """World direction of each camera's optical axis (+z of OpenCV), ``(..., 3)``."""
    return w2c[..., 2, :3]


def _up(w2c: np.ndarray) -> np.ndarray:
    """World direction of each camera's up (-y of OpenCV), ``(..., 3)``."""
    return -w2c[..., 1, :3]


def _normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _check_keys(w2c_keys, K_keys) -> tuple[np.ndarray, np.ndarray]:
    w2c = _np(w2c_keys)
    K = _np(K_keys)
    if w2c.ndim != 3 or w2c.shape[1:] != (4, 4) or w2c.shape[0] < 1:
        raise ValueError(f"w2c_keys must be (N, 4, 4), got {w2c.shape}")
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (w2c.shape[0], 3, 3)).copy()
    if K.shape != (w2c.shape[0], 3, 3):
        raise ValueError(f"K_keys must be (N, 3, 3) or (3, 3), got {K.shape}")
    return w2c, K


def look_at_w2c(eye, target, up) -> Tensor:
    """OpenCV w2c of cameras at ``eye`` ``(..., 3)`` looking at ``target`` ``(..., 3)``.

    ``up`` ``(3,)`` or ``(..., 3)`` is the world direction that should point up in the
    image (the camera's -y). Returns ``(..., 4, 4)``.
    """
    eye, target, up = _np(eye), _np(target), _np(up)
    z = _normalize(target - eye)
    x = np.cross(-up * np.ones_like(z), z)
    # looking straight along `up`: any x perpendicular to z will do
    degenerate = np.linalg.norm(x, axis=-1, keepdims=True) < 1e-9
    alt = np.cross(np.broadcast_to([1.0, 0.0, 0.0], z.shape), z)
    alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) < 1e-9,
                   np.cross(np.broadcast_to([0.0, 1.0, 0.0], z.shape), z), alt)
    x = _normalize(np.where(degenerate, alt, x))
    y = np.cross(z, x)
    R_w2c = np.stack([x, y, z], axis=-2)  # rows are the camera axes in world coordinates
    return _out(_w2c_from(R_w2c, eye))


def look_at_point(w2c) -> Tensor:
    """The point closest, in least squares, to every camera's optical axis: ``(N, 4, 4) -> (3,)``.

    Solves ``sum_i (I - d_i d_i^T) x = sum_i (I - d_i d_i^T) C_i``. With (nearly) parallel axes
    the system is singular along the common direction; ``lstsq`` then returns the
    minimum-norm solution, so check :func:`classify_layout` before trusting it.
    """
    w2c = _np(w2c)
    C, d = _centres(w2c), _normalize(_forward(w2c))
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    A = P.sum(0)
    b = np.einsum("nij,nj->i", P, C)
    x, *_ = np.linalg.lstsq(A, b, rcond=1e-6)
    return _out(x)


def world_up(w2c) -> Tensor:
    """The scene's up direction ``(3,)`` from cameras ``(N, 4, 4)``.

    Photographers rarely roll the camera, so every camera's x axis is close to horizontal:
    up is the direction most orthogonal to all of them (the least eigenvector of
    ``sum x_i x_i^T``), signed like the cameras' mean up. The plain mean of the cameras' up
    vectors would tilt towards the object on a partial orbit, where every camera looks down
    at it. With all x axes parallel (a forward capture) it falls back to that mean.
    """
    w2c = _np(w2c)
    mean_up = _up(w2c).sum(0)
    right = w2c[:, 0, :3]
    evals, evecs = np.linalg.eigh(right.T @ right)
    if evals[1] < 0.05 * len(right):
        return _out(_normalize(mean_up))
    up = evecs[:, 0]
    return _out(up if up @ mean_up >= 0 else -up)


def _mean_frame(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average camera (LLFF ``poses_avg``): mean centre, mean forward, an up orthogonal to it."""
    C = _centres(w2c).mean(0)
    fwd = _normalize(_forward(w2c).sum(0))
    up = _up(w2c).sum(0)
    up = _normalize(up - fwd * (up @ fwd))
    return C, fwd, up


# ----------------------------------------------------------------------------------------------
# interpolation through the keys

def key_frame_indices(w2c_keys, num_frames: int, alpha: float = 1.0) -> np.ndarray:
    """Frame index of every key ``(N,)`` in a path of ``num_frames`` frames.

    Frames are shared out in proportion to ``d_i ** alpha``, with ``d_i`` the distance between
    consecutive centres plus their rotation angle scaled so that a 180° turn counts like the
    whole camera extent (pure rotations still get frames). ``alpha = 1`` (chord length) gives
    a near-constant on-screen speed, what a fly-through wants; ``alpha = 0.5`` is the
    centripetal parameterization. Every segment gets at least one frame.
    """
    w2c = _np(w2c_keys)
    N = w2c.shape[0]
    if N == 1:
        return np.zeros(1, dtype=np.int64)
    if num_frames < N:
        raise ValueError(f"interpolating {N} keys needs at least {N} frames, got {num_frames}")
    C = _centres(w2c)
    extent = max(float(np.linalg.norm(C - C.mean(0), axis=-1).max()) * 2, 1e-9)
    step = np.linalg.norm(np.diff(C, axis=0), axis=-1)
    rel = Rotation.from_matrix(w2c[1:, :3, :3]) * Rotation.from_matrix(w2c[:-1, :3, :3]).inv()
    angle = rel.magnitude()
    d = step + angle / math.pi * extent
    if d.max() <= 0:
        d = np.ones_like(d)
    s = np.maximum(d, 1e-6 * d.max()) ** alpha
    idx = np.rint(np.concatenate([[0.0], np.cumsum(s)]) / s.sum() * (num_frames - 1)).astype(np.int64)
    for i in range(1, N):  # strictly increasing, ends fixed
        idx[i] = max(idx[i], idx[i - 1] + 1)
    idx[-1] = num_frames - 1
    for i in range(N - 2, -1, -1):
        idx[i] = min(idx[i], idx[i + 1] - 1)
    return idx


def capture_order(w2c) -> Tensor:
    """An order ``(N,)`` of cameras ``(N, 4, 4)`` along the capture, for unordered inputs.

    A greedy nearest-neighbour chain over :func:`key_frame_indices`' pose distance, started at
    the camera farthest from the centroid (an end of the path). Scenes whose views are already
    in capture order (video frames, COLMAP images sorted by name) should not need this.
    """
    w2c = _np(w2c)
    N = w2c.shape[0]
    C = _centres(w2c)
    extent = max(float(np.linalg.norm(C - C.mean(0), axis=-1).max()) * 2, 1e-9)
    R = Rotation.from_matrix(w2c[:, :3, :3])
    angle = np.stack([(R * R[i].inv()).magnitude() for i in range(N)])
    dist = np.linalg.norm(C[:, None] - C[None], axis=-1) + angle / math.pi * extent
    order = [int(np.linalg.norm(C - C.mean(0), axis=-1).argmax())]
    left = set(range(N)) - set(order)
    while left:
        nxt = min(left, key=lambda j: dist[order[-1], j])
        order.append(nxt)
        left.remove(nxt)
    return torch.tensor(order, dtype=torch.int64)


def interpolate(w2c_keys, K_keys, num_frames: int, alpha: float = 1.0) -> tuple[Tensor, Tensor]:
    """A smooth path through the keys in the given (capture) order.

    Args:
        w2c_keys: ``(N, 4, 4)`` key cameras in capture order.
        K_keys: ``(N, 3, 3)`` (or one ``(3, 3)``) key intrinsics.
        num_frames: F >= N output frames; key i is frame ``key_frame_indices(...)[i]`` exactly.
        alpha: knot spacing exponent (see :func:`key_frame_indices`).
    Returns:
        w2c ``(F, 4, 4)`` and K ``(F, 3, 3)``, float64.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    N = w2c.shape[0]
    if N == 1:
        return _out(np.repeat(w2c, num_frames, 0)), _out(np.repeat(K, num_frames, 0))
    knots = key_frame_indices(w2c, num_frames, alpha).astype(np.float64)
    times = np.arange(num_frames, dtype=np.float64)
    # Parameter = frame index, so uniform sampling keeps the spline's smoothness in the frames.
    centres = CubicSpline(knots, _centres(w2c), bc_type="natural")(times)
    rotations = RotationSpline(knots, Rotation.from_matrix(w2c[:, :3, :3]))(times).as_matrix()
    out_K = PchipInterpolator(knots, K.reshape(N, 9))(times).reshape(num_frames, 3, 3)
    out_w2c = _w2c_from(rotations, centres)
    out_w2c[knots.astype(np.int64)] = w2c  # exact keys, not 1e-16 away
    out_K[knots.astype(np.int64)] = K
    return _out(out_w2c), _out(out_K)


# ----------------------------------------------------------------------------------------------
# orbit and spiral

def orbit(w2c_keys, K_keys, num_frames: int, center=None, up=None, radius: float | None = None,
          height: float | None = None, turns: float = 1.0) -> tuple[Tensor, Tensor]:
    """Cameras on a circle around ``center``, all looking at it.

    Defaults come from the keys: ``center`` the :func:`look_at_point`, ``up`` :func:`world_up`,
    ``radius`` and ``height`` the keys' mean horizontal distance from and mean height above
    the centre; the orbit starts at the first key's azimuth and runs ``turns`` times round
    (the last frame stops one step short of the first, so a loop plays seamlessly).
    K is the first key's. Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)``.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    centre = _np(look_at_point(w2c) if center is None else center)
    up_vec = _normalize(_np(world_up(w2c)) if up is None else _np(up))
    offsets = _centres(w2c) - centre
    heights = offsets @ up_vec
    horizontal = offsets - heights[:, None] * up_vec
    r = float(np.linalg.norm(horizontal, axis=-1).mean()) if radius is None else float(radius)
    h = float(heights.mean()) if height is None else float(height)
    if r <= 0:
        raise ValueError("orbit radius must be positive (are all cameras above the centre?)")
    a = horizontal[0] if np.linalg.norm(horizontal[0]) > 1e-9 else np.cross(up_vec, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(up_vec, [0.0, 1.0, 0.0])
    a = _normalize(a)
    b = np.cross(up_vec, a)
    theta = np.linspace(0.0, 2 * math.pi * turns, num_frames, endpoint=False)
    eyes = centre + r * (np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * b) + h * up_vec
    return look_at_w2c(eyes, np.broadcast_to(centre, eyes.shape), up_vec), _out(np.repeat(K[:1], num_frames, 0))


def spiral(w2c_keys, K_keys, num_frames: int, near: float | None = None, far: float | None = None,
           focus_depth: float | None = None, radii=None, rotations: float = 2.0,
           zrate: float = 0.5) -> tuple[Tensor, Tensor]:
    """LLFF's spiral (``render_path_spiral``) around the average camera, in OpenCV axes.

    The camera circles the average centre by ``radii`` (x, y, z in the average camera's axes;
    default LLFF's 90th percentile of the keys' offsets) while looking at a focus point
    ``focus_depth`` in front. Focus: given; else LLFF's ``1 / (0.25 / (0.9 near) + 0.75 / (5 far))``
    when near/far are known; else the look-at point's depth when the optical axes converge in
    front; else 5x the largest radius (1 with a single camera, whose radii default to 5% of
    the focus depth). K is the first key's. Returns ``(F, 4, 4)``, ``(F, 3, 3)``.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    C_avg, fwd, up = _mean_frame(w2c)
    right = np.cross(-up, fwd)  # OpenCV x = y × z with y = -up
    axes = np.stack([right, -up, fwd])  # rows: average camera's x, y, z
    if radii is None:
        offsets = (_centres(w2c) - C_avg) @ axes.T
        rads = np.percentile(np.abs(offsets), 90, axis=0)
    else:
        rads = _np(radii).reshape(3)
    if focus_depth is None:
        if near is not None and far is not None:
            focus_depth = 1.0 / (0.25 / (0.9 * near) + 0.75 / (5.0 * far))
        elif rads.max() > 0:
            depth = float((_np(look_at_point(w2c)) - C_avg) @ fwd)
            spread = float(rads.max())
            focus_depth = depth if 0 < depth < 1e3 * spread else 5.0 * spread
        else:  # one camera and no depth range: one unit ahead (about the normalized scene size)
            focus_depth = 1.0
    if rads.max() <= 0:
        rads = np.full(3, 0.05 * focus_depth)
    focus = C_avg + focus_depth * fwd
    theta = np.linspace(0.0, 2 * math.pi * rotations, num_frames, endpoint=False)
    # LLFF's offset [cos, -sin, -sin(zrate θ)] in OpenGL axes is [cos, sin, sin(zrate θ)] in OpenCV's.
    local = np.stack([np.cos(theta), np.sin(theta), np.sin(theta * zrate)], -1) * rads
    eyes = C_avg + local @ axes
    return look_at_w2c(eyes, np.broadcast_to(focus, eyes.shape), up), _out(np.repeat(K[:1], num_frames, 0))


# ----------------------------------------------------------------------------------------------
# choosing a trajectory

def classify_layout(w2c, object_min_angle: float = 45.0, forward_max_angle: float = 35.0) -> str:
    """``"object"``, ``"forward"`` or ``"walk"`` from the camera layout ``(N, 4, 4)``.

    - object: the optical axes span at least ``object_min_angle`` degrees (largest pairwise
      angle) and their look-at point lies in front of every camera, close to the axes (median
      off-axis distance under 0.3 of the depth): cameras around a thing.
    - forward: every axis within ``forward_max_angle`` of the mean and the cameras spread
      sideways more than along the view (LLFF-style handheld captures).
    - walk: anything else (the camera travels through the scene).
    """
    w2c = _np(w2c)
    if w2c.shape[0] < 2:
        return "forward"
    d = _normalize(_forward(w2c))
    C = _centres(w2c)
    pairwise = np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0))).max()
    if pairwise >= object_min_angle:
        x = _np(look_at_point(w2c))
        along = np.einsum("ni,ni->n", x - C, d)
        off_axis = np.linalg.norm((x - C) - along[:, None] * d, axis=-1)
        # the axes must really meet there, not just pass near it (a walk round a block)
        if np.all(along > 0) and np.median(off_axis / along) < 0.3:
            return "object"
    C_avg, fwd, up = _mean_frame(w2c)
    from_mean = np.degrees(np.arccos(np.clip(d @ fwd, -1.0, 1.0))).max()
    offsets = C - C_avg
    along = np.ptp(offsets @ fwd)
    lateral = np.linalg.norm(offsets - (offsets @ fwd)[:, None] * fwd, axis=-1).max() * 2
    if from_mean <= forward_max_angle and along <= lateral:
        return "forward"
    return "walk"


def auto_trajectory(w2c_keys, K_keys, num_frames: int, layout: str | None = None,
                    near: float | None = None, far: float | None = None) -> tuple[Tensor, Tensor, str]:
    """Orbit for object captures, spiral for forward-facing ones, interpolation otherwise.

    ``layout`` overrides :func:`classify_layout`. Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` and
    the layout used.
    """
    layout = classify_layout(w2c_keys) if layout is None else layout
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "object":
        w2c, K = orbit(w2c_keys, K_keys, num_frames)
    elif layout == "forward":
        w2c, K = spiral(w2c_keys, K_keys, num_frames, near=near, far=far)
    else:
        w2c, K = interpolate(w2c_keys, K_keys, num_frames)
    return w2c, K, layout


# ----------------------------------------------------------------------------------------------
# files
#
# nerfstudio's camera_path.json stores OpenGL camera-to-world matrices and a vertical FOV.
# This module is the import edge for trajectories, so the conversion to OpenCV w2c + pixel K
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
