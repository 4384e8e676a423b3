"""§3.1 backbone: a DepthSplat-style multi-view depth network, learned from scratch.

DepthSplat's ``MultiViewUniMatch`` without the pretrained monocular ViT:

1. a UniMatch CNN gives features at 1/2 and 1/4 resolution (:mod:`.backbone_cnn`);
2. a multi-view transformer (Swin-style windows, self-attention then cross-attention to the
   other views, shifted windows on odd layers) refines the 1/4 features (:mod:`.backbone_transformer`);
3. a plane-sweep cost volume (:mod:`.cost_volume`) over D candidates uniform in log depth (ReSplat) or inverse
   depth (DepthSplat) between each view's own near and far: the correlation of a view's
   features with each other view's features warped at every candidate depth, averaged over
   the other views (for V > 3 only the ``local_mv_match`` = 2 nearest cameras);
4. a 2D U-Net regressor (attention across the views at its lowest level) and a head give a
   softmax over D (``match_prob``) and the soft-argmax depth (:mod:`.depth_regressor`);
5. a DPT-style upsampler predicts a residual to full-resolution depth (:mod:`.depth_regressor`);
6. a small head gives each stride-4 cell its point feature q_j ∈ R^C.

Depths are handled through τ ∈ [0, 1], the candidate coordinate (:mod:`.cost_volume`).

Shapes: B batch, V views, F feature channels, D candidates, (h, w) = (H/4, W/4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..cameras import Cameras, pixel_grid
from ..presets import BackboneConfig
from .backbone_cnn import CNNEncoder
from .backbone_transformer import MultiViewTransformer
from .cost_volume import depth_from_tau, neighbor_views, plane_sweep_correlation, tau_from_depth
from .depth_regressor import DepthUpsampler, RegressorUNet, groups_for

__all__ = ["DepthBackbone", "BackboneOutput", "depth_from_tau", "tau_from_depth", "neighbor_views"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- the backbone
@dataclass
class BackboneOutput:
    """What the backbone gives the point lifting.

    Attributes:
        depth: ``(B, V, H, W)`` full-resolution z-depth.
        tau: ``(B, V, H, W)`` the same as candidate coordinate τ ∈ [0, 1].
        coarse_depth: ``(B, V, h, w)`` soft-argmax depth at 1/4 resolution.
        match_prob: ``(B, V, D, h, w)`` softmax over the D candidates.
        confidence: ``(B, V, h, w)`` ``max_D match_prob``.
        point_features: ``(B, V, C, h, w)`` q_j for every stride-4 cell.
        tau_points: ``(B, V, h, w)`` τ of the full-resolution depth at the stride-4 cell centres.
    """

    depth: Tensor
    tau: Tensor
    coarse_depth: Tensor
    match_prob: Tensor
    confidence: Tensor
    point_features: Tensor
    tau_points: Tensor


class DepthBackbone(nn.Module):
    """Multi-view depth + per-point features q_j (§3.1)."""

    def __init__(self, cfg: BackboneConfig, point_dim: int, stride: int):
        super().__init__()
        if stride != 4:
            raise ValueError(f"the backbone works at 1/4 resolution; stride must be 4, got {stride}")
        self.cfg = cfg
        self.stride = stride
        Fc = cfg.feature_channels
        c0, c1, c2 = cfg.cnn_channels
        self.cnn = CNNEncoder(cfg.cnn_channels, Fc)
        self.transformer = MultiViewTransformer(Fc, cfg.transformer_layers, cfg.attn_splits, cfg.ffn_expansion)
        D, ch = cfg.num_depth_candidates, cfg.regressor_channels
        reg_in = D + 2 * Fc
        self.regressor_in = nn.Sequential(nn.Conv2d(reg_in, ch, 3, padding=1, bias=False),
                                          nn.GroupNorm(groups_for(ch), ch), nn.GELU())
        self.regressor_residual = nn.Conv2d(reg_in, ch, 1)
        self.unet = RegressorUNet(ch, cfg.regressor_levels)
        self.regressor_out = nn.Conv2d(ch, ch, 3, padding=1)
        self.depth_head = nn.Sequential(nn.Conv2d(ch, 2 * ch, 3, padding=1, padding_mode="replicate"), nn.GELU(),
                                        nn.Conv2d(2 * ch, D, 3, padding=1, padding_mode="replicate"))
        self.upsampler = DepthUpsampler(Fc + ch, c1, cfg.upsampler_channels)
        # q_j head: [mv features, regressor features, 4x4 pixels, τ, confidence] -> C
        hid = cfg.point_feature_hidden
        q_in = Fc + ch + 3 * stride * stride + 2
        self.point_head = nn.Sequential(nn.Conv2d(q_in, hid, 3, padding=1), nn.GELU(),
                                        nn.Conv2d(hid, point_dim, 3, padding=1))
        if cfg.sparse_depth_input:
            self.sparse_features = nn.Conv2d(D + 1, ch, 3, padding=1)
            self.sparse_logits = nn.Conv2d(D + 1, D, 3, padding=1)
            for conv in (self.sparse_features, self.sparse_logits):
                nn.init.zeros_(conv.weight)
                nn.init.zeros_(conv.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def sparse_prior(self, sparse_depth: Tensor | None, near: Tensor, far: Tensor, shape: tuple[int, ...]) -> Tensor:
        """``(B·V, D + 1, h, w)``: per stride-4 cell a Gaussian over the D candidates (σ = one
        candidate) at the τ of the nearest sparse point in the cell, and the cell's presence mask;
        all zero without points. ``sparse_depth`` ``(B, V, H, W)`` (0 = none) or None."""
        B, V, H, W = shape
        s, D = self.stride, self.cfg.num_depth_candidates
        h, w = H // s, W // s
        if sparse_depth is None:
            return torch.zeros(B * V, D + 1, h, w, device=near.device)
        z = sparse_depth.reshape(B * V, 1, H, W).float()
        present = torch.isfinite(z) & (z > 0)
        inverse = torch.where(present, 1.0 / z.clamp_min(1e-30), torch.zeros_like(z))
        nearest = F.max_pool2d(inverse, s)  # the cell's largest inverse depth is its nearest point
        mask = (nearest > 0).float()
        tau = tau_from_depth(1.0 / nearest.clamp_min(1e-30), near.reshape(B * V, 1, 1, 1),
                             far.reshape(B * V, 1, 1, 1), self.cfg.depth_sampling).clamp(0.0, 1.0)
        k = torch.arange(D, device=z.device, dtype=torch.float32).view(1, D, 1, 1)
        prior = torch.exp(-0.5 * (tau * (D - 1) - k) ** 2) * mask
        return torch.cat([prior, mask], dim=1)

    def forward(self, images: Tensor, cameras: Cameras, near: Tensor, far: Tensor,
                sparse_depth: Tensor | None = None) -> BackboneOutput:
        """images ``(B, V, 3, H, W)`` in [0, 1], cameras ``(B, V)``, near/far ``(B, V)``;
        ``sparse_depth`` ``(B, V, H, W)`` (0 = no point), used when the config takes it."""
        B, V, _, H, W = images.shape
        s = self.stride
        h, w = H // s, W // s
        cfg = self.cfg
        x = ((images.reshape(B * V, 3, H, W) - self.mean) / self.std)
        half, quarter = self.cnn(x)  # (BV, c1, H/2, W/2), (BV, F, h, w)
        Fc = quarter.shape[1]
        neighbors = neighbor_views(cameras, cfg.local_mv_match)
        mv = self.transformer(quarter.reshape(B, V, Fc, h, w), neighbors)  # (B, V, F, h, w)

        # plane sweep over D candidates between each view's own near and far
        D = cfg.num_depth_candidates
        tau_k = torch.linspace(0.0, 1.0, D, device=images.device, dtype=torch.float32)  # (D,)
        cand = depth_from_tau(tau_k.view(1, 1, D), near[..., None], far[..., None], cfg.depth_sampling)
        cams4 = cameras.resized(h, w)
        cost = plane_sweep_correlation(mv, cams4, neighbors, cand)  # (B, V, D, h, w)

        reg_in = torch.cat([cost.reshape(B * V, D, h, w).to(mv.dtype), quarter, mv.reshape(B * V, Fc, h, w)], 1)
        feat = self.regressor_in(reg_in)
        prior = self.sparse_prior(sparse_depth, near, far, (B, V, H, W)) if cfg.sparse_depth_input else None
        if prior is not None:
            feat = feat + self.sparse_features(prior.to(feat.dtype))
        feat = self.regressor_out(self.unet(feat, V)) + self.regressor_residual(reg_in)
        logits = self.depth_head(feat).float()
        if prior is not None:
            logits = logits + self.sparse_logits(prior.to(feat.dtype)).float()
        match_prob = torch.softmax(logits, dim=1)  # (BV, D, h, w)
        tau4 = (match_prob * tau_k.view(1, D, 1, 1)).sum(1, keepdim=True)  # soft-argmax in τ
        conf = match_prob.max(dim=1, keepdim=True).values

        tau_full = self.upsampler(tau4, torch.cat([mv.reshape(B * V, Fc, h, w), feat], 1), half,
                                  x)  # (BV, 1, H, W)
        # τ of the full-resolution depth at the stride-4 cell centres (bilinear)
        centres = pixel_grid(H, W, stride=s, device=images.device, dtype=torch.float32)
        g = torch.stack([2 * centres[..., 0] / W - 1, 2 * centres[..., 1] / H - 1], dim=-1)
        tau_pts = F.grid_sample(tau_full, g.expand(B * V, h, w, 2), mode="bilinear", align_corners=False)

        patches = F.pixel_unshuffle(x, s)  # (BV, 3 s², h, w)
        q_in = torch.cat([mv.reshape(B * V, Fc, h, w), feat, patches.to(feat.dtype), tau_pts.to(feat.dtype),
                          conf.to(feat.dtype)], dim=1)
        q = self.point_head(q_in)  # (BV, C, h, w)

        nf = (near.reshape(B, V, 1, 1), far.reshape(B, V, 1, 1))
        depth = depth_from_tau(tau_full.reshape(B, V, H, W), *nf, cfg.depth_sampling)
        coarse = depth_from_tau(tau4.reshape(B, V, h, w), *nf, cfg.depth_sampling)
        return BackboneOutput(
            depth=depth,
            tau=tau_full.reshape(B, V, H, W),
            coarse_depth=coarse,
            match_prob=match_prob.reshape(B, V, D, h, w),
            confidence=conf.reshape(B, V, h, w),
            point_features=q.reshape(B, V, -1, h, w),
            tau_points=tau_pts.reshape(B, V, h, w),
        )
