"""Per-scene adaptation: the accuracy end of the speed/accuracy dial.

Feed-forward PointWeave renders a new scene in milliseconds per frame; adaptation spends a
time budget fine-tuning it on the scene's own photos by leave-one-out view synthesis (some
views as context, another as the target) and returns weights usable by every command.
Held-out views (``holdout``) are never used as context or target, so they can score it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pipelines.sizes import size_type
from pipelines.training.data import SceneDataset, collate
from pointweave.errors import PointWeaveError
from pointweave.scene import Scene

__all__ = ["AdaptConfig", "AdaptParams", "adapt", "PARAM_GROUPS", "trainable_parameters"]

#: What adaptation fine-tunes: ``all``, ``renderer`` (the backbone's geometry fixed) or ``decoder``.
AdaptParams = Literal["all", "renderer", "decoder"]
# Which modules each choice fine-tunes. "renderer" keeps the backbone's geometry fixed and
# adapts how points are read (point heads, attention, decoder).
PARAM_GROUPS: dict[str, tuple[str, ...]] = {
    "all": ("backbone", "point_heads", "attention", "decoder"),
    "renderer": ("point_heads", "attention", "decoder"),
    "decoder": ("decoder",),
}
assert tuple(PARAM_GROUPS) == get_args(AdaptParams)


def _unknown_params(choice) -> PointWeaveError:
    return PointWeaveError(f"unknown --params {choice!r}; choose one of {', '.join(PARAM_GROUPS)}")


def _flag(**spec) -> dict:
    """``field(metadata=...)``: how :mod:`pipelines.cli.from_config` spells the field as a ``pointweave adapt``
    flag."""
    return {"metadata": spec}


@dataclass
class AdaptConfig:
    """One adaptation run. Each flagged field's docstring is its ``pointweave adapt`` flag's ``--help``."""

    seconds: float = field(default=60.0, **_flag(range=(0, 86400), low_open=True))
    """time budget in seconds (default 60)"""
    params: AdaptParams = "all"
    """what to fine-tune: all, renderer (the backbone's geometry fixed) or decoder (default all)"""
    lr: float = field(default=1e-4, **_flag(range=(0, 1), low_open=True))
    """learning rate (AdamW, no weight decay)"""
    size: tuple[int, int] = field(default=(128, 128), **_flag(type=size_type(), metavar="WxH"))
    """training crop size"""
    batch_size: int = 1
    """items per step"""
    num_context: int = 2
    """context views per item"""
    gap: tuple[int, int] = (2, 4)
    """context views span this many steps of the view order (min, max)"""
    holdout: list[int] = field(default_factory=list)
    """view indices never used as context or target (for scoring)"""
    perceptual_weight: float = 0.05
    """weight of the perceptual term of the loss (eq. 4)"""
    grad_clip: float = 1.0
    """gradient-norm clip"""
    seed: int = 0
    """seed of the item draws"""
    max_steps: int | None = field(default=None, **_flag(range=(1, 10**9)))
    """stop after this many steps"""

    def __post_init__(self) -> None:
        if self.params not in PARAM_GROUPS:
            raise _unknown_params(self.params)


def trainable_parameters(model: nn.Module, choice: str) -> list[nn.Parameter]:
    """Parameters of the modules in ``PARAM_GROUPS[choice]``; the rest are frozen."""
    if choice not in PARAM_GROUPS:
        raise _unknown_params(choice)
    prefixes = PARAM_GROUPS[choice]
    chosen = []
    for name, param in model.named_parameters():
        keep = name.split(".")[0] in prefixes
        param.requires_grad_(keep)
        if keep:
            chosen.append(param)
    return chosen


def adapt(model: nn.Module, scene: Scene, cfg: AdaptConfig, device: str | torch.device = "cpu",
          progress: bool = True, callback=None) -> list[dict[str, Any]]:
    """Fine-tune ``model`` in place on ``scene`` for ``cfg.seconds``; returns the loss log.

    ``callback(model, elapsed_seconds)`` (optional) runs between steps, e.g. to score held-out
    views at fixed times; its time is not charged to the budget.
    """
    from pipelines.training.losses import LossConfig, NVSLoss

    keep = [i for i in range(len(scene)) if i not in set(cfg.holdout)]
    if len(keep) < cfg.num_context + 1:
        raise PointWeaveError(f"{scene.root}: adaptation needs at least {cfg.num_context + 1} views outside "
                              f"the held-out ones ({cfg.num_context} context views and a target), the scene has "
                              f"{len(keep)}; hold out fewer views or ingest more photos of it")
    data = SceneDataset([scene.select(keep)], size=cfg.size, num_context=cfg.num_context, num_target=1,
                        gap=cfg.gap, seed=cfg.seed)
    params = trainable_parameters(model, cfg.params)
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    loss_fn = NVSLoss(LossConfig(perceptual_weight=cfg.perceptual_weight))
    model.to(device).train()
    log: list[dict[str, Any]] = []
    spent = 0.0
    step = 0
    rng = np.random.default_rng(cfg.seed)
    bar = tqdm(total=cfg.seconds, desc="adapt", unit="s", disable=not progress, dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s{postfix}")
    while spent < cfg.seconds and (cfg.max_steps is None or step < cfg.max_steps):
        if callback is not None:
            callback(model, spent)
            model.train()
        t0 = time.perf_counter()
        ids = [int(x) for x in rng.integers(0, 2**31 - 1, cfg.batch_size)]
        batch = collate([data[i] for i in ids]).to(device)
        points, render = model(batch.context, batch.target_cameras)
        loss, parts = loss_fn(render, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        dt = time.perf_counter() - t0
        spent += dt
        step += 1
        log.append({"step": step, "seconds": spent, "loss": float(loss.detach()), **parts})
        bar.update(min(dt, max(0.0, cfg.seconds - bar.n)))
        bar.set_postfix_str(f"step {step}, loss {float(loss.detach()):.4f}")
    bar.close()
    if callback is not None:
        callback(model, spent)
    for param in model.parameters():
        param.requires_grad_(True)
    model.eval()
    return log
