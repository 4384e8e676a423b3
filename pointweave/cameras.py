"""Camera geometry: the one vocabulary every part of PointWeave speaks.

Conventions (converted to at the edge, in ``ingest/``, and nowhere else):

- OpenCV camera axes: x right, y down, z forward.
- Extrinsics are world-to-camera 4x4 matrices ``w2c``: ``x_cam = R @ X_world + t``.
- Intrinsics ``K`` are 3x3 in pixels.
- Pixel ``(u, v)`` addresses the image plane continuously; the centre of pixel
  (row i, column j) is ``(j + 0.5, i + 0.5)``.
- Depth is z-depth in the camera frame, not the length along the ray.

Every function broadcasts over any leading batch shape ``...`` (except :func:`look_at_w2c`, one
camera). This is the torch pose module; the numpy one (paths, capture statistics) is
:mod:`pointweave.poses`.
"""

from __future__ import annotations

from dataclasses import dataclass

import kornia.geometry.linalg as KL
import torch
from torch import Tensor

__all__ = [
    "Cameras",
    "c2w_from_w2c",
    "camera_centres",
    "crop_intrinsics",
    "look_at_w2c",
    "pixel_grid",
    "project",
    "rays",
    "relative_pose",
    "resize_intrinsics",
    "unproject_depth",
    "unproject_pixels",
]


def c2w_from_w2c(w2c: Tensor) -> Tensor:
    """Invert rigid world-to-camera matrices ``(..., 4, 4)`` -> camera-to-world ``(..., 4, 4)``.

    Uses the closed form ``[R^T | -R^T t]`` (kornia's ``inverse_transformation``),
    which is exact for rigid transforms and cheaper and stabler than ``torch.linalg.inv``.
    """
    batch_shape = w2c.shape[:-2]
    flat = w2c.reshape(-1, 4, 4)
    return KL.inverse_transformation(flat).reshape(*batch_shape, 4, 4)


def camera_centres(w2c: Tensor) -> Tensor:
    """Camera centres in world coordinates, ``(..., 4, 4) -> (..., 3)``: ``C = -R^T t``."""
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    return -(R.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)


def look_at_w2c(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """OpenCV world-to-camera ``(4, 4)`` float64 of one camera at ``eye`` ``(3,)`` looking at ``target`` ``(3,)``.

    ``up`` ``(3,)`` is the world direction that points up in the image (default ``-y``, OpenCV's up
    when the world is a camera frame).
    """
    eye = eye.double()
    target = target.double()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64) if up is None else up.double()
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)  # right = forward × up   (y down, so up = −y)
    if x.norm() < 1e-9:
        x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows: camera axes in world
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def relative_pose(w2c_from: Tensor, w2c_to: Tensor) -> Tensor:
    """Rigid transform taking camera-``from`` coordinates to camera-``to`` coordinates.

    ``(..., 4, 4), (..., 4, 4) -> (..., 4, 4)``, equal to ``w2c_to @ inverse(w2c_from)``.
    """
    return w2c_to @ c2w_from_w2c(w2c_from)


def pixel_grid(height: int, width: int, stride: int = 1, device=None, dtype=torch.float32) -> Tensor:
    """Pixel-centre coordinates ``(H // stride, W // stride, 2)`` in (u, v) order.

    With ``stride > 1`` each sample is the centre of a ``stride x stride`` block,
    e.g. stride 4 gives ``u = 4 j + 2``.
    """
    v = (torch.arange(height // stride, device=device, dtype=dtype) + 0.5) * stride
    u = (torch.arange(width // stride, device=device, dtype=dtype) + 0.5) * stride
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def project(points: Tensor, K: Tensor, w2c: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Project world points into cameras.

    Args:
        points: ``(..., N, 3)`` world points.
        K: ``(..., 3, 3)`` pixel intrinsics.
        w2c: ``(..., 4, 4)`` world-to-camera.
    Returns:
        pixels ``(..., N, 2)`` (u, v) and z-depth ``(..., N)``. Points with depth
        ``<= 0`` get pixels computed with a clamped depth of ``eps`` (sign kept),
        so callers must mask them with ``depth > 0``.
    """
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    cam = points @ R.transpose(-1, -2) + t.unsqueeze(-2)
    depth = cam[..., 2]
    safe = torch.where(depth.abs() < eps, torch.full_like(depth, eps), depth)
    uvw = cam @ K.transpose(-1, -2)
    pixels = uvw[..., :2] / safe.unsqueeze(-1)
    return pixels, depth


def unproject_pixels(pixels: Tensor, depth: Tensor, K: Tensor, w2c: Tensor) -> Tensor:
    """Lift pixels with z-depth to world points.

    Args:
        pixels: ``(..., N, 2)`` (u, v); depth: ``(..., N)``; K ``(..., 3, 3)``; w2c ``(..., 4, 4)``.
    Returns:
        ``(..., N, 3)`` world points.
    """
    ones = torch.ones_like(pixels[..., :1])
    homog = torch.cat([pixels, ones], dim=-1)
    cam_dirs = homog @ torch.linalg.inv(K).transpose(-1, -2)  # z = 1 by construction
    cam = cam_dirs * depth.unsqueeze(-1)
    c2w = c2w_from_w2c(w2c)
    return cam @ c2w[..., :3, :3].transpose(-1, -2) + c2w[..., :3, 3].unsqueeze(-2)


def unproject_depth(depth: Tensor, K: Tensor, w2c: Tensor, stride: int = 1) -> Tensor:
    """Lift depth maps ``(..., H, W)`` sampled at pixel centres to world points ``(..., H, W, 3)``.

    ``stride`` says the depth map is a stride-``s`` sampling of an image ``s`` times
    larger, whose intrinsics ``K`` are given (the stride-4 point lifting of §3.1).
    """
    H, W = depth.shape[-2:]
    grid = pixel_grid(H * stride, W * stride, stride=stride, device=depth.device, dtype=depth.dtype)
    flat = grid.reshape(-1, 2).expand(*depth.shape[:-2], H * W, 2)
    pts = unproject_pixels(flat, depth.reshape(*depth.shape[:-2], H * W), K, w2c)
    return pts.reshape(*depth.shape[:-2], H, W, 3)


def rays(K: Tensor, w2c: Tensor, height: int, width: int, stride: int = 1) -> tuple[Tensor, Tensor]:
    """Per-pixel rays through pixel centres.

    Returns origins ``(..., H', W', 3)`` and unit directions ``(..., H', W', 3)`` in world
    coordinates, with ``H' = height // stride``.
    """
    grid = pixel_grid(height, width, stride=stride, device=K.device, dtype=K.dtype)
    h, w = grid.shape[:2]
    homog = torch.cat([grid, torch.ones_like(grid[..., :1])], dim=-1).reshape(-1, 3)
    cam_dirs = homog @ torch.linalg.inv(K).transpose(-1, -2)  # (..., HW, 3)
    c2w = c2w_from_w2c(w2c)
    dirs = cam_dirs @ c2w[..., :3, :3].transpose(-1, -2)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w[..., :3, 3].unsqueeze(-2).expand_as(dirs)
    batch = dirs.shape[:-2]
    return origins.reshape(*batch, h, w, 3), dirs.reshape(*batch, h, w, 3)


def resize_intrinsics(K: Tensor, scale_x: float | Tensor, scale_y: float | Tensor) -> Tensor:
    """Intrinsics after resizing the image by ``(scale_x, scale_y)`` (new size / old size).

    With pixel centres at +0.5 the continuous image plane scales as a whole, so
    ``fx, cx`` scale by ``scale_x`` and ``fy, cy`` by ``scale_y`` (no half-pixel shift).
    """
    out = K.clone()
    out[..., 0, :] = K[..., 0, :] * scale_x
    out[..., 1, :] = K[..., 1, :] * scale_y
    return out


def crop_intrinsics(K: Tensor, left: float, top: float) -> Tensor:
    """Intrinsics after cropping so the new image starts at pixel ``(left, top)`` of the old one."""
    out = K.clone()
    out[..., 0, 2] = K[..., 0, 2] - left
    out[..., 1, 2] = K[..., 1, 2] - top
    return out


@dataclass
class Cameras:
    """A batch of pinhole cameras sharing one image size.

    Attributes:
        K: ``(..., 3, 3)`` intrinsics in pixels.
        w2c: ``(..., 4, 4)`` world-to-camera extrinsics (OpenCV axes).
        height, width: image size in pixels.
    """

    K: Tensor
    w2c: Tensor
    height: int
    width: int

    def __post_init__(self) -> None:
        if self.K.shape[-2:] != (3, 3) or self.w2c.shape[-2:] != (4, 4):
            raise ValueError(f"Cameras needs K (...,3,3) and w2c (...,4,4), got {tuple(self.K.shape)} "
                             f"and {tuple(self.w2c.shape)}")
        if self.K.shape[:-2] != self.w2c.shape[:-2]:
            raise ValueError(f"K batch shape {tuple(self.K.shape[:-2])} != w2c batch shape "
                             f"{tuple(self.w2c.shape[:-2])}")

    @property
    def batch_shape(self) -> torch.Size:
        return self.K.shape[:-2]

    @property
    def c2w(self) -> Tensor:
        return c2w_from_w2c(self.w2c)

    @property
    def centres(self) -> Tensor:
        """Camera centres ``(..., 3)`` in world coordinates."""
        return camera_centres(self.w2c)

    def __getitem__(self, index) -> Cameras:
        return Cameras(self.K[index], self.w2c[index], self.height, self.width)

    def to(self, *args, **kwargs) -> Cameras:
        return Cameras(self.K.to(*args, **kwargs), self.w2c.to(*args, **kwargs), self.height, self.width)

    def reshape(self, *shape: int) -> Cameras:
        return Cameras(self.K.reshape(*shape, 3, 3), self.w2c.reshape(*shape, 4, 4), self.height, self.width)

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """``(..., N, 3)`` world points -> pixels ``(..., N, 2)`` and z-depth ``(..., N)``."""
        return project(points, self.K, self.w2c)

    def unproject(self, depth: Tensor, stride: int = 1) -> Tensor:
        """Depth maps ``(..., H/stride, W/stride)`` -> world points ``(..., H/stride, W/stride, 3)``."""
        return unproject_depth(depth, self.K, self.w2c, stride=stride)

    def rays(self, stride: int = 1) -> tuple[Tensor, Tensor]:
        """Origins and unit directions ``(..., H/stride, W/stride, 3)``."""
        return rays(self.K, self.w2c, self.height, self.width, stride=stride)

    def resized(self, height: int, width: int) -> Cameras:
        """The same cameras for images resized to ``(height, width)``."""
        K = resize_intrinsics(self.K, width / self.width, height / self.height)
        return Cameras(K, self.w2c, height, width)

    def cropped(self, left: int, top: int, height: int, width: int) -> Cameras:
        """The same cameras for the crop ``[top:top+height, left:left+width]``."""
        return Cameras(crop_intrinsics(self.K, left, top), self.w2c, height, width)

    def center_cropped(self, height: int, width: int) -> Cameras:
        left = (self.width - width) // 2
        top = (self.height - height) // 2
        return self.cropped(left, top, height, width)

    def fov_degrees(self) -> tuple[Tensor, Tensor]:
        """Horizontal and vertical field of view ``(...)`` in degrees (principal point anywhere)."""
        fx, fy = self.K[..., 0, 0], self.K[..., 1, 1]
        cx, cy = self.K[..., 0, 2], self.K[..., 1, 2]
        fov_x = torch.atan(cx / fx) + torch.atan((self.width - cx) / fx)
        fov_y = torch.atan(cy / fy) + torch.atan((self.height - cy) / fy)
        return torch.rad2deg(fov_x), torch.rad2deg(fov_y)
