"""Texture bank for the procedural generator: photo crops, fine printed text, patterns, smooth noise.

The bank is built once per process from a fixed seed (so every sample stays a pure function
of its own seed) and kept as ``uint8`` to stay small in every data-loader worker; a sample
picks a few textures and recolours them itself (see ``synth/scenes.py``).

Photo crops come from the images scikit-image ships in ``skimage.data`` (bundled with the
wheel, nothing is downloaded).
"""

from __future__ import annotations

import functools
import string

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["TEXTURE_SIZE", "TextureBank", "texture_bank", "KINDS"]

TEXTURE_SIZE = 256
KINDS = ("photo", "text", "pattern", "noise", "plain")
# Images bundled inside the scikit-image wheel (no pooch download); gray ones are colourised.
_SKIMAGE_IMAGES = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
                   "retina", "colorwheel", "camera", "coins", "brick", "grass", "gravel", "moon", "page",
                   "text", "clock")
_WORDS = ("the", "view", "point", "weave", "room", "light", "camera", "depth", "scene", "ray", "north",
          "seven", "paper", "index", "photo", "data", "table", "chair", "map", "river", "stone", "glass")


class TextureBank:
    """``textures`` ``(M, 3, S, S)`` uint8 RGB and ``kinds`` ``(M,)`` index into :data:`KINDS`."""

    def __init__(self, textures: Tensor, kinds: Tensor) -> None:
        self.textures = textures
        self.kinds = kinds

    def __len__(self) -> int:
        return int(self.textures.shape[0])

    def of_kind(self, kind: str) -> np.ndarray:
        return np.flatnonzero(self.kinds.numpy() == KINDS.index(kind))


def _smooth_noise(rng: np.random.Generator, size: int, octaves: int = 5, base: int = 4) -> np.ndarray:
    """Multi-octave value noise ``(size, size)`` in [0, 1] (cubic upsampling of random grids)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    cells = base
    for _ in range(octaves):
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
        cells *= 2
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0, 1)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random RGB colours in [0, 1] drawn in HSV so they span hues and brightness."""
    hsv = np.stack([rng.random(n) * 180, 40 + rng.random(n) * 215, 40 + rng.random(n) * 215], -1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return rgb.astype(np.float32) / 255.0


def _colour_map(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Map a gray image ``(S, S)`` in [0, 1] through a random 3-stop gradient -> ``(S, S, 3)``."""
    stops = _palette(rng, 3)
    g = gray[..., None]
    low = stops[0] * (1 - 2 * g) + stops[1] * (2 * g)
    high = stops[1] * (2 - 2 * g) + stops[2] * (2 * g - 1)
    return np.where(g < 0.5, low, high)


def _photo_crop(rng: np.random.Generator, images: list[np.ndarray], size: int) -> np.ndarray:
    img = images[rng.integers(len(images))]
    h, w = img.shape[:2]
    crop = int(rng.uniform(0.2, 0.8) * min(h, w))
    top, left = rng.integers(0, h - crop + 1), rng.integers(0, w - crop + 1)
    patch = img[top:top + crop, left:left + crop]
    patch = cv2.resize(patch, (size, size), interpolation=cv2.INTER_AREA if crop > size else cv2.INTER_CUBIC)
    patch = np.rot90(patch, rng.integers(4))
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    patch = patch.astype(np.float32) / 255.0
    if patch.ndim == 2 or rng.random() < 0.3:
        gray = patch if patch.ndim == 2 else patch.mean(-1)
        return _colour_map(gray, rng)
    # Recolour: permute channels and shift hue so the few source photos give many textures.
    patch = patch[..., rng.permutation(3)]
    hsv = cv2.cvtColor(patch, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(0, 360)) % 360
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.5, 1.3), 0, 1)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def _text(rng: np.random.Generator, size: int) -> np.ndarray:
    """Fine printed text: many short lines of small glyphs, ink on paper (the paper's text wall)."""
    paper = _palette(rng, 1)[0] * 0.3 + 0.7
    ink = _palette(rng, 1)[0] * 0.4
    mask = np.zeros((size, size), np.uint8)  # OpenCV 5 draws text on 8-bit images only
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_DUPLEX,
             cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_COMPLEX_SMALL)
    font = fonts[rng.integers(len(fonts))]
    scale = rng.uniform(0.25, 0.6)
    thickness = 1
    line_h = max(int(cv2.getTextSize("Ag", font, scale, thickness)[0][1] * 1.9), 5)
    y = int(rng.integers(line_h // 2, line_h + 1))
    alphabet = string.ascii_letters + string.digits + ".,;:-()"
    while y < size + line_h:
        words = []
        for _ in range(rng.integers(4, 14)):
            if rng.random() < 0.4:
                words.append(_WORDS[rng.integers(len(_WORDS))])
            else:
                words.append("".join(rng.choice(list(alphabet), rng.integers(1, 9))))
        cv2.putText(mask, " ".join(words), (int(rng.integers(-20, 6)), y), font, scale, 255,
                    thickness, cv2.LINE_AA)
        y += line_h
    alpha = (mask.astype(np.float32) / 255.0)[..., None]
    paper_tex = paper * (0.9 + 0.1 * _smooth_noise(rng, size, octaves=3))[..., None]
    return paper_tex * (1 - alpha) + ink * alpha


def _pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    colours = _palette(rng, 3)
    kind = rng.integers(6)
    warp = _smooth_noise(rng, size, octaves=4) - 0.5
    if kind == 0:  # irregular stripes
        freq = rng.uniform(3, 20)
        field = np.sin(2 * np.pi * (freq * xx + rng.uniform(0.0, 2.0) * warp)) * 0.5 + 0.5
    elif kind == 1:  # checker with uneven cells
        nx, ny = rng.integers(3, 12, size=2)
        field = ((np.floor(xx * nx + 0.3 * warp) + np.floor(yy * ny)) % 2).astype(np.float32)
    elif kind == 2:  # bricks
        rows = rng.integers(4, 12)
        row = np.floor(yy * rows)
        shift = (row % 2) * 0.5
        cols = rng.integers(2, 6)
        u = (xx * cols + shift) % 1.0
        v = (yy * rows) % 1.0
        mortar = (u < 0.05) | (v < 0.08)
        field = np.where(mortar, 0.0, 0.6 + 0.4 * _smooth_noise(rng, size, octaves=3))
    elif kind == 3:  # wood rings
        cx, cy = rng.uniform(-1, 2, size=2)
        r = np.sqrt((xx - cx) ** 2 * rng.uniform(0.05, 0.3) + (yy - cy) ** 2)
        field = np.sin(2 * np.pi * (rng.uniform(8, 30) * r + 2 * warp)) * 0.5 + 0.5
    elif kind == 4:  # marble
        field = np.sin(2 * np.pi * (rng.uniform(1, 4) * (xx + yy) + 4 * warp)) * 0.5 + 0.5
    else:  # polka dots with jitter
        n = rng.integers(4, 12)
        u = (xx * n) % 1.0 - 0.5
        v = (yy * n + 0.2 * warp) % 1.0 - 0.5
        field = (np.sqrt(u ** 2 + v ** 2) < rng.uniform(0.15, 0.4)).astype(np.float32)
    field = np.clip(field, 0, 1)[..., None]
    out = colours[0] * (1 - field) + colours[1] * field
    # Grime so no two repeats of the pattern look identical (helps SfM and matching).
    grime = _smooth_noise(rng, size, octaves=5)[..., None]
    return out * (0.75 + 0.25 * grime) + 0.1 * colours[2] * (grime - 0.5)


def _noise(rng: np.random.Generator, size: int) -> np.ndarray:
    gray = _smooth_noise(rng, size, octaves=int(rng.integers(3, 7)), base=int(rng.integers(2, 9)))
    return _colour_map(gray, rng)


def _plain(rng: np.random.Generator, size: int) -> np.ndarray:
    """Nearly uniform paint or plaster: a flat colour with faint mottling (texture-poor surfaces,
    like the Middlebury temple, where shading carries the shape)."""
    colour = _palette(rng, 1)[0] * 0.6 + 0.4 * rng.random()
    mottle = _smooth_noise(rng, size, octaves=5, base=int(rng.integers(2, 8))) - 0.5
    return colour * (1 + rng.uniform(0.02, 0.12) * mottle[..., None])


def _load_skimage_images() -> list[np.ndarray]:
    import skimage.data  # run-time dependency of the generator (bundled images only)

    images = []
    for name in _SKIMAGE_IMAGES:
        try:
            img = getattr(skimage.data, name)()
        except Exception:  # an image that the installed scikit-image cannot provide offline
            continue
        if img.dtype != np.uint8:
            img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
        if img.ndim == 3:
            img = img[..., :3]
        images.append(img)
    return images


def detail_score(texture: np.ndarray) -> float:
    """Mean absolute Laplacian of the gray texture at half size: how much corner/blob structure
    a feature matcher (SIFT) finds in it."""
    gray = cv2.resize(texture.mean(-1).astype(np.float32), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    return float(np.abs(cv2.Laplacian(gray, cv2.CV_32F, ksize=3)).mean())


def build_texture_bank(seed: int = 0, per_kind: tuple[int, ...] = (64, 24, 32, 24, 12),
                       size: int = TEXTURE_SIZE, oversample: int = 1) -> TextureBank:
    """Make the bank: ``per_kind`` counts for (photo, text, pattern, noise, plain).

    With ``oversample`` > 1, that many candidates are drawn per texture and the most detailed
    (:func:`detail_score`) kept: for the SfM demo, whose walls must give features everywhere.
    """
    rng = np.random.default_rng(seed)
    images = _load_skimage_images()
    textures, kinds = [], []
    makers = {"photo": lambda: _photo_crop(rng, images, size), "text": lambda: _text(rng, size),
              "pattern": lambda: _pattern(rng, size), "noise": lambda: _noise(rng, size),
              "plain": lambda: _plain(rng, size)}
    for kind, count in zip(KINDS, per_kind, strict=True):
        if kind == "photo" and not images:
            continue
        candidates = [np.clip(makers[kind](), 0, 1) for _ in range(count * oversample)]
        if oversample > 1:
            candidates = sorted(candidates, key=detail_score, reverse=True)[:count]
        for tex in candidates:
            textures.append((tex * 255 + 0.5).astype(np.uint8))
            kinds.append(KINDS.index(kind))
    stacked = torch.from_numpy(np.stack(textures)).permute(0, 3, 1, 2).contiguous()
    return TextureBank(stacked, torch.tensor(kinds))


@functools.lru_cache(maxsize=4)
def texture_bank(seed: int = 0, size: int = TEXTURE_SIZE,
                 per_kind: tuple[int, ...] = (64, 24, 32, 24, 12), oversample: int = 1) -> TextureBank:
    """The per-process cached bank (built in a few seconds on first use)."""
    return build_texture_bank(seed, per_kind, size, oversample)
