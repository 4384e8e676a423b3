"""Camera effects that make rendered views look like photos: vignetting, exposure and white
balance per view, mild optical blur, sensor noise, JPEG compression (OpenCV)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["PhotometricConfig", "apply_photometric", "capture_vignette"]


@dataclass
class PhotometricConfig:
    """Strengths of the effects; set everything to 0 / None for clean renders."""

    exposure_sigma: float = 0.15        # log-gain std between views (auto exposure drift)
    white_balance_sigma: float = 0.04   # per-channel log-gain std between views
    vignette_max: float = 0.35          # darkening at the corners, per capture
    blur_sigma_max: float = 0.7         # Gaussian blur in pixels, per view
    noise_max: float = 0.02             # read-noise std; shot noise scales with it
    jpeg_quality: tuple[int, int] | None = (70, 96)  # None = lossless
    jpeg_probability: float = 0.8


def capture_vignette(rng: np.random.Generator, cfg: PhotometricConfig, height: int, width: int) -> np.ndarray:
    """One lens's radial falloff ``(H, W, 1)``, shared by all views of a capture."""
    strength = rng.uniform(0, cfg.vignette_max)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx + 0.5) / width - 0.5) ** 2 + ((yy + 0.5) / height - 0.5) ** 2
    return (1.0 - strength * r2 / 0.5)[..., None]


def apply_photometric(image: np.ndarray, rng: np.random.Generator, cfg: PhotometricConfig,
                      vignette: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float linear-ish render -> photo-like ``(H, W, 3)`` float32 in [0, 1]."""
    gain = np.exp(rng.normal(0, cfg.exposure_sigma) + rng.normal(0, cfg.white_balance_sigma, 3))
    out = image * vignette * gain.astype(np.float32)
    sigma = rng.uniform(0, cfg.blur_sigma_max)
    if sigma > 0.15:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    read = rng.uniform(0, cfg.noise_max)
    if read > 0:
        std = read * np.sqrt(1.0 + 2.0 * np.clip(out, 0, None))  # read + shot noise
        out = out + std * rng.standard_normal(out.shape).astype(np.float32)
    out = np.clip(out, 0, 1).astype(np.float32)
    if cfg.jpeg_quality is not None and rng.random() < cfg.jpeg_probability:
        quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        bgr = cv2.cvtColor((out * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    return out
