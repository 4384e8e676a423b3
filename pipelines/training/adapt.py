"""Per-scene adaptation: the accuracy end of the speed/accuracy dial.

Feed-forward PointWeave renders a new scene in milliseconds per frame; adaptation spends a
time budget fine-tuning it on the scene's own photos by leave-one-out view synthesis (some
views as context, another as the target) and returns weights usable by every command.
Held-out views (``holdout``) are never used as context or target, so they can score it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pipelines.training.data import SceneDataset, collate
from pointweave.errors import PointWeaveError
from pointweave.scene import Scene

__all__ = ["AdaptConfig", "adapt", "PARAM_GROUPS", "trainable_parameters"]

# Which modules each choice fine-tunes. "renderer" keeps the backbone's geometry fixed and
# adapts how points are read (point heads, attention, decoder).
PARAM_GROUPS = {
    "all": ("backbone", "point_heads", "attention", "decoder"),
    "renderer": ("point_heads", "attention", "decoder"),
    "decoder": ("decoder",),
}


@dataclass
class AdaptConfig:
    seconds: float = 60.0
    params: str = "all"
    lr: float = 1e-4
    size: tuple[int, int] = (128, 128)
    batch_size: int = 1
    num_context: int = 2
    gap: tuple[int, int] = (2, 4)
    holdout: list[int] = field(default_factory=list)
    perceptual_weight: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    max_steps: int | None = None   # stop earlier than the time budget (tests, exact step counts)


def trainable_parameters(model: nn.Module, choice: str) -> list[nn.Parameter]:
    """Parameters of the modules in ``PARAM_GROUPS[choice]``; the rest are frozen."""
    if choice not in PARAM_GROUPS:
        raise PointWeaveError(f"unknown --params {choice!r}; choose one of {', '.join(PARAM_GROUPS)}")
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
