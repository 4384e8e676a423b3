"""What the procedural generator draws from (:class:`ProceduralConfig`) and what it gives (:class:`Sample`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from .photometric import PhotometricConfig

__all__ = ["Regime", "REGIMES", "ProceduralConfig", "Sample"]

#: A capture regime (see :mod:`synth.scenes`).
Regime = Literal["walk", "orbit", "turntable", "forward"]
REGIMES: tuple[Regime, ...] = ("walk", "orbit", "turntable", "forward")


@dataclass
class ProceduralConfig:
    """What the generator draws from. Sizes are ``(H, W)`` pixels; angles in degrees."""

    size: tuple[int, int] = (64, 64)
    """``(H, W)`` of every view."""
    num_context: int = 2
    """Context views per sample."""
    num_target: int = 1
    """Target views per sample."""
    regime_weights: dict[Regime, float] = field(
        default_factory=lambda: {"walk": 0.35, "orbit": 0.25, "turntable": 0.15, "forward": 0.25})
    """How often each capture regime is drawn (need not sum to 1)."""
    fov_range_deg: tuple[float, float] = (10.0, 100.0)
    """Horizontal field of view, drawn log-uniformly."""
    principal_jitter: float = 0.03
    """Principal point offset, a fraction of the size."""
    walk_baseline_m: tuple[float, float] = (0.1, 1.6)
    """Context gap of a walk (rooms are 3-10 m)."""
    orbit_span_deg: tuple[float, float] = (3.0, 70.0)
    """Ring angle between the first and last context view."""
    forward_baseline: tuple[float, float] = (0.02, 0.15)
    """Sweep of a forward capture, a fraction of the distance to the far wall."""
    target_extrapolation: float = 0.0
    """Targets beyond the context span (path units)."""
    world_scale: tuple[float, float] = (0.3, 3.0)
    """Log-uniform similarity scale of each sample."""
    supersample: int = 2
    """Rays per pixel side (anti-aliasing)."""
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    """Per-view camera effects."""
    specular_probability: float = 0.35
    """Chance that a material is specular."""
    texture_seed: int = 0
    """Seed of the texture bank."""

    def __post_init__(self) -> None:
        unknown = set(self.regime_weights) - set(REGIMES)
        if unknown:
            raise ValueError(f"unknown regimes {sorted(unknown)}; choose from {REGIMES}")
        if sum(self.regime_weights.values()) <= 0:
            raise ValueError("regime_weights must have a positive total")
        if self.num_context < 1 or self.num_target < 0:
            raise ValueError("need num_context >= 1 and num_target >= 0")
        lo, hi = self.fov_range_deg
        if not 1.0 <= lo <= hi < 170.0:
            raise ValueError(f"fov_range_deg must satisfy 1 <= lo <= hi < 170, got {self.fov_range_deg}")


@dataclass
class Sample:
    """Views of one scene in capture order.

    Attributes:
        images: ``(N, 3, H, W)`` float32 RGB in [0, 1] (8-bit values, like photos).
        depth: ``(N, H, W)`` float32 z-depth; 0 where a ray sees no surface (a backdrop).
        K: ``(N, 3, 3)`` float32 pixel intrinsics.
        w2c: ``(N, 4, 4)`` float64 OpenCV world-to-camera.
        near, far: ``(N,)`` float32 per-view depth bounds (bracket every valid depth).
        context_idx, target_idx: view indices (context first-to-last spans the gap).
        regime: one of :data:`REGIMES`.
        seed: the seed it was made from.
    """

    images: Tensor
    depth: Tensor
    K: Tensor
    w2c: Tensor
    near: Tensor
    far: Tensor
    context_idx: list[int]
    target_idx: list[int]
    regime: Regime
    seed: int = -1

    def to_dict(self) -> dict:
        """Tensors and plain types only, for ``torch.save`` / ``torch.load(weights_only=True)``;
        images are stored as uint8 (lossless: they hold 8-bit values)."""
        return {"images_u8": (self.images * 255).round().to(torch.uint8), "depth": self.depth, "K": self.K,
                "w2c": self.w2c, "near": self.near, "far": self.far, "context_idx": list(self.context_idx),
                "target_idx": list(self.target_idx), "regime": self.regime, "seed": int(self.seed)}

    @classmethod
    def from_dict(cls, data: dict) -> Sample:
        return cls(data["images_u8"].float() / 255, data["depth"], data["K"], data["w2c"], data["near"],
                   data["far"], list(data["context_idx"]), list(data["target_idx"]), data["regime"],
                   int(data["seed"]))
