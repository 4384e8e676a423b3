"""What a PointWeave network is: :class:`ModelConfig` and its parts, frozen dataclasses of the paper's values.

Named presets of these live in :mod:`pointweave.presets`; how to render with a model is
:class:`pointweave.options.RenderOptions`. This module imports neither (only the options, for the
mapping of old checkpoints' keys in :func:`config_from_dict`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Literal

from .options import DEFAULT_CHUNK, RenderOptions

__all__ = ["BackboneConfig", "AttentionConfig", "DecoderConfig", "ModelConfig", "config_from_dict",
           "LEGACY_OPTION_KEYS"]


@dataclass(frozen=True)
class BackboneConfig:
    """DepthSplat-style multi-view depth network (UniMatch CNN, Swin-style transformer, plane-sweep cost
    volume), trained from scratch.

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
        sparse_depth_input: take the SfM points each view observes as an extra input:
            per stride-4 cell a soft one-hot over the D candidates at the nearest point's τ, plus
            a presence mask, added to the regressor's features and to the depth logits by two
            zero-initialised convolutions (so without points, or before training, the network
            is the one without the input). Not in the paper.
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
    sparse_depth_input: bool = False


@dataclass(frozen=True)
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


@dataclass(frozen=True)
class DecoderConfig:
    """φ_Z, φ_W (eq. 3) and the NAFNet-style U-Net decoder."""

    width: int = 96
    enc_blocks: tuple[int, ...] = (1, 1, 2)
    middle_blocks: int = 2
    dec_blocks: tuple[int, ...] = (1, 1, 1)
    occlusion_clip: float = 5.0  # |log-depth difference| is clamped to this
    # Retrieval validity as a ramp over this fraction of the context image's shorter side, fading colour,
    # validity and occlusion to zero at the image border (0: the paper's hard inside/outside step, which
    # the decoder draws as a seam where a context view's footprint ends).
    validity_ramp: float = 0.0


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes a PointWeave network: its shapes, and the K its decoder was trained with.

    Frozen: a model's config says what the model is and never changes; variants are
    ``dataclasses.replace(cfg, ...)``. How to render (K at render time, adaptive K, point budget, chunk,
    knn backend, retrieval) is a :class:`~pointweave.options.RenderOptions` argument instead.

    Attributes:
        name: preset name (stored in checkpoints; it also names the preset's default render options).
        point_dim: C, width of b_j and of the attention feature z_i.
        rank: R, columns of A_j and size of the per-ray appearance code u_θ.
        knn_k: K, candidates per ray the decoder was trained with: the default render K, and the K the
            entropy cue is rescaled to when rendering with another (``RenderOptions.K``).
        stride: points are lifted on a stride-``stride`` pixel grid (M = V·H/s·W/s).
        context_views_for_retrieval: V_c, colours are fetched from the first and last views.
    """

    name: str = "paper"
    point_dim: int = 32
    rank: int = 8
    knn_k: int = 20
    stride: int = 4
    context_views_for_retrieval: int = 2
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        """From :meth:`to_dict` output, or an older checkpoint's config (see :func:`config_from_dict`)."""
        return config_from_dict(data)[0]


#: Keys older checkpoints stored in their model config that are render options now (see :func:`config_from_dict`).
LEGACY_OPTION_KEYS = ("knn_k_min", "point_budget", "render_chunk", "render_chunk_gpu")
_LEGACY_CHUNKS = {"render_chunk": DEFAULT_CHUNK["cpu"], "render_chunk_gpu": DEFAULT_CHUNK["cuda"]}


def config_from_dict(data: dict) -> tuple[ModelConfig, RenderOptions]:
    """A stored model config -> (:class:`ModelConfig`, the :class:`RenderOptions` it implied).

    The one place older configs are mapped: older configs carried render options too
    (``knn_k_min``, ``point_budget``, ``render_chunk``, ``render_chunk_gpu``). They become the
    returned options (``k_min``, ``point_budget``; the chunks only when they differ from
    :data:`~pointweave.options.DEFAULT_CHUNK`, as the CPU chunk); a config without them gives
    ``RenderOptions()``, the model's defaults. Unknown keys raise ``TypeError`` (a config from
    another version is not silently misread).
    """
    data = dict(data)
    legacy = {key: data.pop(key) for key in LEGACY_OPTION_KEYS if key in data}
    nested = {"backbone": BackboneConfig, "attention": AttentionConfig, "decoder": DecoderConfig}
    kwargs = {}
    for name, value in data.items():
        if name in nested:
            value = _tuples(nested[name], dict(value))
        kwargs[name] = value
    cfg = ModelConfig(**kwargs)
    chunks = {key: legacy[key] for key in _LEGACY_CHUNKS if legacy.get(key) not in (None, _LEGACY_CHUNKS[key])}
    options = RenderOptions(k_min=legacy.get("knn_k_min"), point_budget=legacy.get("point_budget"),
                            chunk=chunks.get("render_chunk", chunks.get("render_chunk_gpu")))
    return cfg, options


def _tuples(cls: type, data: dict):
    """``cls(**data)`` with JSON/asdict lists turned back into the tuples the dataclass holds."""
    for f in fields(cls):
        if f.name in data and isinstance(data[f.name], list):
            data[f.name] = tuple(data[f.name])
    return cls(**data)
