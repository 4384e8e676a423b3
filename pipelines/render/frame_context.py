"""Which views serve the frames of a fly-through: how many per set, and the per-frame plan
(:func:`pipelines.render.context_choice.plan_context`) or one fixed set for the whole video."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from pipelines.render.config import PER_FRAME_CONTEXT, FlythroughConfig, context_too_large
from pipelines.render.context_choice import ContextPlan, fixed_plan, plan_context, scene_depth
from pipelines.render.trajectories import classify_layout
from pointweave.scene import Scene

__all__ = ["context_plan", "default_context_count", "resolve_transition"]


def default_context_count(scene: Scene) -> int:
    """V for this Scene: more views around an object (each sees one side), fewer for a
    forward-facing capture (every view sees nearly all of it), never more than the Scene has."""
    n = len(scene)
    if n <= 2:
        return 2
    layout = classify_layout(torch.from_numpy(scene.w2c_array())) if n >= 3 else "walk"
    want = {"object": 4, "forward": 3, "walk": 4}[layout]
    return max(2, min(want, n, 8))


def context_plan(enc, w2c: Tensor, key_w2c: Tensor, cfg: FlythroughConfig) -> ContextPlan:
    """The per-frame (or fixed) context plan of the path ``w2c (F, 4, 4)`` (path frame) through the
    key cameras ``key_w2c (N, 4, 4)``; ``enc`` is the :class:`pipelines.render.inputs.Encoded` front half
    (its Scene, covering context set and path frame)."""
    if cfg.fixed_context:
        return fixed_plan(enc.context, w2c.shape[0])
    V = cfg.context or min(PER_FRAME_CONTEXT, len(enc.scene))
    if V > len(enc.scene):
        raise context_too_large(enc.scene, V)
    scale = enc.similarity.scale
    near = np.array([np.nan if v.near is None else v.near / scale for v in enc.scene.views])
    far = np.array([np.nan if v.far is None else v.far / scale for v in enc.scene.views])
    depth = scene_depth(key_w2c, near, far)
    return plan_context(w2c, key_w2c, V, depth=depth, margin_spacings=cfg.blend,
                        transition=resolve_transition(cfg.transition, key_w2c))


def resolve_transition(transition: str, capture_w2c: Tensor) -> str:
    """``"auto"``: ``"union"`` for forward-facing and walk-through captures, ``"crossfade"`` around an object.

    Chosen with ``benchmarks/flythrough_fidelity.py --modes union crossfade`` (docs/results.md): the union
    removes the doubles of forward-facing captures; around objects it is mixed and the union's frames step
    more at a switch than elsewhere (tests/render/test_per_frame_context.py), so objects keep the cross-fade.
    """
    if transition != "auto":
        return transition
    layout = classify_layout(capture_w2c) if capture_w2c.shape[0] >= 3 else "forward"
    return "crossfade" if layout == "object" else "union"
