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

All functions take ``(..., 3, H, W)`` tensors in [0, 1] and return one value per image ``(...)``.
"""

from __future__ import annotations

import os
from pathlib import Path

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
    """Blur as a number (issue #17): variance of the Laplacian of the render over that of the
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
