"""Other projects' camera conventions -> PointWeave's (OpenCV axes, world-to-camera, pixel K).

Every importer converts through these functions, so each convention is written down once.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "OPENGL_TO_OPENCV",
    "nearest_rotation",
    "rigid_w2c",
    "w2c_from_c2w_opencv",
    "w2c_from_c2w_opengl",
    "c2w_opengl_from_llff",
]

# Camera-axis flip between OpenGL/Blender (x right, y up, looking along -z) and OpenCV
# (x right, y down, looking along +z); right-multiplying a c2w flips the camera's own axes.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius) to ``R`` ``(3, 3)``; removes float drift in stored poses."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rigid_w2c(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(3, 3)``, ``(3,)`` -> ``(4, 4)`` world-to-camera with R snapped to a rotation."""
    w2c = np.eye(4)
    w2c[:3, :3] = nearest_rotation(np.asarray(R, dtype=np.float64))
    w2c[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return w2c


def w2c_from_c2w_opencv(c2w: np.ndarray) -> np.ndarray:
    """``(4, 4)`` or ``(3, 4)`` camera-to-world with OpenCV axes -> ``(4, 4)`` w2c (closed-form inverse)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    R = nearest_rotation(c2w[:3, :3])
    C = c2w[:3, 3]
    return rigid_w2c(R.T, -R.T @ C)


def w2c_from_c2w_opengl(c2w: np.ndarray) -> np.ndarray:
    """NeRF / instant-ngp / Blender ``transform_matrix`` (c2w, OpenGL axes) -> OpenCV w2c ``(4, 4)``.

    The rotation part may carry a uniform scale in some exports; it is removed before inverting.
    """
    c2w = np.array(c2w, dtype=np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
    return w2c_from_c2w_opencv(c2w @ OPENGL_TO_OPENCV)


def c2w_opengl_from_llff(pose: np.ndarray) -> np.ndarray:
    """LLFF ``(3, 4)`` (or the ``(3, 5)`` block with hwf) with columns [down, right, back, centre]
    -> OpenGL c2w ``(4, 4)`` with columns [right, up, back, centre] = [col1, -col0, col2, col3]."""
    pose = np.asarray(pose, dtype=np.float64)
    c2w = np.eye(4)
    c2w[:3, 0] = pose[:, 1]
    c2w[:3, 1] = -pose[:, 0]
    c2w[:3, 2] = pose[:, 2]
    c2w[:3, 3] = pose[:, 3]
    return c2w
