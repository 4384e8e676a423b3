"""Typed model presets: ``paper`` (the paper's sizes) and ``cpu`` (trainable on 2 CPU cores).

A preset is a :class:`ModelConfig`, a tree of plain dataclasses whose defaults are the
paper's values (§3, §4 "Implementation details"). ``get_preset(name)`` returns a fresh copy
that callers may change with :func:`dataclasses.replace`; ``describe_preset(name)`` is what
``pointweave info --preset NAME`` prints.

Why the ``cpu`` widths are what they are (measured on this project's 2-core CPU, torch 2.13,
see the numbers in ``scripts/bench_model.py`` and the docstring of :data:`CPU`): the
paper's C = 32, R = 8, K = 20 and stride 4 are kept, so the point interface and the
ray-to-point attention are the paper's exactly; only the backbone and the decoder get narrower.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from typing import Literal

from .errors import PointWeaveError

__all__ = [
    "BackboneConfig",
    "AttentionConfig",
    "DecoderConfig",
    "PointBudget",
    "ModelConfig",
    "PRESETS",
    "POINT_BUDGETS",
    "get_preset",
    "describe_preset",
    "preset_names",
]


@dataclass
class BackboneConfig:
    """DepthSplat-style multi-view depth network (anchors.md §3), trained from scratch.

    Attributes:
        cnn_channels: widths of the UniMatch-style CNN stages (1/2, 1/2, 1/4 resolution).
        feature_channels: width F of the 1/4-resolution features fed to the transformer.
        transformer_layers: number of (self-attention, cross-attention + FFN) blocks.
        ffn_expansion: FFN hidden width as a multiple of 2F (DepthSplat: 4, i.e. 8F).
        attn_splits: windows per image side for the Swin-style window attention (1 = global).
        num_depth_candidates: D, plane-sweep candidates per view between its near and far.
        depth_sampling: ``"log"`` (ReSplat: uniform in log depth) or ``"inverse"``
            (DepthSplat: uniform in inverse depth).
        local_mv_match: for V > 3 each view matches only its nearest cameras (DepthSplat: 2).
        regressor_channels: width of the 2D U-Net cost-volume regressor.
        regressor_levels: resolution levels of that U-Net (attention across views at the lowest).
        upsampler_channels: width of the DPT-style upsampler to full-resolution depth.
        point_feature_hidden: hidden width of the head producing each point's feature q_j.
    """

    cnn_channels: tuple[int, int, int] = (64, 96, 128)
    feature_channels: int = 128
    transformer_layers: int = 6
    ffn_expansion: int = 4
    attn_splits: int = 2
    num_depth_candidates: int = 128
    depth_sampling: Literal["log", "inverse"] = "log"
    local_mv_match: int = 2
    regressor_channels: int = 128
    regressor_levels: int = 3
    upsampler_channels: int = 64
    point_feature_hidden: int = 128


@dataclass
class AttentionConfig:
    """Ray-to-point attention (§3.2) and the positional encoding γ.

    γ(x) = [x, sin(ω_k x), cos(ω_k x)] per coordinate with ω_k = π · 2^k for k in
    ``[min_log2, max_log2]``. The frame is the normalized one (LagerNVS: the context cameras
    lie within 1/1.35 ≈ 0.74 units of each other, depths are O(0.1 … 10)), so:

    * lengths in g = [x, y, t − t⁰] use k = −1 … 6: periods from 4 units (depth gaps across
      the scene) down to 1/64 ≈ 0.016 units; cos(ω x) ≈ 1 − ω²x²/2 then gives f_θ a quadratic
      bump of width ≈ 0.005 units, the footprint of a pixel at depth ≈ 1 for a 256-pixel image
      with a 50° field of view, and the identity term x carries anything beyond 4 units linearly;
    * the sideways offset x e_x + y e_y in h uses k = −1 … 4 (it only modulates appearance);
    * unit quantities (the ray direction d_i and the cosine n_jᵀd_i, all in [−1, 1]) use
      k = 0 … 3.
    """

    length_min_log2: int = -1
    length_max_log2: int = 6
    offset_min_log2: int = -1
    offset_max_log2: int = 4
    direction_min_log2: int = 0
    direction_max_log2: int = 3
    depth_eps: float = 1e-6  # points with target z-depth <= this are never candidates
    weight_eps: float = 1e-6  # ε in d̂ = Σ α t / (Σ α + ε)


@dataclass
class DecoderConfig:
    """φ_Z, φ_W (eq. 3) and the NAFNet-style U-Net decoder (anchors.md §7)."""

    width: int = 96
    enc_blocks: tuple[int, ...] = (1, 1, 2)
    middle_blocks: int = 2
    dec_blocks: tuple[int, ...] = (1, 1, 1)
    occlusion_clip: float = 5.0  # |log-depth difference| is clamped to this


@dataclass
class PointBudget:
    """The adaptive point budget applied at the end of ``encode`` (see :mod:`pointweave.model.budget`).

    Points are lifted from every context pixel on the stride-4 grid, so a surface seen by several
    views carries one copy per view, and cells whose depth match was unsure carry points of
    little use. The budget drops, in this order:

    * ``grid_step``: all but every ``grid_step``-th point per axis of each view's lifting grid
      (1 keeps all; 2 is the "stride 8" setting: M / 4). With ``detail_depth`` and/or
      ``detail_color`` set, the thinning is adaptive: a block of ``grid_step`` × ``grid_step``
      cells whose log-depth range (in its own view) exceeds ``detail_depth``, or whose cell-colour
      range (max over RGB of max − min of the cells' mean colours) exceeds ``detail_color``,
      keeps all of its points; only flat, uniform blocks are thinned.
    * confidence (modes ``"confidence"`` and ``"merge+confidence"``): points whose confidence,
      the cost volume's largest match probability, is below ``min_confidence`` (with D
      candidates it lies in [1/D, 1]).
    * merge (modes ``"merge"`` and ``"merge+confidence"``): a point of view v that projects into
      a cell of an earlier view u < v holding a kept point at the same depth
      (``|log z_u(p) − log z_u(kept)| < merge_tolerance``) is a duplicate of that point and is
      dropped; the earlier view's copy stays.

    Attributes:
        mode: ``"off"``, ``"merge"``, ``"confidence"`` or ``"merge+confidence"``.
        merge_tolerance: relative depth agreement for the merge test (log-depth difference).
        min_confidence: confidence threshold of the confidence test.
        grid_step: keep every ``grid_step``-th lifting-grid point per axis (1 = all).
        detail_depth: log-depth range above which a block keeps every point (None: not tested).
        detail_color: colour range (in [0, 1] units) above which a block keeps every point
            (None: not tested).
        in_training: apply the budget in training mode too (default off: the shipped weights were
            trained on the full point set, and the budget is an inference-time saving).
    """

    mode: Literal["off", "merge", "confidence", "merge+confidence"] = "off"
    merge_tolerance: float = 0.05
    min_confidence: float = 0.1
    grid_step: int = 1
    detail_depth: float | None = None
    detail_color: float | None = None
    in_training: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("off", "merge", "confidence", "merge+confidence"):
            raise PointWeaveError(f"unknown point budget mode {self.mode!r}; valid: off, merge, confidence, "
                                  "merge+confidence")
        if int(self.grid_step) != self.grid_step or self.grid_step < 1:
            raise PointWeaveError(f"point budget grid_step must be an integer >= 1, got {self.grid_step}")
        if not self.merge_tolerance >= 0 or not 0 <= self.min_confidence <= 1:
            raise PointWeaveError("point budget needs merge_tolerance >= 0 and min_confidence in [0, 1], got "
                                  f"{self.merge_tolerance} and {self.min_confidence}")
        for name in ("detail_depth", "detail_color"):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                raise PointWeaveError(f"point budget {name} must be >= 0 or None, got {value}")

    @property
    def adaptive(self) -> bool:
        """True when ``grid_step`` thinning spares blocks with depth or colour detail."""
        return self.grid_step > 1 and (self.detail_depth is not None or self.detail_color is not None)

    @property
    def merges(self) -> bool:
        return self.mode in ("merge", "merge+confidence")

    @property
    def thresholds(self) -> bool:
        return self.mode in ("confidence", "merge+confidence")

    @property
    def is_identity(self) -> bool:
        """True when the budget keeps every point."""
        return self.mode == "off" and self.grid_step == 1


@dataclass
class ModelConfig:
    """Everything that fixes a PointWeave network's shape.

    Attributes:
        name: preset name (stored in checkpoints).
        point_dim: C, width of b_j and of the attention feature z_i.
        rank: R, columns of A_j and size of the per-ray appearance code u_θ.
        knn_k: K, candidates per target ray (changeable at render time).
        knn_k_min: adaptive K per pixel by default (``render(k_min=...)``): None or 0 attends over
            K candidates everywhere, as the paper does.
        stride: points are lifted on a stride-``stride`` pixel grid (M = V·H/s·W/s).
        context_views_for_retrieval: V_c, colours are fetched from the first and last views.
        render_chunk: default number of target pixels processed at once on the CPU (2048 keeps the
            per-pair tensors in cache: 25 % faster than 8192 at 256², K = 20).
        render_chunk_gpu: the same on CUDA, where fewer, larger kernels pay.
        point_budget: the adaptive point budget applied at the end of ``encode``. None (the
            default) means the preset's, looked up by ``name`` (:data:`POINT_BUDGETS`), so a
            checkpoint written before this field existed gets its preset's default.
    """

    name: str = "paper"
    point_dim: int = 32
    rank: int = 8
    knn_k: int = 20
    knn_k_min: int | None = None
    stride: int = 4
    context_views_for_retrieval: int = 2
    render_chunk: int = 2048
    render_chunk_gpu: int = 65536
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    point_budget: PointBudget | None = None

    def __post_init__(self) -> None:
        if self.point_budget is None:
            self.point_budget = copy.deepcopy(POINT_BUDGETS.get(self.name, PointBudget()))
        elif isinstance(self.point_budget, dict):  # from asdict() output (checkpoints, JSON)
            self.point_budget = PointBudget(**self.point_budget)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        data = dict(data)
        bb = dict(data.pop("backbone", {}))
        for key in ("cnn_channels",):
            if key in bb:
                bb[key] = tuple(bb[key])
        dec = dict(data.pop("decoder", {}))
        for key in ("enc_blocks", "dec_blocks"):
            if key in dec:
                dec[key] = tuple(dec[key])
        att = dict(data.pop("attention", {}))
        return cls(**data, backbone=BackboneConfig(**bb), attention=AttentionConfig(**att),
                   decoder=DecoderConfig(**dec))


#: Each preset's default point budget (what ``ModelConfig.point_budget = None`` resolves to).
#: ``paper`` keeps every point, as the paper does. ``cpu`` uses the adaptive stride, by measurement
#: (``scripts/bench_budget.py``, shipped weights, 256², 10 neighbour triplets per real set): it keeps
#: 44 / 49 / 64 % of the points on temple / fox / fern for +0.04 / +0.05 / −0.02 dB, while the merge
#: (tolerance 0.05) keeps 74 / 96 / 75 % (the weights' depths disagree across views) and plain stride 8
#: loses 0.36 dB on fern. Render time hardly moves with M either way (its per-pixel work is set by
#: K); what the budget saves is the point set itself: memory, PLY size, the KNN build.
POINT_BUDGETS: dict[str, PointBudget] = {
    "paper": PointBudget(mode="off"),
    "cpu": PointBudget(mode="off", grid_step=2, detail_color=0.1),  # = budget.BUDGET_SETTINGS["adaptive"]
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

PRESETS: dict[str, ModelConfig] = {"paper": PAPER, "cpu": CPU}


def preset_names() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> ModelConfig:
    """A fresh copy of preset ``name``; :class:`PointWeaveError` naming the valid ones otherwise."""
    if name not in PRESETS:
        raise PointWeaveError(f"unknown model preset {name!r}; valid presets: {', '.join(preset_names())}")
    return copy.deepcopy(PRESETS[name])


def describe_budget(budget: PointBudget) -> str:
    """One phrase: ``off``, ``merge (grid step 2)``, ``adaptive stride (colour detail 0.1)``, ..."""
    text = "adaptive stride" if budget.adaptive and budget.mode == "off" else budget.mode
    extras = []
    if budget.grid_step > 1:
        extras.append(f"grid step {budget.grid_step}")
    if budget.adaptive:
        extras += [f"{what} detail {value:g}" for what, value in (("depth", budget.detail_depth),
                                                                  ("colour", budget.detail_color)) if value is not None]
    return text + (f" ({', '.join(extras)})" if extras else "")


def describe_preset(name: str) -> str:
    """Parameter counts per part of preset ``name`` (built on the meta device: no memory, no time)."""
    import torch

    from .model import PointWeave

    cfg = get_preset(name)
    with torch.device("meta"):
        model = PointWeave(cfg)
    counts = model.parameter_counts()
    lines = [f"preset {name}: C={cfg.point_dim} R={cfg.rank} K={cfg.knn_k} stride={cfg.stride} "
             f"D={cfg.backbone.num_depth_candidates} ({cfg.backbone.depth_sampling} depth) "
             f"decoder width={cfg.decoder.width} point budget={describe_budget(cfg.point_budget)}"
             + (f" adaptive K from {cfg.knn_k_min}" if cfg.knn_k_min else "")]
    for part, n in counts.items():
        lines.append(f"  {part:<12} {n:>12,d}  ({n / 1e6:.2f} M)")
    return "\n".join(lines)
