"""``pointweave info --preset NAME``: a preset's sizes and parameter counts (here, not in ``presets``, because
counting needs the model, and the preset registry must not import it)."""

from __future__ import annotations

import torch

from ..presets import get_preset, preset_budget
from .pointweave import PointWeave

__all__ = ["describe_preset"]


def describe_preset(name: str) -> str:
    """Parameter counts per part of preset ``name`` (built on the meta device: no memory, no time)."""
    cfg = get_preset(name)
    with torch.device("meta"):
        model = PointWeave(cfg)
    counts = model.parameter_counts()
    lines = [f"preset {name}: C={cfg.point_dim} R={cfg.rank} K={cfg.knn_k} stride={cfg.stride} "
             f"D={cfg.backbone.num_depth_candidates} ({cfg.backbone.depth_sampling} depth) "
             f"decoder width={cfg.decoder.width} point budget={preset_budget(name).describe()}"]
    for part, n in counts.items():
        lines.append(f"  {part:<12} {n:>12,d}  ({n / 1e6:.2f} M)")
    return "\n".join(lines)
