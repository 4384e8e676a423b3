"""Named presets and their render defaults: ``paper`` (the paper's sizes); ``cpu``, ``cpu-deep`` and
``cpu-sparse`` (trainable on 2 CPU cores).

A preset is a frozen :class:`~pointweave.config.ModelConfig` whose defaults are the paper's values
(§3, §4 "Implementation details"). ``get_preset(name)`` returns it (variants:
:func:`dataclasses.replace`); ``default_options(cfg)`` the :class:`~pointweave.options.RenderOptions`
its model renders with unless told otherwise. ``pointweave info --preset NAME`` prints
:func:`pointweave.model.describe_preset`. This registry imports the config and the options, never the
model.

Why the ``cpu`` widths are what they are (measured on this project's 2-core CPU, torch 2.13,
see the numbers in ``benchmarks/bench_model.py`` and the docstring of :data:`CPU`): the
paper's C = 32, R = 8, K = 20 and stride 4 are kept, so the point interface and the
ray-to-point attention are the paper's exactly; only the backbone and the decoder get narrower.
"""

from __future__ import annotations

import dataclasses

from .config import AttentionConfig, BackboneConfig, DecoderConfig, ModelConfig
from .errors import PointWeaveError
from .options import PointBudget, RenderOptions

__all__ = [
    "BackboneConfig",
    "AttentionConfig",
    "DecoderConfig",
    "PointBudget",
    "ModelConfig",
    "PRESETS",
    "POINT_BUDGETS",
    "DEFAULT_REFINE",
    "DEFAULT_AGREEMENT",
    "get_preset",
    "preset_budget",
    "default_options",
    "preset_names",
]


#: Each preset's default point budget (what ``RenderOptions(point_budget=None)`` resolves to).
#: ``paper`` keeps every point, as the paper does. ``cpu`` uses the adaptive stride, by measurement
#: (``benchmarks/bench_budget.py``; figures in docs/results.md): it keeps about half the points at the
#: same quality, where the merge keeps most (the weights' depths disagree across views) and plain
#: stride 8 loses detail. Render time hardly moves with M either way (its per-pixel work is set by
#: K); what the budget saves is the point set itself: memory, PLY size, the KNN build.
POINT_BUDGETS: dict[str, PointBudget] = {
    "paper": PointBudget(mode="off"),
    "cpu": PointBudget(mode="off", grid_step=2, detail_color=0.1),  # = budget.BUDGET_SETTINGS["adaptive"]
    "cpu-deep": PointBudget(mode="off", grid_step=2, detail_color=0.1),
    "cpu-sparse": PointBudget(mode="off", grid_step=2, detail_color=0.1),
}

#: The paper's model: C = 32, R = 8, K = 20, stride 4, DepthSplat-small-sized backbone
#: (UniMatch CNN 64/96/128 → 128, 6 transformer blocks with 2×2 windows, D = 128 candidates,
#: a 128-wide U-Net regressor, a 64-wide DPT-style upsampler), a 96-wide NAFNet decoder of
#: ≈ 15.2 M parameters (Table 6a). DepthSplat-small's monocular DINOv2 ViT-S is left out:
#: it is a pretrained prior, and without its weights it would be 21 M untrained parameters.
PAPER = ModelConfig()

#: Trainable on a 2-core CPU at 64–128 px. Same C, R, K and stride as the paper; the backbone
#: is the same design at a third to a half of the widths (CNN 32/48/64 → 64, 2 transformer
#: blocks, D = 32 log-depth candidates, as the prototype's 32 that worked, 48-wide regressor)
#: and the decoder a 32-wide, two-level NAFNet. See the module docstring for the measurements.
CPU = ModelConfig(
    name="cpu",
    backbone=BackboneConfig(
        cnn_channels=(32, 48, 64),
        feature_channels=64,
        transformer_layers=2,
        ffn_expansion=2,
        attn_splits=2,
        num_depth_candidates=32,
        depth_sampling="log",
        regressor_channels=48,
        regressor_levels=3,
        upsampler_channels=24,
        point_feature_hidden=64,
    ),
    decoder=DecoderConfig(width=32, enc_blocks=(1, 1), middle_blocks=2, dec_blocks=(1, 1)),
)

#: ``cpu`` with a decoder twice as deep (2 blocks per level, 4 in the middle): a capacity study.
#: Its extra NAFNet blocks start as identities (β = γ = 0), so
#: ``scripts/grow_decoder.py`` turns ``cpu`` weights into ``cpu-deep`` weights that render exactly the same,
#: and fine-tuning both for the same wall-clock time compares capacity, not initialisation.
CPU_DEEP = ModelConfig(
    name="cpu-deep",
    backbone=CPU.backbone,
    decoder=DecoderConfig(width=32, enc_blocks=(2, 2), middle_blocks=4, dec_blocks=(2, 2)),
)
# ``cpu`` whose backbone also reads the SfM points each context view observes
CPU_SPARSE = ModelConfig(
    name="cpu-sparse",
    backbone=dataclasses.replace(CPU.backbone, sparse_depth_input=True),
    decoder=CPU.decoder,
)
PRESETS: dict[str, ModelConfig] = {"paper": PAPER, "cpu": CPU, "cpu-deep": CPU_DEEP, "cpu-sparse": CPU_SPARSE}


def preset_names() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> ModelConfig:
    """Preset ``name`` (frozen: change it with ``dataclasses.replace``); :class:`PointWeaveError` naming the
    valid ones otherwise."""
    if name not in PRESETS:
        raise PointWeaveError(f"unknown model preset {name!r}; valid presets: {', '.join(preset_names())}")
    return PRESETS[name]


#: Per-scene geometry the commands encode with unless told otherwise (``--refine``, ``--agreement``;
#: :func:`~pointweave.pretrained.load_model`). ``RenderOptions()`` itself stays the feed-forward model.
DEFAULT_REFINE = "full"
DEFAULT_AGREEMENT: float | None = 0.1


def preset_budget(name: str) -> PointBudget:
    """The point budget a model of preset ``name`` encodes with by default (off for unknown names: every point)."""
    return POINT_BUDGETS.get(name, PointBudget())


def default_options(cfg: ModelConfig) -> RenderOptions:
    """The render options a model with config ``cfg`` uses by default, spelled out: its trained K, its preset's
    point budget, a fixed K (no adaptive K), retrieval on; the chunk stays None (it depends on the device,
    :data:`~pointweave.options.DEFAULT_CHUNK`). ``render(points, cams)`` and
    ``render(points, cams, default_options(cfg))`` give the same result."""
    return RenderOptions(K=cfg.knn_k, point_budget=preset_budget(cfg.name))
