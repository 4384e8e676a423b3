"""Lens-distorted cameras -> pinhole cameras and resampled images (pycolmap's undistorter).

A Scene holds only pinhole ``K``. SfM output and importers with distortion parameters
(COLMAP SIMPLE_RADIAL/OPENCV models, transforms.json k1/k2/p1/p2) all go through the same
COLMAP undistortion, which picks the pinhole camera so that no blank border remains.
"""

from __future__ import annotations

import numpy as np
import pycolmap

__all__ = ["is_pinhole", "pinhole_K", "undistorted_camera", "undistort_image", "camera_from_opencv"]


def is_pinhole(camera: pycolmap.Camera) -> bool:
    return camera.model_name in ("SIMPLE_PINHOLE", "PINHOLE")


def pinhole_K(camera: pycolmap.Camera) -> np.ndarray:
    """``(3, 3)`` pixel K of a pinhole COLMAP camera (COLMAP also puts pixel centres at +0.5)."""
    if not is_pinhole(camera):
        raise ValueError(f"camera model {camera.model_name} is not pinhole; undistort it first")
    return np.array(camera.calibration_matrix(), dtype=np.float64)


def _options(max_image_size: int = -1) -> pycolmap.UndistortCameraOptions:
    options = pycolmap.UndistortCameraOptions()
    options.blank_pixels = 0.0  # crop to the valid region: no black wedges in the Scene
    options.max_image_size = max_image_size
    return options


def undistorted_camera(camera: pycolmap.Camera) -> pycolmap.Camera:
    """The pinhole camera COLMAP undistorts ``camera`` to (itself when already pinhole)."""
    if is_pinhole(camera):
        return camera
    return pycolmap.undistort_camera(_options(), camera)


def undistort_image(image: np.ndarray, camera: pycolmap.Camera) -> tuple[np.ndarray, pycolmap.Camera]:
    """``(H, W, 3)`` float RGB in [0, 1] seen by ``camera`` -> undistorted image and pinhole camera.

    Pinhole cameras pass through untouched (no resampling blur).
    """
    if is_pinhole(camera):
        return image, camera
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} but the camera is "
                         f"{camera.width}x{camera.height}")
    rgb8 = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    bitmap, pinhole = pycolmap.undistort_image(_options(), pycolmap.Bitmap.from_array(rgb8), camera)
    out = bitmap.to_array()
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=-1)
    return out[..., :3].astype(np.float32) / 255.0, pinhole


def camera_from_opencv(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                       k1: float = 0.0, k2: float = 0.0, p1: float = 0.0, p2: float = 0.0,
                       k3: float = 0.0, k4: float = 0.0, fisheye: bool = False) -> pycolmap.Camera:
    """A COLMAP camera for OpenCV-style distortion parameters (PINHOLE when all are zero)."""
    if fisheye:
        model, params = "OPENCV_FISHEYE", [fx, fy, cx, cy, k1, k2, k3, k4]
    elif k3 or k4:
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, 0.0, 0.0]
    elif k1 or k2 or p1 or p2:
        model, params = "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    else:
        model, params = "PINHOLE", [fx, fy, cx, cy]
    return pycolmap.Camera(model=model, width=int(width), height=int(height),
                           params=np.asarray(params, dtype=np.float64))
