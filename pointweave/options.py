"""Inference options: how to encode and render with a model, never what the model is.

:class:`RenderOptions` is passed to ``PointWeave.encode(context, options)`` (its point budget) and
``PointWeave.render(points, cameras, options)`` (everything else). Its ``None`` fields mean "the
model's default" (the trained K, the preset's point budget, the device's chunk), so
``RenderOptions()`` renders as the model was meant to be used, and
``dataclasses.replace(options, K=10)`` is a variant. ``pointweave.presets.default_options(cfg)``
spells the defaults out. Nothing here is ever written into a model or its :class:`ModelConfig`.

:class:`RenderPlan` is what ``render`` runs: the options with every default resolved against the
model and the device (see :meth:`RenderOptions.plan`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal, get_args

import torch

from .errors import PointWeaveError

__all__ = ["PointBudget", "RefineConfig", "REFINE_LEVELS", "RefineLevel", "AgreementConfig", "RenderOptions",
           "RenderPlan", "KnnBackend", "KNN_BACKENDS", "DecoderPrecision", "DECODER_PRECISIONS", "DEFAULT_CHUNK",
           "FUSED_CPU_CHUNK", "MIN_CHUNK"]

#: How ``render`` finds each ray's candidate points: ``auto`` (cKDTree on CPU, torch on GPU), ``kdtree``, ``torch``.
KnnBackend = Literal["auto", "kdtree", "torch"]
KNN_BACKENDS: tuple[str, ...] = get_args(KnnBackend)
#: The decoder's arithmetic: ``float32``, or ``bfloat16`` autocast.
DecoderPrecision = Literal["float32", "bfloat16"]
DECODER_PRECISIONS: tuple[str, ...] = get_args(DecoderPrecision)
#: Target pixels per chunk of the per-pixel stages by device type: 2048 keeps the per-pair tensors in
#: cache on a CPU; on CUDA fewer, larger kernels pay.
DEFAULT_CHUNK = {"cpu": 2048, "cuda": 65536}
#: ... except where the fused CPU kernel runs (inference): it makes no per-pair tensors, so larger chunks only
#: save per-call overhead. Same pixels bit for bit.
FUSED_CPU_CHUNK = 16384
MIN_CHUNK = 16  # fewer rows and BLAS takes other code paths, so the result would depend on the chunking
BUDGET_MODES = ("off", "merge", "confidence", "merge+confidence")


@dataclass(frozen=True)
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
        if self.mode not in BUDGET_MODES:
            raise PointWeaveError(f"unknown point budget mode {self.mode!r}; valid: {', '.join(BUDGET_MODES)}")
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

    def describe(self) -> str:
        """One phrase: ``off``, ``merge (grid step 2)``, ``adaptive stride (colour detail 0.1)``, ..."""
        text = "adaptive stride" if self.adaptive and self.mode == "off" else self.mode
        extras = []
        if self.grid_step > 1:
            extras.append(f"grid step {self.grid_step}")
        if self.adaptive:
            details = (("depth", self.detail_depth), ("colour", self.detail_color))
            extras += [f"{what} detail {value:g}" for what, value in details if value is not None]
        return text + (f" ({', '.join(extras)})" if extras else "")


RefineLevel = Literal["off", "fast", "full"]


@dataclass(frozen=True)
class RefineConfig:
    """How the plane sweep runs (see the module docstring for the steps).

    Attributes:
        hypotheses: D, log-depth offsets per round (odd, so δ = 0 is one of them).
        log_range: the first round's offsets span ``[−log_range, log_range]`` (0.3: ×0.74 … ×1.35).
        rounds: sweeps, each round the last result with a range of two hypothesis steps and half the hypotheses.
        patch: side in samples (odd) of the fronto-parallel patch at each cell centre; patch_step: pixels between
            its samples.
        supports: photos compared per context view (the nearest by camera centre).
        best_of: supports averaged per hypothesis (the best ones: occlusion-robust).
        prior_weight: cost of δ = ``log_range`` under the prior (quadratic in δ).
        sfm_weight: cost of a δ ``sfm_sigma`` away from a cell's SfM point (quadratic, capped at 4×).
        sfm_sigma: log-depth scale of the SfM anchor.
        smooth_passes: 3 × 3 edge-aware averages of the cost volume.
        color_sigma: colour difference (L1 over RGB in [0, 1]) at which a neighbour's weight is e⁻¹.
        min_texture: reference patch standard deviation (grey, [0, 1]) below which a cell has no
            photometric evidence.
        margin: aggregated cost a new depth must save over δ = 0 to be taken.
        color_weight: (``"patch"``) weight of the difference of the patches' mean grey, in units of ``color_scale``
            (capped at 1): the evidence on flat patches, where NCC has none. 0: NCC only.
    """

    hypotheses: int = 17
    log_range: float = 0.3
    rounds: int = 2
    patch: int = 7
    patch_step: float = 1.0
    supports: int = 4
    best_of: int = 2
    prior_weight: float = 0.2
    sfm_weight: float = 0.2
    sfm_sigma: float = 0.05
    smooth_passes: int = 2
    color_sigma: float = 0.15
    min_texture: float = 0.01
    margin: float = 0.02
    color_weight: float = 0.0
    color_scale: float = 0.1

    def __post_init__(self) -> None:
        if not (isinstance(self.hypotheses, int) and self.hypotheses >= 3 and self.hypotheses % 2 == 1):
            raise PointWeaveError(f"refine hypotheses must be an odd integer >= 3, got {self.hypotheses!r}")
        if not (self.patch_step > 0 and math.isfinite(self.patch_step)):
            raise PointWeaveError(f"refine patch_step must be a positive number, got {self.patch_step!r}")
        if not (isinstance(self.patch, int) and self.patch >= 1 and self.patch % 2 == 1):
            raise PointWeaveError(f"refine patch must be an odd integer >= 1, got {self.patch!r}")
        for name in ("rounds", "supports", "best_of"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise PointWeaveError(f"refine {name} must be an integer >= 1, got {value!r}")
        if not (self.log_range > 0 and math.isfinite(self.log_range)):
            raise PointWeaveError(f"refine log_range must be a positive number, got {self.log_range!r}")
        for name in ("prior_weight", "sfm_weight", "sfm_sigma", "color_sigma", "min_texture", "margin", "color_weight"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise PointWeaveError(f"refine {name} must be a finite number >= 0, got {value!r}")
        if not (self.color_scale > 0 and math.isfinite(self.color_scale)):
            raise PointWeaveError(f"refine color_scale must be a positive number, got {self.color_scale!r}")
        if self.smooth_passes < 0:
            raise PointWeaveError(f"refine smooth_passes must be >= 0, got {self.smooth_passes!r}")


#: Named levels (``--refine``): ``off`` is today's render exactly.
REFINE_LEVELS: dict[str, RefineConfig | None] = {
    "off": None,
    "fast": RefineConfig(hypotheses=13, patch=5, patch_step=1.5, supports=3),
    "full": RefineConfig(),
}


@dataclass(frozen=True)
class AgreementConfig:
    """Attributes: ``tolerance`` log-depth margin of the free-space test; ``window`` the erosion's side in pixels
    (odd); ``min_views`` the number of other views that must contradict a point to drop it."""

    tolerance: float = 0.1
    window: int = 5
    min_views: int = 1

    def __post_init__(self) -> None:
        if not self.tolerance >= 0:
            raise PointWeaveError(f"agreement tolerance must be >= 0, got {self.tolerance!r}")
        if not (isinstance(self.window, int) and self.window >= 1 and self.window % 2 == 1):
            raise PointWeaveError(f"agreement window must be an odd integer >= 1, got {self.window!r}")
        if not (isinstance(self.min_views, int) and self.min_views >= 1):
            raise PointWeaveError(f"agreement min_views must be an integer >= 1, got {self.min_views!r}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class RenderOptions:
    """What ``encode``/``render`` may be asked to do differently; ``None`` = the model's default."""

    K: int | None = None
    """Candidates per ray (>= 1). None: the K the model was trained at (``cfg.knn_k``, 20). Any K works at
    render time: the entropy cue is rescaled to the trained K (see ``Cues``)."""
    k_min: int | None = None
    """Adaptive K per pixel. None or 0, or k_min >= K: every pixel attends over K candidates, as the paper
    does. Otherwise a pixel attends over the candidates that project within ``k_radius`` context-grid cells
    of it (``k_radius · stride`` pixels, scaled by the target/context focal ratio), rounded up to a multiple
    of ``k_min`` and clamped to [k_min, K]: where the point budget thinned the points (flat regions), fewer
    candidates fall in that radius, and the attention, the render's largest cost, shrinks with them."""
    k_radius: float = 1.8
    """The adaptive-K radius in context lifting-grid cells (> 0); 1.8 holds about 20 points of two views at
    the full stride-4 density (2 · π · 1.8² ≈ 20)."""
    point_budget: PointBudget | None = None
    """The budget ``encode`` applies (None: the preset's, ``presets.POINT_BUDGETS``)."""
    chunk: int | None = None
    """Target pixels per chunk of the per-pixel stages (>= 16; None: :data:`DEFAULT_CHUNK` for the points'
    device, :data:`FUSED_CPU_CHUNK` where the fused CPU kernel runs). The result does not depend on it, bit
    for bit."""
    knn_backend: KnnBackend = "auto"
    """``"auto"`` (cKDTree on CPU, torch on GPU), ``"kdtree"`` or ``"torch"``."""
    retrieval: bool = True
    """False switches context retrieval off (the paper's Table 6b ablation): W is all zeros, so the decoder
    sees only the point features and cues."""
    decoder_precision: DecoderPrecision = "float32"
    """``"float32"`` or ``"bfloat16"``: the decoder's matrix products and convolutions in bfloat16 (autocast;
    normalizations stay float32), close to float32 but not equal. Meant for GPUs and CPUs with native
    bfloat16; it pays for a wide decoder (the ``paper`` preset), not for the narrow ``cpu`` one (time it with
    ``pointweave bench --decoder-precisions float32 bfloat16``)."""
    decoder_border: int = 4
    """Pixels of edge-replicated decoder input added round the frame and cropped off again (0: none), so the
    decoder's zero padding does not draw a coloured line along the frame's edge. Frames decoded in tiles
    (over 2¹⁹ pixels) are not padded."""
    refine: RefineLevel | RefineConfig = "off"
    """Depth refinement at encode time against the support photos ``encode`` is given (the scene's other
    photos; :mod:`pointweave.model.refine`): a level name (``"off"``: the feed-forward points exactly,
    ``"fast"``, ``"full"``) or a :class:`~pointweave.model.refine.RefineConfig`."""
    agreement: AgreementConfig | None = None
    """The cross-view agreement filter at encode time (:mod:`pointweave.model.agreement`): an
    :class:`~pointweave.model.agreement.AgreementConfig`, or None: every point is kept."""

    def __post_init__(self) -> None:
        if isinstance(self.point_budget, dict):  # from asdict() output (JSON, checkpoints)
            object.__setattr__(self, "point_budget", PointBudget(**self.point_budget))
        if isinstance(self.refine, dict):
            object.__setattr__(self, "refine", RefineConfig(**self.refine))
        if isinstance(self.agreement, dict):
            object.__setattr__(self, "agreement", AgreementConfig(**self.agreement))
        if not (isinstance(self.refine, RefineConfig) or self.refine in REFINE_LEVELS):
            raise PointWeaveError(f"unknown refine level {self.refine!r}; valid: {', '.join(REFINE_LEVELS)} "
                                  "(or a RefineConfig)")
        if self.agreement is not None and not isinstance(self.agreement, AgreementConfig):
            raise PointWeaveError(f"render option agreement must be an AgreementConfig or None, got {self.agreement!r}")
        if self.K is not None and not (_is_int(self.K) and self.K >= 1):
            raise PointWeaveError(f"render option K must be an integer >= 1 (or None for the model's), got {self.K!r}")
        if self.k_min is not None and not (_is_int(self.k_min) and self.k_min >= 0):
            raise PointWeaveError(f"render option k_min must be an integer >= 0 (0 or None: a fixed K), got "
                                  f"{self.k_min!r}")
        if not (isinstance(self.k_radius, (int, float)) and self.k_radius > 0):
            raise PointWeaveError(f"render option k_radius must be > 0 context-grid cells, got {self.k_radius!r}")
        if self.chunk is not None and not (_is_int(self.chunk) and self.chunk >= MIN_CHUNK):
            raise PointWeaveError(f"render option chunk must be an integer >= {MIN_CHUNK} pixels, got {self.chunk!r}")
        if self.knn_backend not in KNN_BACKENDS:
            raise PointWeaveError(f"unknown knn backend {self.knn_backend!r}; valid: {', '.join(KNN_BACKENDS)}")
        if not (_is_int(self.decoder_border) and 0 <= self.decoder_border <= 64):
            raise PointWeaveError(f"render option decoder_border must be an integer 0-64 pixels, got "
                                  f"{self.decoder_border!r}")
        if self.decoder_precision not in DECODER_PRECISIONS:
            raise PointWeaveError(f"unknown decoder precision {self.decoder_precision!r}; valid: "
                                  f"{', '.join(DECODER_PRECISIONS)}")
        if self.point_budget is not None and not isinstance(self.point_budget, PointBudget):
            raise PointWeaveError(f"render option point_budget must be a PointBudget or None, got {self.point_budget!r}"
                                  " (for a name such as 'stride8' use pointweave.model.budget.parse_budget)")

    def to_dict(self) -> dict:
        return asdict(self)

    def plan(self, trained_k: int, device: torch.device | str) -> RenderPlan:
        """These options resolved for a model trained at K = ``trained_k`` rendering on ``device``."""
        K = self.K if self.K is not None else int(trained_k)
        chunk = self.chunk if self.chunk is not None else DEFAULT_CHUNK.get(torch.device(device).type,
                                                                             DEFAULT_CHUNK["cpu"])
        k_min = self.k_min if self.k_min is not None and 1 <= self.k_min < K else None  # 0 or >= K: a fixed K
        return RenderPlan(K=K, trained_k=int(trained_k), chunk=chunk, k_min=k_min, k_radius=float(self.k_radius),
                          knn_backend=self.knn_backend, retrieval=bool(self.retrieval),
                          decoder_precision=self.decoder_precision, decoder_border=int(self.decoder_border))


@dataclass(frozen=True)
class RenderPlan:
    """The options ``render`` runs with, every default resolved (see :meth:`RenderOptions.plan`)."""

    K: int
    """Candidates per ray."""
    trained_k: int
    """The K the decoder was trained with (the entropy cue's reference)."""
    chunk: int
    """Target pixels per chunk of the per-pixel stages."""
    k_min: int | None
    """Adaptive K's step, or None for a fixed K."""
    k_radius: float
    """The adaptive-K radius in context lifting-grid cells, as in :class:`RenderOptions`."""
    knn_backend: KnnBackend
    """How candidates are found, as in :class:`RenderOptions`."""
    retrieval: bool
    """Context retrieval on, as in :class:`RenderOptions`."""
    decoder_precision: DecoderPrecision = "float32"
    """The decoder's arithmetic, as in :class:`RenderOptions`."""
    decoder_border: int = 0
    """Edge-replicated pixels round the decoder's input, as in :class:`RenderOptions`."""

    def __post_init__(self) -> None:
        if self.knn_backend not in KNN_BACKENDS:
            raise PointWeaveError(f"unknown knn backend {self.knn_backend!r}; valid: {', '.join(KNN_BACKENDS)}")
        if self.decoder_precision not in DECODER_PRECISIONS:
            raise PointWeaveError(f"unknown decoder precision {self.decoder_precision!r}; valid: "
                                  f"{', '.join(DECODER_PRECISIONS)}")

    @property
    def adaptive(self) -> bool:
        return self.k_min is not None
