"""Small float64 helpers on camera poses (OpenCV w2c ``(..., 4, 4)``), shared by the trajectory,
support, auto-path and context-choice modules. The work is on a few hundred 4x4 matrices, so it
runs in numpy on the CPU."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["as_numpy", "as_tensor", "centres_of", "forwards_of", "w2c_from"]


def as_numpy(x) -> np.ndarray:
    """A tensor or array-like as a float64 numpy array."""
    if isinstance(x, Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def as_tensor(x: np.ndarray) -> Tensor:
    """A numpy array as a contiguous float64 tensor."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))


def centres_of(w2c: np.ndarray) -> np.ndarray:
    """Camera centres ``(..., 3)`` of w2c ``(..., 4, 4)``."""
    return -np.einsum("...ji,...j->...i", w2c[..., :3, :3], w2c[..., :3, 3])


def forwards_of(w2c: np.ndarray) -> np.ndarray:
    """Unit optical axes (OpenCV +z) in the world, ``(..., 3)``."""
    f = w2c[..., 2, :3]
    return f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)


def w2c_from(R_w2c: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """w2c ``(..., 4, 4)`` from world-to-camera rotations ``(..., 3, 3)`` and camera centres ``(..., 3)``."""
    out = np.zeros(R_w2c.shape[:-2] + (4, 4))
    out[..., :3, :3] = R_w2c
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_w2c, centres)
    out[..., 3, 3] = 1.0
    return out
