"""A small reference Gaussian-splat rasterizer (numpy, CPU) and a fixed-size-dot baseline.

Used to check what :mod:`pointweave.splat_export` writes, not to view scenes fast. EWA splatting as
in 3D Gaussian Splatting: each 3D covariance ``Σ`` is projected with the camera Jacobian ``J`` to
``Σ' = J W Σ Wᵀ Jᵀ + 0.3 I`` (the 0.3-pixel² low-pass of the reference renderer), the Gaussians are
sorted by camera depth and alpha-composited front to back, each alpha capped at 0.99.
"""

from __future__ import annotations

import numpy as np

from .splat_export import Splats

__all__ = ["render_splats", "render_dots", "psnr"]

_LOW_PASS = 0.3
_MAX_ALPHA = 0.99
_MIN_ALPHA = 1.0 / 255.0


def _camera_points(positions: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    return positions.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]


def render_splats(splats: Splats, K: np.ndarray, w2c: np.ndarray, height: int, width: int,
                  background: float = 0.0, near: float = 1e-6) -> np.ndarray:
    """Splats -> ``(H, W, 3)`` image in [0, 1] seen by the pinhole camera ``K (3, 3)``, ``w2c (4, 4)``."""
    K, w2c = np.asarray(K, np.float64), np.asarray(w2c, np.float64)
    cam = _camera_points(splats.positions, w2c)
    z = cam[:, 2]
    front = z > near
    idx = np.nonzero(front)[0]
    idx = idx[np.argsort(z[idx], kind="stable")]  # front to back
    cam, z = cam[idx], z[idx]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * cam[:, 0] / z + cx - 0.5  # pixel centres at integer + 0.5 in K's convention
    v = fy * cam[:, 1] / z + cy - 0.5
    J = np.zeros((len(idx), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * cam[:, 0] / z**2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * cam[:, 1] / z**2
    Rw = w2c[:3, :3]
    cov = Splats(splats.positions[idx], splats.scales[idx], splats.rotations[idx], splats.colors[idx],
                 splats.opacities[idx]).covariances()
    cov2 = J @ Rw @ cov @ Rw.T @ np.swapaxes(J, 1, 2) + _LOW_PASS * np.eye(2)
    a, b, c = cov2[:, 0, 0], cov2[:, 0, 1], cov2[:, 1, 1]
    det = a * c - b * b
    inv = np.stack([c / det, -b / det, a / det], -1)  # conic
    radius = np.ceil(3.0 * np.sqrt(0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0))))
    colors = splats.colors[idx].astype(np.float64)
    opac = splats.opacities[idx].astype(np.float64)

    image = np.zeros((height, width, 3))
    T = np.ones((height, width))
    for i in range(len(idx)):
        r = radius[i]
        if not np.isfinite(r) or det[i] <= 0:
            continue
        x0, x1 = max(int(u[i] - r), 0), min(int(u[i] + r) + 1, width)
        y0, y1 = max(int(v[i] - r), 0), min(int(v[i] + r) + 1, height)
        if x0 >= x1 or y0 >= y1:
            continue
        dx = np.arange(x0, x1) - u[i]
        dy = (np.arange(y0, y1) - v[i])[:, None]
        power = -0.5 * (inv[i, 0] * dx * dx + 2 * inv[i, 1] * dx * dy + inv[i, 2] * dy * dy)
        alpha = np.minimum(_MAX_ALPHA, opac[i] * np.exp(power))
        alpha = np.where(alpha < _MIN_ALPHA, 0.0, alpha)
        t = T[y0:y1, x0:x1]
        image[y0:y1, x0:x1] += (t * alpha)[..., None] * colors[i]
        T[y0:y1, x0:x1] = t * (1.0 - alpha)
    return image + T[..., None] * background


def render_dots(splats: Splats, K: np.ndarray, w2c: np.ndarray, height: int, width: int, size: int = 2,
                background: float = 0.0, near: float = 1e-6) -> np.ndarray:
    """The same centres drawn as opaque ``size × size`` z-buffered squares of their colours -> ``(H, W, 3)``."""
    K, w2c = np.asarray(K, np.float64), np.asarray(w2c, np.float64)
    cam = _camera_points(splats.positions, w2c)
    z = cam[:, 2]
    ok = z > near
    cam, z, colors = cam[ok], z[ok], splats.colors[ok].astype(np.float64)
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    # the square's top-left pixel so that it is centred on (u, v)
    x0 = np.floor(u - size / 2.0 + 0.5).astype(np.int64)
    y0 = np.floor(v - size / 2.0 + 0.5).astype(np.int64)
    xs, ys, zs, cs = [], [], [], []
    for oy in range(size):
        for ox in range(size):
            xs.append(x0 + ox)
            ys.append(y0 + oy)
            zs.append(z)
            cs.append(colors)
    x, y, zz, col = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs), np.concatenate(cs)
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    x, y, zz, col = x[inside], y[inside], zz[inside], col[inside]
    pixel = y * width + x
    order = np.lexsort((zz, pixel))  # by pixel, then nearest first
    first = order[np.unique(pixel[order], return_index=True)[1]]
    image = np.full((height * width, 3), float(background))
    image[pixel[first]] = col[first]
    return image.reshape(height, width, 3)


def psnr(image: np.ndarray, reference: np.ndarray) -> float:
    """PSNR in dB of two ``(H, W, 3)`` images in [0, 1]."""
    mse = float(np.mean((np.clip(image, 0, 1) - np.clip(reference, 0, 1)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)
