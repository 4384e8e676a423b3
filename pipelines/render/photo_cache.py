"""The Scene's photos at the output resolution, for detail transfer (:mod:`pointweave.model.detail`).

A fly-through at 1280×720 renders the network at its working resolution and takes the detail from the
context photos at (about) the output's resolution. Context sets share photos, so they are kept per
photo: a small LRU of ``(image (3, H, W), K (3, 3))`` at one size.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch
from torch import Tensor

from pointweave.scene import Scene
from pointweave.views import fit_image

__all__ = ["PhotoCache", "fit_photo", "held_size", "photo_size"]


def photo_size(encode_size: tuple[int, int], output_size: tuple[int, int],
               scene_size: tuple[int, int]) -> tuple[int, int]:
    """``(H, W)`` for the context photos: the encode size's aspect at the output's long side, never larger
    than the Scene's photos (``scene_size``) cropped to that aspect, never smaller than the encode size."""
    he, we = encode_size
    sh, sw = scene_size
    crop_scale = min(sh / he, sw / we)  # the photo's centre crop at the encode aspect, over the encode size
    scale = max(min(max(output_size) / max(he, we), crop_scale), 1.0)
    return max(8, int(round(he * scale))), max(8, int(round(we * scale)))


def fit_photo(image: np.ndarray, K: np.ndarray, size: tuple[int, int], oversample: float = 1.0) -> tuple[
        np.ndarray, np.ndarray]:
    """``image`` ``(H0, W0, 3)`` fitted to ``size`` ``(H, W)`` (so it holds no finer detail than that size can),
    then enlarged ``oversample`` times with Lanczos (:attr:`~pointweave.model.detail.DetailConfig.photo_scale`:
    a bicubic sample of the copy is close to an ideal interpolation of the photo); with ``K`` to match."""
    image, K = fit_image(image, K, *size)
    if oversample > 1.0:
        image, K = fit_image(image, K, *held_size(size, oversample), enlarge="lanczos")
    return image, K


def held_size(size: tuple[int, int], oversample: float) -> tuple[int, int]:
    """``size`` ``(H, W)`` enlarged ``oversample`` times (at least 1), as :func:`fit_photo` holds a photo."""
    return (int(round(size[0] * oversample)), int(round(size[1] * oversample))) if oversample > 1.0 else size


class PhotoCache:
    """Photos of ``scene`` fitted (:func:`fit_photo`) to ``size`` ``(H, W)``, held at ``oversample`` times it
    (:attr:`size` is that held size)."""

    def __init__(self, scene: Scene, size: tuple[int, int], capacity: int = 12,
                 device: str | torch.device = "cpu", oversample: float = 1.0) -> None:
        self.fit_size, self.oversample = size, oversample
        self.scene, self.size, self.capacity = scene, held_size(size, oversample), max(1, capacity)
        self.device = torch.device(device)
        self._photos: OrderedDict[int, tuple[Tensor, Tensor]] = OrderedDict()
        self.loads = 0  # photos read and fitted (misses)

    def get(self, view: int) -> tuple[Tensor, Tensor]:
        """``(image (3, H, W) float32 in [0, 1], K (3, 3) float32)`` of Scene view ``view``."""
        if view in self._photos:
            self._photos.move_to_end(view)
            return self._photos[view]
        self.loads += 1
        image, K = fit_photo(self.scene.load_image(view), np.asarray(self.scene.views[view].K, dtype=np.float64),
                             self.fit_size, self.oversample)
        entry = (torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).to(self.device),
                 torch.from_numpy(np.asarray(K, dtype=np.float32)).to(self.device))
        self._photos[view] = entry
        while len(self._photos) > self.capacity:
            self._photos.popitem(last=False)
        return entry

    def stack(self, views: list[int]) -> tuple[Tensor, Tensor]:
        """``(images (1, V, 3, H, W), K (1, V, 3, 3))`` of ``views`` in order."""
        entries = [self.get(v) for v in views]
        return torch.stack([e[0] for e in entries])[None], torch.stack([e[1] for e in entries])[None]
