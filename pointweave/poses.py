"""Camera-pose math in numpy (float64), the one home for it outside the torch model code.

Poses are OpenCV world-to-camera ``w2c`` ``(..., 4, 4)`` (x right, y down, z forward); rows 0-2 of
the rotation are the camera's x, y, z axes in world coordinates. The torch counterparts (for the
model, on batched tensors) live in :mod:`pointweave.cameras` (``camera_centres``, ``look_at_w2c``).

Used for paths and capture statistics (a few hundred 4x4 matrices), so it runs on the CPU. Inputs
may be tensors or array-likes (:func:`as_numpy`); outputs are numpy arrays.

Two look-at constructions live here on purpose: :func:`look_at_w2c` (batched, with a fallback for
looking along ``up``) and :func:`look_at_one` (one camera, rolled about its axis, the procedural
generator's). They build the same right = forward x up frame, but the batched norms and
matrix-vector product round differently in the last bit for some vectors, and generated samples
must stay byte-identical, so neither is written in terms of the other.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "as_numpy",
    "as_tensor",
    "centres",
    "forwards",
    "look_at_one",
    "look_at_point",
    "look_at_w2c",
    "ups",
    "unit",
    "w2c_from",
    "world_up",
]


def as_numpy(x) -> np.ndarray:
    """A tensor or array-like as a float64 numpy array."""
    if isinstance(x, Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def as_tensor(x: np.ndarray) -> Tensor:
    """A numpy array as a contiguous float64 tensor."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))


def unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """``v`` ``(..., 3)`` scaled to unit length along the last axis (zero vectors stay zero)."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def centres(w2c: np.ndarray) -> np.ndarray:
    """Camera centres ``(..., 3)`` of w2c ``(..., 4, 4)``: ``C = -R^T t``."""
    return -np.einsum("...ji,...j->...i", w2c[..., :3, :3], w2c[..., :3, 3])


def forwards(w2c: np.ndarray) -> np.ndarray:
    """Unit optical axes (OpenCV +z) in the world, ``(..., 3)``."""
    return unit(w2c[..., 2, :3])


def ups(w2c: np.ndarray) -> np.ndarray:
    """Each camera's up (OpenCV -y) in the world, ``(..., 3)`` (as stored, not renormalized)."""
    return -w2c[..., 1, :3]


def w2c_from(R_w2c: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """w2c ``(..., 4, 4)`` from world-to-camera rotations ``(..., 3, 3)`` and camera centres ``(..., 3)``."""
    out = np.zeros(R_w2c.shape[:-2] + (4, 4))
    out[..., :3, :3] = R_w2c
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_w2c, centres)
    out[..., 3, 3] = 1.0
    return out


def look_at_w2c(eye, target, up) -> np.ndarray:
    """OpenCV w2c ``(..., 4, 4)`` of cameras at ``eye`` ``(..., 3)`` looking at ``target`` ``(..., 3)``.

    ``up`` ``(3,)`` or ``(..., 3)`` is the world direction that should point up in the
    image (the camera's -y).
    """
    eye, target, up = as_numpy(eye), as_numpy(target), as_numpy(up)
    z = unit(target - eye)
    x = np.cross(-up * np.ones_like(z), z)
    # looking straight along `up`: any x perpendicular to z will do
    degenerate = np.linalg.norm(x, axis=-1, keepdims=True) < 1e-9
    alt = np.cross(np.broadcast_to([1.0, 0.0, 0.0], z.shape), z)
    alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) < 1e-9,
                   np.cross(np.broadcast_to([0.0, 1.0, 0.0], z.shape), z), alt)
    x = unit(np.where(degenerate, alt, x))
    y = np.cross(z, x)
    R_w2c = np.stack([x, y, z], axis=-2)  # rows are the camera axes in world coordinates
    return w2c_from(R_w2c, eye)


def look_at_one(eye: np.ndarray, target: np.ndarray, up: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """OpenCV w2c ``(4, 4)`` of one camera at ``eye`` ``(3,)`` looking at ``target``, rolled about its axis.

    ``up`` ``(3,)`` is the world direction that points up in the unrolled image.
    """
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down: any horizontal right will do
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    roll = math.radians(roll_deg)
    right, down = (math.cos(roll) * right + math.sin(roll) * down,
                   -math.sin(roll) * right + math.cos(roll) * down)
    R = np.stack([right, down, forward])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def look_at_point(w2c) -> np.ndarray:
    """The point closest, in least squares, to every camera's optical axis: ``(N, 4, 4) -> (3,)``.

    Solves ``sum_i (I - d_i d_i^T) x = sum_i (I - d_i d_i^T) C_i``. With (nearly) parallel axes
    the system is singular along the common direction; ``lstsq`` then returns the
    minimum-norm solution, so check that the axes converge (an object capture) before trusting it.
    """
    w2c = as_numpy(w2c)
    C, d = centres(w2c), forwards(w2c)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    A = P.sum(0)
    b = np.einsum("nij,nj->i", P, C)
    x, *_ = np.linalg.lstsq(A, b, rcond=1e-6)
    return x


def world_up(w2c) -> np.ndarray:
    """The scene's up direction ``(3,)`` from cameras ``(N, 4, 4)``.

    Photographers rarely roll the camera, so every camera's x axis is close to horizontal:
    up is the direction most orthogonal to all of them (the least eigenvector of
    ``sum x_i x_i^T``), signed like the cameras' mean up. The plain mean of the cameras' up
    vectors would tilt towards the object on a partial orbit, where every camera looks down
    at it. With all x axes parallel (a forward capture) it falls back to that mean.
    """
    w2c = as_numpy(w2c)
    mean_up = ups(w2c).sum(0)
    right = w2c[:, 0, :3]
    evals, evecs = np.linalg.eigh(right.T @ right)
    if evals[1] < 0.05 * len(right):
        return unit(mean_up)
    up = evecs[:, 0]
    return up if up @ mean_up >= 0 else -up
