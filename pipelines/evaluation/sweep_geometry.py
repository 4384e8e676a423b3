"""Consistency sweeps' geometry: the transformed target cameras, the GT warped by the induced homography,
and the world scaled about its origin (definitions in :mod:`pipelines.evaluation.sweeps`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.transform import warp_perspective
from torch import Tensor

from pipelines.evaluation.sweep_config import VALID_THRESHOLD, Setting
from pointweave.cameras import Cameras
from pointweave.scene import Scene

__all__ = ["roll_matrix", "transform_camera", "transform_cameras", "warp_to_camera", "scale_w2c", "scale_scene"]


def roll_matrix(theta_deg: float, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """``R_z(θ)`` ``(3, 3)``: rotation about the camera's optical axis (+x turns towards +y)."""
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def transform_camera(K: Tensor, w2c: Tensor, setting: Setting) -> tuple[Tensor, Tensor, Tensor]:
    """The transformed camera and the homography taking GT pixels to its pixels.

    Args:
        K: ``(..., 3, 3)`` pixel intrinsics; w2c: ``(..., 4, 4)`` OpenCV world-to-camera.
        setting: a camera axis (roll, fov, anisotropy); world scale is not a camera change here
            (see :func:`scale_scene`) and returns the camera unchanged with ``H = I``.
    Returns:
        ``K'`` ``(..., 3, 3)`` and ``w2c'`` ``(..., 4, 4)`` in the input dtypes, and
        ``H = K' R K⁻¹`` ``(..., 3, 3)`` float64 in this project's continuous pixel coordinates
        (pixel (row i, column j) has its centre at ``(j + 0.5, i + 0.5)``).
    """
    K64, w2c64 = K.to(torch.float64), w2c.to(torch.float64)
    R = torch.eye(3, dtype=torch.float64, device=K.device)
    K_new, w2c_new = K64.clone(), w2c64.clone()
    if setting.axis == "roll":
        R = roll_matrix(setting.value, device=K.device)
        R4 = torch.eye(4, dtype=torch.float64, device=K.device)
        R4[:3, :3] = R
        w2c_new = R4 @ w2c64
    elif setting.axis == "fov":
        K_new[..., 0, 0] *= setting.value
        K_new[..., 1, 1] *= setting.value
        K_new[..., 0, 1] *= setting.value  # a skew term scales with the focal lengths
    elif setting.axis == "anisotropy":
        root = math.sqrt(setting.value)
        K_new[..., 0, 0] *= root
        K_new[..., 0, 1] *= root
        K_new[..., 1, 1] /= root
    H = K_new @ R @ torch.linalg.inv(K64)
    return K_new.to(K.dtype), w2c_new.to(w2c.dtype), H


def transform_cameras(cameras: Cameras, setting: Setting) -> tuple[Cameras, Tensor]:
    """:func:`transform_camera` on a :class:`Cameras` batch; returns the cameras and ``H`` ``(..., 3, 3)``."""
    K, w2c, H = transform_camera(cameras.K, cameras.w2c, setting)
    return Cameras(K, w2c, cameras.height, cameras.width), H


def _index_homography(H: Tensor) -> Tensor:
    """Continuous-pixel homography -> kornia's integer-centre pixel coordinates (``p_idx = p - 0.5``)."""
    S = torch.eye(3, dtype=H.dtype, device=H.device)
    S[0, 2] = S[1, 2] = 0.5
    S_inv = torch.eye(3, dtype=H.dtype, device=H.device)
    S_inv[0, 2] = S_inv[1, 2] = -0.5
    return S_inv @ H @ S


def warp_to_camera(images: Tensor, homography: Tensor) -> tuple[Tensor, Tensor]:
    """Warp GT images into transformed cameras of the same size, with the valid-pixel mask.

    Args:
        images: ``(..., C, H, W)`` float.
        homography: ``(..., 3, 3)`` GT pixels -> new pixels (continuous coordinates, as
            :func:`transform_camera` returns it).
    Returns:
        warped ``(..., C, H, W)`` (bilinear, zeros outside the GT) and mask ``(..., H, W)`` bool,
        True where the warped GT is fully covered (see the module docstring).
    """
    *lead, C, Hh, Ww = images.shape
    flat = images.reshape(-1, C, Hh, Ww)
    M = _index_homography(homography.to(torch.float64)).reshape(-1, 3, 3)
    if M.shape[0] != flat.shape[0]:
        raise ValueError(f"{flat.shape[0]} images but {M.shape[0]} homographies")
    # kornia refuses a float64 M with a float32 image; the matrix is built in float64 for accuracy
    M = M.to(flat.dtype)
    warped = warp_perspective(flat, M, (Hh, Ww), mode="bilinear", padding_mode="zeros", align_corners=True)
    cover = warp_perspective(torch.ones_like(flat[:, :1]), M, (Hh, Ww), mode="bilinear", padding_mode="zeros",
                             align_corners=True)
    invalid = (cover < VALID_THRESHOLD).to(flat.dtype)
    # erode the valid region by one pixel; max_pool pads with -inf, so the image border stays valid
    invalid = F.max_pool2d(invalid, kernel_size=3, stride=1, padding=1)
    mask = invalid[:, 0] < 0.5
    return warped.reshape(*lead, C, Hh, Ww), mask.reshape(*lead, Hh, Ww)


def scale_w2c(w2c, scale: float):
    """World-to-camera ``(..., 4, 4)`` (numpy or torch) of the world scaled by ``scale`` about its
    origin: ``t' = s t`` (the camera centre ``-Rᵀ t`` scales by s, the rotation is unchanged)."""
    out = w2c.copy() if isinstance(w2c, np.ndarray) else w2c.clone()
    out[..., :3, 3] = out[..., :3, 3] * scale
    return out


def scale_scene(scene: Scene, scale: float) -> Scene:
    """The same Scene in a world scaled by ``scale``: camera centres, near and far × scale.

    Images are unchanged (a scaled world photographs the same); depth files are not rewritten
    (the sweeps do not read them).
    """
    views = [dataclasses.replace(v, w2c=scale_w2c(v.w2c, scale),
                                 near=None if v.near is None else v.near * scale,
                                 far=None if v.far is None else v.far * scale) for v in scene.views]
    return Scene(scene.root, views, dict(scene.provenance))
