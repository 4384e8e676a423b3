"""Image metrics as the anchors compute them: PSNR, SSIM, LPIPS-VGG.

- PSNR (DepthSplat/pixelSplat ``src/evaluation/metrics.py``): both images clipped to [0, 1],
  MSE over (c, h, w) per image, ``-10 log10(mse)``.
- SSIM: the same number as ``skimage.metrics.structural_similarity(gt, pred, win_size=11,
  gaussian_weights=True, channel_axis=0, data_range=1.0)``, i.e. an 11-tap Gaussian window
  (sigma 1.5, scipy's truncation at radius 5), sample covariance (``N/(N-1)`` with N = 121),
  C1 = 0.01², C2 = 0.03², and the mean taken over the map cropped by 5 pixels at each border.
  We compute it in torch (batched, any device) rather than calling skimage per image: the
  crop removes exactly the pixels whose window leaves the image, so a "valid" convolution
  gives skimage's cropped map with no padding at all.
- Masked variants (PVSM's "PSNR(M)", computed over valid pixels): PSNR's MSE runs over valid
  pixels only; SSIM averages its map over valid pixels only (the map itself is unchanged).
- LPIPS-VGG (``lpips.LPIPS(net="vgg")``, v0.1): only with real ImageNet VGG16 weights on disk;
  otherwise :func:`load_lpips_vgg` returns ``None`` and callers report "unavailable".
- Edge precision / recall (:func:`edge_scores`): Canny edges of render and photo, both at thresholds
  taken from the photo, matched within a tolerance in pixels.

All functions take ``(..., 3, H, W)`` tensors in [0, 1] and return one value per image ``(...)``
(:func:`edge_scores` two, :func:`canny_edges` an edge map ``(..., H, W)``).
"""

from __future__ import annotations

import math
import os
from functools import cache
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "psnr",
    "ssim",
    "ssim_map",
    "gaussian_window_1d",
    "LPIPSVGG",
    "load_lpips_vgg",
    "find_vgg16_weights",
    "find_lpips_heads",
    "VGG16_HUB_NAME",
    "image_metrics",
    "sharpness_ratio",
    "edge_threshold",
    "canny_edges",
    "edge_scores",
]

SSIM_WIN_SIZE = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03


def _mask_like(mask: Tensor, image: Tensor) -> Tensor:
    """Valid-pixel mask ``(..., H, W)`` or ``(..., 1, H, W)`` -> bool ``(..., 1, H, W)``."""
    if mask.dim() == image.dim() - 1:
        mask = mask.unsqueeze(-3)
    return mask.to(torch.bool)


def psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """PSNR in dB per image: ``(..., C, H, W) x2 -> (...)``.

    Identical images give ``+inf`` (MSE 0), not an error or a huge finite number: the
    caller decides whether to drop or cap them when averaging. With ``mask`` ``(..., H, W)``
    (True = valid) the MSE runs over the valid pixels of every channel; an image with no
    valid pixel gives NaN.
    """
    pred = pred.clamp(0, 1).to(torch.float64)
    gt = gt.clamp(0, 1).to(torch.float64)
    sq = (pred - gt) ** 2
    if mask is None:
        mse = sq.flatten(-3).mean(-1)
    else:
        valid = _mask_like(mask, sq).expand_as(sq)
        mse = (sq * valid).flatten(-3).sum(-1) / valid.flatten(-3).sum(-1)
    return -10.0 * torch.log10(mse)


def gaussian_window_1d(sigma: float = SSIM_SIGMA, win_size: int = SSIM_WIN_SIZE, dtype=torch.float64,
                       device=None) -> Tensor:
    """Normalized 1-D Gaussian taps ``(win_size,)``, as scipy.ndimage builds them."""
    radius = (win_size - 1) // 2
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    taps = torch.exp(-0.5 * (x / sigma) ** 2)
    return taps / taps.sum()


def ssim_map(pred: Tensor, gt: Tensor, data_range: float = 1.0) -> Tensor:
    """SSIM map ``(..., C, H, W) -> (..., C, H - 10, W - 10)`` (skimage's map after its crop).

    Computed in float64 so the result does not depend on the input precision.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"ssim needs equal shapes, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    *batch, C, H, W = pred.shape
    if H < SSIM_WIN_SIZE or W < SSIM_WIN_SIZE:
        raise ValueError(f"ssim needs images of at least {SSIM_WIN_SIZE}x{SSIM_WIN_SIZE}, got {H}x{W}")
    x = pred.to(torch.float64).reshape(-1, 1, H, W)
    y = gt.to(torch.float64).reshape(-1, 1, H, W)
    taps = gaussian_window_1d(device=x.device)
    kx = taps.view(1, 1, 1, -1)
    ky = taps.view(1, 1, -1, 1)

    def blur(z: Tensor) -> Tensor:  # separable, no padding ("valid")
        return F.conv2d(F.conv2d(z, kx), ky)

    stacked = blur(torch.cat([x, y, x * x, y * y, x * y], dim=1).reshape(-1, 1, H, W))
    out_h, out_w = H - SSIM_WIN_SIZE + 1, W - SSIM_WIN_SIZE + 1
    ux, uy, uxx, uyy, uxy = stacked.reshape(x.shape[0], 5, out_h, out_w).unbind(1)
    n = SSIM_WIN_SIZE ** 2
    cov_norm = n / (n - 1)  # skimage's default use_sample_covariance=True
    vx = cov_norm * (uxx - ux * ux)
    vy = cov_norm * (uyy - uy * uy)
    vxy = cov_norm * (uxy - ux * uy)
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux ** 2 + uy ** 2 + c1) * (vx + vy + c2))
    return s.reshape(*batch, C, *s.shape[-2:])


def ssim(pred: Tensor, gt: Tensor, mask: Tensor | None = None, data_range: float = 1.0) -> Tensor:
    """Mean SSIM per image ``(..., C, H, W) x2 -> (...)``, equal to skimage's (see module doc).

    With ``mask`` ``(..., H, W)`` (True = valid) the map is averaged over the valid pixels
    inside skimage's 5-pixel border crop; no valid pixel gives NaN. Inputs are not clipped
    (skimage does not clip either).
    """
    smap = ssim_map(pred, gt, data_range)
    if mask is None:
        return smap.flatten(-3).mean(-1)
    pad = (SSIM_WIN_SIZE - 1) // 2
    valid = _mask_like(mask, pred)[..., pad:-pad, pad:-pad].expand_as(smap)
    return (smap * valid).flatten(-3).sum(-1) / valid.flatten(-3).sum(-1)


# ----------------------------------------------------------------------------------------------
# LPIPS-VGG

VGG16_HUB_NAME = "vgg16-397923af.pth"
# torchvision's vgg16 ``features``: numbers are conv widths, "M" a 2x2 max pool.
_VGG16_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
# lpips' slices of ``features`` ending after relu1_2, relu2_2, relu3_3, relu4_3, relu5_3.
_LPIPS_SLICES = [(0, 4), (4, 9), (9, 16), (16, 23), (23, 30)]
_LPIPS_CHANNELS = [64, 128, 256, 512, 512]
# lpips' ScalingLayer constants (inputs in [-1, 1]).
_LPIPS_SHIFT = (-0.030, -0.088, -0.188)
_LPIPS_SCALE = (0.458, 0.448, 0.450)


def _vgg16_features() -> nn.Sequential:
    """torchvision's ``vgg16().features`` layer for layer, so its state dict loads as is.

    Written here because torchvision cannot be installed beside the project's torch pin.
    """
    layers: list[nn.Module] = []
    in_ch = 3
    for item in _VGG16_CFG:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(in_ch, int(item), kernel_size=3, padding=1), nn.ReLU(inplace=False)]
            in_ch = int(item)
    return nn.Sequential(*layers)


class LPIPSVGG(nn.Module):
    """LPIPS v0.1 with the VGG16 trunk (``lpips.LPIPS(net="vgg")`` in eval mode).

    ``forward(pred, gt)`` takes ``(B, 3, H, W)`` in [0, 1] (lpips' ``normalize=True``) and
    returns ``(B,)``. The trunk is torchvision's layout (``features.N.weight`` keys) and the
    linear heads are lpips' ``lin{k}.model.1.weight`` ``(1, C, 1, 1)``; dropout is a no-op in eval.
    Checked against lpips 0.1.4's own forward (same trunk weights, its real ``vgg.pth`` heads,
    torchvision stubbed out): largest difference 4e-9.
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = _vgg16_features()
        self.heads = nn.ParameterList([nn.Parameter(torch.zeros(1, c, 1, 1)) for c in _LPIPS_CHANNELS])
        self.register_buffer("shift", torch.tensor(_LPIPS_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_LPIPS_SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def load_weights(self, vgg16_state: dict, heads_state: dict) -> None:
        """Load a torchvision VGG16 state dict and lpips' ``vgg.pth`` head weights."""
        trunk = {k[len("features."):]: v for k, v in vgg16_state.items() if k.startswith("features.")}
        self.features.load_state_dict(trunk, strict=True)
        for k, head in enumerate(self.heads):
            head.data.copy_(heads_state[f"lin{k}.model.1.weight"])

    def _taps(self, image: Tensor) -> list[Tensor]:
        x = (image * 2 - 1 - self.shift) / self.scale
        out = []
        for start, stop in _LPIPS_SLICES:
            for layer in self.features[start:stop]:
                x = layer(x)
            out.append(x)
        return out

    def forward(self, pred: Tensor, gt: Tensor) -> Tensor:
        total = torch.zeros(pred.shape[0], dtype=pred.dtype, device=pred.device)
        for fp, fg, head in zip(self._taps(pred), self._taps(gt), self.heads, strict=True):
            fp = fp / (fp.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            fg = fg / (fg.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + ((fp - fg) ** 2 * head).sum(1).mean((-2, -1))
        return total


def find_vgg16_weights(path: str | os.PathLike | None = None) -> Path | None:
    """The VGG16 ImageNet weights: ``path`` if given, else the torch hub cache, else None."""
    if path is not None:
        return Path(path) if Path(path).is_file() else None
    hub = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch")) / "hub" / "checkpoints"
    candidate = hub / VGG16_HUB_NAME
    return candidate if candidate.is_file() else None


def find_lpips_heads(path: str | os.PathLike | None = None) -> Path | None:
    """lpips' ``weights/v0.1/vgg.pth``: ``path`` if given, else from an installed ``lpips`` package."""
    if path is not None:
        return Path(path) if Path(path).is_file() else None
    import importlib.util

    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        return None
    # Located without importing lpips: its __init__ imports torchvision, which we lack.
    for root in spec.submodule_search_locations:
        candidate = Path(root) / "weights" / "v0.1" / "vgg.pth"
        if candidate.is_file():
            return candidate
    return None


def load_lpips_vgg(vgg16_weights: str | os.PathLike | None = None, heads: str | os.PathLike | None = None,
                   device: str | torch.device = "cpu") -> LPIPSVGG | None:
    """LPIPS-VGG ready to use, or ``None`` when the weights are not on disk.

    ``None`` means "report LPIPS as unavailable": we never fall back to random weights,
    which would give a number that looks real and is not.
    """
    trunk_path = find_vgg16_weights(vgg16_weights)
    heads_path = find_lpips_heads(heads)
    if trunk_path is None or heads_path is None:
        return None
    model = LPIPSVGG()
    model.load_weights(torch.load(trunk_path, map_location="cpu", weights_only=True),
                       torch.load(heads_path, map_location="cpu", weights_only=True))
    return model.to(device)


def image_metrics(pred: Tensor, gt: Tensor, mask: Tensor | None = None,
                  lpips_model: LPIPSVGG | None = None) -> dict[str, Tensor | None]:
    """PSNR, SSIM and LPIPS per image for ``(B, 3, H, W)`` pairs: ``{"psnr": (B,), "ssim": (B,), "lpips": ...}``.

    ``lpips`` is ``None`` ("unavailable") without a model, and also with a ``mask``: LPIPS
    has no valid-pixel form, and PVSM reports only PSNR(M) and SSIM over valid pixels.
    """
    out: dict[str, Tensor | None] = {"psnr": psnr(pred, gt, mask), "ssim": ssim(pred, gt, mask), "lpips": None}
    if lpips_model is not None and mask is None:
        with torch.no_grad():
            out["lpips"] = lpips_model(pred.clamp(0, 1).float(), gt.clamp(0, 1).float())
    return out


def sharpness_ratio(pred: Tensor, gt: Tensor) -> Tensor:
    """Blur as a number: variance of the Laplacian of the render over that of the
    ground truth, per image of ``(B, 3, H, W)`` pairs in [0, 1], on luma. 1 is as sharp as the
    photo, below 1 blurrier, above 1 noisier or over-sharpened. LPIPS would need VGG weights this
    project cannot ship; the ratio needs none. Borders (2 px) are left out so the padding does
    not count as detail.
    """
    from kornia.filters import laplacian

    weights = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64, device=pred.device).view(1, 3, 1, 1)

    def variance(image: Tensor) -> Tensor:
        luma = (image.double().clamp(0, 1) * weights).sum(1, keepdim=True)
        lap = laplacian(luma, kernel_size=3, normalized=False)[..., 2:-2, 2:-2]
        return lap.flatten(1).var(dim=1)

    return variance(pred) / variance(gt).clamp_min(1e-12)


# ----------------------------------------------------------------------------------------------
# Edge precision / recall

EDGE_BLUR_SIGMA = 1.0    # Gaussian pre-blur of the luminance, pixels
EDGE_PERCENTILE = 90.0   # the high threshold: this percentile of the photo's gradient magnitude ...
EDGE_MIN_STEP = 0.04     # ... but at least the peak gradient of a step of this height (of the [0, 1] range)
EDGE_LOW_RATIO = 0.4     # the low (hysteresis) threshold as a share of the high one (Canny's 2:1 to 3:1)
_LUMA = np.array([0.299, 0.587, 0.114])


def _luma_gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sobel x/y gradients ``(H, W)`` int16 of a ``(3, H, W)`` image in [0, 1]: Rec. 601 luminance on a
    0-255 scale, Gaussian blur of sigma ``EDGE_BLUR_SIGMA``, 3x3 Sobel, rounded (the form ``cv2.Canny``
    takes gradients in). Borders are mirrored (``BORDER_REFLECT_101``) so they add no edge."""
    import cv2

    luma = np.tensordot(_LUMA, np.clip(image, 0.0, 1.0), axes=1) * 255.0
    blurred = cv2.GaussianBlur(luma.astype(np.float32), (0, 0), EDGE_BLUR_SIGMA,
                               borderType=cv2.BORDER_REFLECT_101)
    dx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    dy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    return np.rint(dx).astype(np.int16), np.rint(dy).astype(np.int16)


def _magnitude(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    return np.sqrt(dx.astype(np.float64) ** 2 + dy.astype(np.float64) ** 2)


@cache
def _min_high_threshold() -> float:
    """The peak gradient magnitude of a step of height ``EDGE_MIN_STEP``, through the same blur and Sobel."""
    step = np.zeros((3, 16, 16))
    step[..., 8:] = EDGE_MIN_STEP
    return float(_magnitude(*_luma_gradients(step)).max())


def _photo_threshold(gt: np.ndarray) -> float:
    return max(float(np.percentile(_magnitude(*_luma_gradients(gt)), EDGE_PERCENTILE)), _min_high_threshold())


def _canny(image: np.ndarray, high: float) -> np.ndarray:
    """Canny edges (bool ``(H, W)``) of a ``(3, H, W)`` image: a pixel seeds an edge when its gradient
    magnitude is >= ``high`` and extends one when >= ``EDGE_LOW_RATIO * high``."""
    import cv2

    def squared_at_least(value: float) -> float:
        # cv2.Canny (L2) keeps a pixel when dx² + dy² > floor(threshold²), an integer comparison:
        # this threshold makes that "dx² + dy² >= value²", so a photo whose strongest gradients tie
        # at its percentile (a checkerboard) still has edges.
        return float(np.sqrt(max(np.ceil(value * value) - 0.5, 0.0)))

    dx, dy = _luma_gradients(image)
    edges = cv2.Canny(dx, dy, squared_at_least(EDGE_LOW_RATIO * high), squared_at_least(high), L2gradient=True)
    return edges > 0


def _flat_images(x: Tensor, name: str) -> np.ndarray:
    if x.dim() < 3 or x.shape[-3] != 3:
        raise ValueError(f"{name} must be (..., 3, H, W), got {tuple(x.shape)}")
    return x.detach().to("cpu", torch.float64).reshape(-1, *x.shape[-3:]).numpy()


def edge_threshold(gt: Tensor) -> Tensor:
    """The high Canny threshold per photo: ``(..., 3, H, W) -> (...)`` float64, in Sobel units on the
    0-255 luminance after the blur (a sharp 0-to-1 step peaks near 654).

    It is the ``EDGE_PERCENTILE`` (90th) percentile of the photo's gradient magnitude, so the
    strongest tenth of the photo's gradients seed edges whatever its contrast or exposure, and at
    least the peak of a step of ``EDGE_MIN_STEP`` (4 % of the range), so a flat or nearly flat photo
    has no edges made of noise.
    """
    flat = _flat_images(gt, "gt")
    return torch.tensor([_photo_threshold(g) for g in flat], dtype=torch.float64).reshape(gt.shape[:-3])


def canny_edges(image: Tensor, reference: Tensor) -> Tensor:
    """Canny edges of ``image`` at the thresholds of ``reference`` (:func:`edge_threshold`; low =
    ``EDGE_LOW_RATIO`` x high): ``(..., 3, H, W) x2 -> (..., H, W)`` bool."""
    if image.shape != reference.shape:
        raise ValueError(f"edges need equal shapes, got {tuple(image.shape)} and {tuple(reference.shape)}")
    images, refs = _flat_images(image, "image"), _flat_images(reference, "reference")
    maps = [_canny(x, _photo_threshold(r)) for x, r in zip(images, refs, strict=True)]
    return torch.from_numpy(np.stack(maps)).reshape(*image.shape[:-3], *image.shape[-2:])


def _share_matched(edges: np.ndarray, others: np.ndarray, tolerance: int) -> float:
    """Share of the ``edges`` pixels with an ``others`` pixel within ``tolerance`` px (Euclidean)."""
    import cv2

    if not edges.any():
        return math.nan
    if not others.any():
        return 0.0
    # distance of every pixel to the nearest ``others`` pixel (exact L2 with the precise mask)
    distance = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return float((distance[edges] <= tolerance).mean())


def edge_scores(pred: Tensor, gt: Tensor, tolerance: int = 2) -> tuple[Tensor, Tensor]:
    """Edge precision and recall per image: ``(..., 3, H, W) x2`` in [0, 1] -> ``((...), (...))`` float64.

    Both images' edges are Canny's (OpenCV, L2 gradient) on the Rec. 601 luminance (0-255) after a
    Gaussian blur of sigma 1, at the *photo's* thresholds (:func:`edge_threshold`): high = the 90th
    percentile of the photo's gradient magnitude (at least a 4 % step's), low = 0.4 x high. The render
    is thus judged by the photo's standard: a blurred render's weakened gradients fall below it
    instead of being rescaled to pass.

    - precision: the share of render edge pixels with a photo edge pixel within ``tolerance`` px
      (Euclidean); doubled or swirling edges lower it. NaN when the render has no edge (0 / 0: an
      empty render is not "precise"; its failure shows in recall). 0 when the render has edges and
      the photo none.
    - recall: the share of photo edge pixels with a render edge pixel within ``tolerance`` px; blur
      lowers it. NaN when the photo has no edge (a flat photo), 0 when only the render has none.

    Both lie in [0, 1] or are NaN. Computed on the CPU, image by image; returned on ``pred``'s device.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"edge_scores needs equal shapes, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0 pixels, got {tolerance}")
    preds, gts = _flat_images(pred, "pred"), _flat_images(gt, "gt")
    precision, recall = [], []
    for p, g in zip(preds, gts, strict=True):
        high = _photo_threshold(g)
        render_edges, photo_edges = _canny(p, high), _canny(g, high)
        precision.append(_share_matched(render_edges, photo_edges, tolerance))
        recall.append(_share_matched(photo_edges, render_edges, tolerance))

    def as_tensor(values: list[float]) -> Tensor:
        return torch.tensor(values, dtype=torch.float64, device=pred.device).reshape(pred.shape[:-3])

    return as_tensor(precision), as_tensor(recall)
