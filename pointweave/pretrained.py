"""Build a PointWeave model with weights: a checkpoint, the shipped one, or (asked for) random.

Shipped weights live at ``pointweave/weights/<preset>.pt`` (written by the training pipeline with
:func:`pointweave.checkpoint.save_checkpoint`). Until one is shipped, callers must pass a
checkpoint or ask for ``allow_untrained=True``, which builds random weights and warns once
per process: an untrained model renders plumbing-correct but meaningless images.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .checkpoint import load_checkpoint
from .config import ModelConfig, config_from_dict
from .errors import CheckpointError, PointWeaveError
from .options import RenderOptions
from .presets import get_preset

__all__ = ["load_model", "ModelInfo", "shipped_weights_path", "DEFAULT_PRESET", "WEIGHTS_DIR"]

DEFAULT_PRESET = "cpu-sparse"  # reads the SfM points a Scene keeps; "cpu" is the same network without them
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
_warned_untrained = False


@dataclass
class ModelInfo:
    """Where a model's weights came from.

    Attributes:
        preset: preset name.
        checkpoint: the checkpoint file read, or None for random weights.
        trained: False for ``allow_untrained`` random weights.
        config: the model's :class:`ModelConfig`.
        options: the :class:`RenderOptions` to encode and render with: the model's defaults, what an older
            checkpoint's config carried (see :func:`pointweave.config.config_from_dict`), and the
            ``point_budget`` / ``k_min`` given to :func:`load_model`. Pass them to ``encode``/``render``.
    """

    preset: str
    checkpoint: str | None
    trained: bool
    config: ModelConfig
    options: RenderOptions = field(default_factory=RenderOptions)

    def to_dict(self) -> dict:
        return {"preset": self.preset, "checkpoint": self.checkpoint, "trained": self.trained}


def shipped_weights_path(preset: str) -> Path:
    """``pointweave/weights/<preset>.pt`` (it may not exist)."""
    return WEIGHTS_DIR / f"{preset}.pt"


def _warn_untrained(preset: str) -> None:
    global _warned_untrained
    if _warned_untrained:
        return
    _warned_untrained = True
    warnings.warn(f"UNTRAINED MODEL: no checkpoint for preset {preset!r}; using random weights. The output shows "
                  "that the pipeline runs, not what PointWeave renders. Pass --checkpoint PATH for real results.",
                  UserWarning, stacklevel=3)


def load_model(preset: str | None = None, checkpoint: str | os.PathLike | None = None,
               device: str | torch.device = "cpu", allow_untrained: bool = False,
               seed: int = 0, point_budget: str | None = None, k_min: int | None = None,
               decoder_precision: str | None = None, refine: str | None = None, agreement: str | float | None = None):
    """A PointWeave in eval mode on ``device``, and its :class:`ModelInfo`.

    Args:
        preset: preset name; with a checkpoint, defaults to (and must match) the checkpoint's.
        checkpoint: a file from :func:`~pointweave.checkpoint.save_checkpoint`; default: the shipped
            ``pointweave/weights/<preset>.pt``.
        allow_untrained: with no checkpoint given, build random weights (seeded with ``seed``, so
            runs are reproducible) instead of the shipped ones (``--untrained``); warns once.
        point_budget: inference option: a budget for :func:`~pointweave.model.budget.parse_budget`
            (``--point-budget``) in place of the preset's default; None keeps it. Goes into
            ``ModelInfo.options``, not into the model.
        k_min: inference option: adaptive K per pixel (``--k-min``; 0: a fixed K); None keeps the default.
            Goes into ``ModelInfo.options``.
        decoder_precision: inference option ``"float32"``/``"bfloat16"`` (``--decoder-precision``); None keeps
            the default. Goes into ``ModelInfo.options``.
        refine, agreement: inference options (``--refine LEVEL``, ``--agreement TOL|off``); None: the commands'
            defaults (:data:`~pointweave.presets.DEFAULT_REFINE`, :data:`~pointweave.presets.DEFAULT_AGREEMENT`).
            Go into ``ModelInfo.options``.
    Raises:
        CheckpointError / PointWeaveError: one line naming the file and the fix.
    """
    from .model import PointWeave

    if checkpoint is None:
        shipped = shipped_weights_path(preset or DEFAULT_PRESET)
        if allow_untrained:
            pass  # asked for explicitly (--untrained): seeded random weights even when weights are shipped
        elif shipped.is_file():
            checkpoint = shipped
        else:
            raise PointWeaveError(
                f"no trained weights for preset {preset or DEFAULT_PRESET!r}: {shipped} is not shipped yet; pass "
                "--checkpoint PATH (from `pointweave train`), or --untrained to run the pipeline with random weights")
    if checkpoint is None:
        name = preset or DEFAULT_PRESET
        cfg = get_preset(name)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = PointWeave(cfg)
        _warn_untrained(name)
        options = _with_overrides(RenderOptions(), point_budget, k_min, decoder_precision, refine, agreement)
        return model.to(device).eval(), ModelInfo(name, None, False, cfg, options)

    payload = load_checkpoint(checkpoint, expected_preset=preset, map_location="cpu")
    try:
        cfg, stored = config_from_dict(payload["model_config"])
    except (TypeError, ValueError, PointWeaveError) as err:
        raise CheckpointError(f"{checkpoint}: its model_config does not fit this PointWeave ({err}); retrain or "
                              "use a checkpoint from this version") from None
    model = PointWeave(cfg)
    try:
        model.load_state_dict(payload["model"], strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0][:160]
        raise CheckpointError(f"{checkpoint}: weights do not fit preset {payload['preset']!r} ({first})") from None
    options = _with_overrides(stored, point_budget, k_min, decoder_precision, refine, agreement)
    return model.to(device).eval(), ModelInfo(str(payload["preset"]), str(checkpoint), True, cfg, options)


def parse_agreement(text: str | float):
    """``"off"`` -> None; a log-depth tolerance (``"0.1"``) -> an :class:`~pointweave.options.AgreementConfig`."""
    from .options import AgreementConfig

    if isinstance(text, str) and text.strip().lower() == "off":
        return None
    try:
        tolerance = float(text)
    except ValueError:
        raise PointWeaveError(f"agreement must be 'off' or a log-depth tolerance such as 0.1, got {text!r}") from None
    return AgreementConfig(tolerance=tolerance)


def _with_overrides(options: RenderOptions, point_budget: str | None, k_min: int | None,
                    decoder_precision: str | None = None, refine: str | None = None,
                    agreement: str | float | None = None) -> RenderOptions:
    """The render-time choices a command line may override; none is a property of the weights."""
    from .presets import DEFAULT_AGREEMENT, DEFAULT_REFINE

    refine = DEFAULT_REFINE if refine is None else refine
    agreement = ("off" if DEFAULT_AGREEMENT is None else DEFAULT_AGREEMENT) if agreement is None else agreement
    options = dataclasses.replace(options, refine=refine,  # RenderOptions names the valid levels
                                  agreement=parse_agreement(agreement))
    if point_budget is not None:
        from .model.budget import parse_budget

        options = dataclasses.replace(options, point_budget=parse_budget(point_budget))  # raises naming the valid ones
    if k_min is not None:
        options = dataclasses.replace(options, k_min=k_min)
    if decoder_precision is not None:
        options = dataclasses.replace(options, decoder_precision=decoder_precision)
    return options
