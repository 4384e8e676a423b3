"""Training loss (eq. 4): ``L1 + 0.05 * L_perc``, plus optional GT inverse-depth supervision.

``L_perc`` is LPIPS-VGG (as the anchors train it) when torchvision's ImageNet VGG16 weights
(``vgg16-397923af.pth``) are on disk: given as ``vgg16_weights`` (``--vgg16-weights PATH``) or
found in the torch hub cache. The VGG16 trunk is ``pipelines.evaluation.metrics``' plain-torch copy of
torchvision's ``vgg16().features`` (torchvision cannot be installed beside our torch), so that
file's state dict loads as is. LPIPS' linear heads come from an installed ``lpips`` package or
``lpips_heads``; without them every channel weighs 1 (LPIPS' ``lpips=False`` variant).

Without VGG16 weights the perceptual term falls back to an SSIM loss
(``kornia.losses.ssim_loss``, 11-px window) and says so once in the log: a randomly initialised
VGG would give a loss that looks perceptual and is not.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import kornia
import torch
from torch import Tensor, nn

from pipelines.evaluation.metrics import LPIPSVGG, find_lpips_heads, find_vgg16_weights
from pointweave.errors import CheckpointError

__all__ = ["LossConfig", "PerceptualLoss", "NVSLoss", "inverse_depth_l1", "point_depth_l1", "gradient_l1",
           "PERCEPTUAL_KINDS"]

log = logging.getLogger(__name__)
PERCEPTUAL_KINDS = ("lpips_vgg", "vgg_uniform", "ssim")
_LOGGED: set[str] = set()


def _log_once(message: str) -> None:
    if message not in _LOGGED:
        _LOGGED.add(message)
        log.warning(message)


@dataclass
class LossConfig:
    """Weights of the loss terms and where the VGG16 weights are (paper: perceptual 0.05)."""

    perceptual_weight: float = 0.05
    depth_weight: float = 0.0           # L1 on inverse depth vs GT (procedural data has GT)
    context_depth_weight: float = 0.0   # the same on the context views' predicted depth
    point_depth_weight: float = 0.0     # relative, capped, at the SfM points of real items (point_depth_l1)
    gradient_weight: float = 0.0        # L1 between Sobel gradients of render and photo (a sharpness term)
    vgg16_weights: str | None = None    # torchvision's vgg16-397923af.pth; default: torch hub cache
    lpips_heads: str | None = None      # lpips' weights/v0.1/vgg.pth; default: installed lpips
    ssim_window: int = 11


class PerceptualLoss(nn.Module):
    """``forward(pred, gt)`` on ``(N, 3, H, W)`` in [0, 1] -> scalar; ``kind`` says which loss runs."""

    def __init__(self, vgg16_weights: str | os.PathLike | None = None, lpips_heads: str | os.PathLike | None = None,
                 ssim_window: int = 11) -> None:
        super().__init__()
        self.ssim_window = ssim_window
        self.vgg: LPIPSVGG | None = None
        trunk_path = find_vgg16_weights(vgg16_weights)
        if vgg16_weights is not None and trunk_path is None:
            _log_once(f"{vgg16_weights}: VGG16 weights not found")
        if trunk_path is None:
            self.kind = "ssim"
            _log_once("perceptual loss: no VGG16 ImageNet weights (vgg16-397923af.pth; pass --vgg16-weights or put "
                      "it in the torch hub cache), using an SSIM loss instead")
            return
        vgg = LPIPSVGG()
        heads_path = find_lpips_heads(lpips_heads)
        if heads_path is not None:
            heads = torch.load(heads_path, map_location="cpu", weights_only=True)
            self.kind = "lpips_vgg"
        else:
            heads = {f"lin{k}.model.1.weight": torch.ones_like(h) for k, h in enumerate(vgg.heads)}
            self.kind = "vgg_uniform"
            _log_once("perceptual loss: no LPIPS linear heads found, weighting all VGG channels equally")
        try:
            vgg.load_weights(torch.load(trunk_path, map_location="cpu", weights_only=True), heads)
        except (RuntimeError, KeyError, AttributeError) as err:
            raise CheckpointError(f"{trunk_path}: not torchvision's VGG16 state dict (features.N.weight/bias) "
                                  f"({str(err).splitlines()[0]}); pass the original vgg16-397923af.pth") from None
        self.vgg = vgg
        self.source = str(trunk_path)

    def forward(self, pred: Tensor, gt: Tensor) -> Tensor:
        if self.vgg is None:
            return kornia.losses.ssim_loss(pred, gt, window_size=self.ssim_window, reduction="mean")
        self.vgg.eval()  # the trunk is frozen and stays in eval mode inside a training model
        return self.vgg(pred, gt).mean()


def inverse_depth_l1(pred_depth: Tensor, gt_depth: Tensor, eps: float = 1e-6) -> Tensor:
    """Mean ``|1/pred - 1/gt|`` over pixels with known GT (``gt > 0``); ``(..., H, W)`` -> scalar.

    Inverse depth keeps far surfaces and backdrops from dominating and is bounded near the camera.
    Returns 0 (with a graph) when no pixel has GT.
    """
    valid = gt_depth > 0
    if not bool(valid.any()):
        return pred_depth.sum() * 0.0
    inv_pred = 1.0 / pred_depth[valid].clamp(min=eps)
    inv_gt = 1.0 / gt_depth[valid]
    return (inv_pred - inv_gt).abs().mean()


def point_depth_l1(pred_depth: Tensor, point_depth: Tensor, cap: float = 0.2, eps: float = 1e-6) -> Tensor:
    """Mean relative inverse-depth error ``min(|1/pred - 1/gt| · gt, cap)`` over the points (``gt > 0``).

    SfM tracks include mis-triangulated points: an error above ``cap`` (20 % by default) counts as an
    outlier, a constant without gradient, so a few wild points cannot pull the depth. Relative, so the
    weight means the same in every scene. Returns 0 (with a graph) when there are no points.
    """
    valid = point_depth > 0
    if not bool(valid.any()):
        return pred_depth.sum() * 0.0
    gt = point_depth[valid]
    rel = (1.0 / pred_depth[valid].clamp(min=eps) - 1.0 / gt).abs() * gt
    return rel.clamp(max=cap).mean()


def gradient_l1(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean |∇pred − ∇gt| of normalized Sobel gradients, ``(N, 3, H, W)`` each.

    L1 on pixels is satisfied by a blurred mean where the target's detail is uncertain; matching the
    gradients too penalises the missing edges directly, with no pretrained network.
    """
    grad_pred = kornia.filters.spatial_gradient(pred, mode="sobel", normalized=True)
    grad_gt = kornia.filters.spatial_gradient(gt, mode="sobel", normalized=True)
    return (grad_pred - grad_gt).abs().mean()


class NVSLoss(nn.Module):
    """The trainer's ``loss_fn(render_output, batch) -> (loss, parts)`` (eq. 4 + optional depth).

    ``render_output.image`` ``(B, T, 3, H, W)`` against ``batch.target_images``; ``.depth``
    ``(B, T, H, W)`` against ``batch.target_depth``; with ``context_depth_weight`` the PointSet's
    ``depths`` ``(B, V, H, W)`` against ``batch.context_depth``, and with ``point_depth_weight`` against
    ``batch.context_points`` (real items' SfM points, :func:`point_depth_l1`, averaged over the points alone:
    a few hundred a view would vanish in a mean with the procedural items' dense maps). ``render_output`` may
    also be the ``(PointSet, RenderOutput)`` pair, or carry its PointSet as ``.points``.
    """

    def __init__(self, cfg: LossConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or LossConfig()
        self.perceptual = (PerceptualLoss(self.cfg.vgg16_weights, self.cfg.lpips_heads, self.cfg.ssim_window)
                           if self.cfg.perceptual_weight > 0 else None)

    def forward(self, out: Any, batch: Any) -> tuple[Tensor, dict[str, float]]:
        points = getattr(out, "points", None)
        if isinstance(out, tuple):  # the model's forward may return (PointSet, RenderOutput)
            points, out = out
        pred, gt = out.image, batch.target_images
        l1 = (pred - gt).abs().mean()
        loss = l1
        parts = {"l1": float(l1.detach())}
        if self.perceptual is not None:
            perc = self.perceptual(pred.flatten(0, 1).clamp(0, 1), gt.flatten(0, 1))
            loss = loss + self.cfg.perceptual_weight * perc
            parts[f"perceptual_{self.perceptual.kind}"] = float(perc.detach())
        if self.cfg.gradient_weight > 0:
            grad = gradient_l1(pred.flatten(0, 1), gt.flatten(0, 1))
            loss = loss + self.cfg.gradient_weight * grad
            parts["gradient_l1"] = float(grad.detach())
        if self.cfg.depth_weight > 0 and getattr(batch, "target_depth", None) is not None:
            depth = inverse_depth_l1(out.depth, batch.target_depth)
            loss = loss + self.cfg.depth_weight * depth
            parts["inv_depth_l1"] = float(depth.detach())
        context_pred = None if points is None else points.depths
        if (self.cfg.context_depth_weight > 0 and context_pred is not None
                and getattr(batch, "context_depth", None) is not None):
            ctx = inverse_depth_l1(context_pred, batch.context_depth)
            loss = loss + self.cfg.context_depth_weight * ctx
            parts["context_inv_depth_l1"] = float(ctx.detach())
        point_depth = getattr(batch, "context_points", None)
        if self.cfg.point_depth_weight > 0 and context_pred is not None and point_depth is not None:
            pts = point_depth_l1(context_pred, point_depth)
            loss = loss + self.cfg.point_depth_weight * pts
            parts["point_inv_depth_l1"] = float(pts.detach())
        return loss, parts
