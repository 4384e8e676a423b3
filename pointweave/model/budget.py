"""The adaptive point budget ("model only what a scene requires").

``encode`` lifts a point from every cell of every context view's stride-4 grid, so a surface
seen by V views carries V copies, and cells whose depth match was unsure carry points the
renderer hardly uses. :func:`apply_budget` returns a smaller :class:`PointSet` (the same
fields, M smaller, the kept points in their original order) according to a
:class:`~pointweave.options.PointBudget`:

1. ``grid_step`` g > 1 keeps the points whose lifting-grid cell (i, j) has i ≡ j ≡ 0 (mod g)
   (g = 2 is the "stride 8" budget: M / 4). With ``detail_depth`` / ``detail_color`` set
   (the "adaptive" budget), a g × g block of cells with depth or colour detail keeps all of its
   points: the scene gets stride-4 points where it has structure and stride-8 points where it is
   flat. Block statistics are taken over the points present in the input set.
2. the confidence test drops points whose confidence (the cost volume's largest match
   probability) is below ``min_confidence``.
3. the merge test is a screen-space test against the other views: views are visited in order;
   a point of view v is projected into every earlier view u < v, and if it lands in a cell of
   u that holds a *kept* point whose depth in u agrees,
   ``|log z_u(p) − log z_u(kept)| < merge_tolerance``, it is a duplicate and is dropped (the
   earlier view's copy stays). Testing against kept points, not against u's depth map, means a
   surface never loses all of its copies: a cell emptied by steps 1–2 covers nothing.

Each point's cell is found by projecting it into its own source camera (it was lifted at the
cell centre), so the budget also works on a point set that is already pruned, and applying
it twice gives the same set as applying it once (for the adaptive thinning combined with the
confidence or merge tests, only up to the blocks whose detail was carried by a dropped point).

Batches: every element is pruned on its own; because a PointSet holds ``(B, M, ...)`` tensors,
all elements then keep the same number of points, the largest kept count, and an element that
kept fewer is topped up with its own dropped points, most confident first (real points, so
nothing fake is rendered; that element is just pruned less). An element never ends with no
points: if the thresholds would drop all of them, its most confident point is kept.

Cost: one projection of each view's points into each earlier view, O(V² M / V) = O(V M), a few
milliseconds at 256² on a CPU; no gradient flows through the choice (the kept points' tensors
keep theirs).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..cameras import project
from ..options import PointBudget
from .points import PointSet

__all__ = ["PointBudget", "apply_budget", "keep_mask", "BUDGET_SETTINGS", "budget_setting", "parse_budget",
           "take_points", "take_mask"]

#: Named budgets that ``pointweave bench`` compares (the issue's "stride 4, stride 8 and the pruning levels").
BUDGET_SETTINGS: dict[str, PointBudget] = {
    "stride4": PointBudget(mode="off"),
    "stride8": PointBudget(mode="off", grid_step=2),
    "merge": PointBudget(mode="merge"),
    "merge+conf": PointBudget(mode="merge+confidence"),
    # stride 8 where a 2 x 2 block of cells is uniform in colour, stride 4 where it has detail. Colour,
    # not depth: the predicted depths vary by > 0.03 in log z inside almost every block of the phone
    # and LLFF sets, so a depth test would keep nearly every point (benchmarks/bench_budget.py)
    "adaptive": PointBudget(mode="off", grid_step=2, detail_color=0.1),
}


def budget_setting(name: str) -> PointBudget:
    """The named budget of :data:`BUDGET_SETTINGS` (a fresh copy)."""
    from ..errors import PointWeaveError

    if name not in BUDGET_SETTINGS:
        raise PointWeaveError(f"unknown point budget {name!r}; valid: {', '.join(BUDGET_SETTINGS)}")
    return dataclasses.replace(BUDGET_SETTINGS[name])


def parse_budget(text: str) -> PointBudget:
    """A named budget (:data:`BUDGET_SETTINGS`) or ``MODE:key=value,...`` with the fields of
    :class:`PointBudget` (``off:grid_step=2,detail_color=0.06``); :class:`PointWeaveError` otherwise."""
    from ..errors import PointWeaveError

    if text in BUDGET_SETTINGS:
        return budget_setting(text)
    mode, _, rest = text.partition(":")
    if mode not in ("off", "merge", "confidence", "merge+confidence"):
        raise PointWeaveError(f"unknown point budget {text!r}; valid: {', '.join(BUDGET_SETTINGS)}, or "
                              "MODE:key=value,... (modes off, merge, confidence, merge+confidence)")
    types = {f.name: f for f in dataclasses.fields(PointBudget)}
    kw: dict = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key not in types or key == "mode":
            raise PointWeaveError(f"point budget {text!r}: unknown field {key!r}; fields: "
                                  f"{', '.join(k for k in types if k != 'mode')}")
        try:
            kw[key] = (int(value) if key == "grid_step" else value.lower() == "true" if key == "in_training"
                       else None if value.lower() == "none" else float(value))
        except ValueError:
            raise PointWeaveError(f"point budget {text!r}: {key}={value!r} is not a number") from None
    return PointBudget(mode=mode, **kw)


def _cells(uv: Tensor, stride: int) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``(n, 2)`` (u, v) -> lifting-grid cell row i and column j ``(n,)`` long."""
    cell = torch.floor(uv / stride).long()
    return cell[:, 1], cell[:, 0]


@torch.no_grad()
def _detailed(ci: Tensor, cj: Tensor, logz: Tensor, colors: Tensor, h: int, w: int,
              budget: PointBudget) -> Tensor:
    """``(n,)`` bool: does the ``grid_step``² block of each point (cells ``ci``, ``cj``) have detail?

    A block's depth range is max − min of its points' log z, its colour range the largest over RGB
    of max − min of their cell colours ``colors`` ``(n, 3)``.
    """
    g = budget.grid_step
    bw = (w + g - 1) // g
    nb = ((h + g - 1) // g) * bw
    block = (ci.clamp(0, h - 1) // g) * bw + cj.clamp(0, w - 1) // g

    def spread(values: Tensor) -> Tensor:  # (n, c) -> (nb,) max over c of the per-block max − min
        idx = block.unsqueeze(-1).expand_as(values)
        hi = values.new_full((nb, values.shape[1]), -torch.inf).scatter_reduce(0, idx, values, "amax")
        lo = values.new_full((nb, values.shape[1]), torch.inf).scatter_reduce(0, idx, values, "amin")
        return torch.nan_to_num(hi - lo, nan=0.0, posinf=0.0, neginf=0.0).amax(-1)

    detailed = torch.zeros(nb, dtype=torch.bool, device=ci.device)
    if budget.detail_depth is not None:
        detailed |= spread(logz.unsqueeze(-1)) > budget.detail_depth
    if budget.detail_color is not None:
        detailed |= spread(colors.double()) > budget.detail_color
    return detailed[block]


def _keep_one(positions: Tensor, confidence: Tensor, source_view: Tensor, K: Tensor, w2c: Tensor,
              height: int, width: int, budget: PointBudget, stride: int, colors: Tensor | None = None) -> Tensor:
    """The kept-point mask ``(M,)`` bool of one batch element.

    Args:
        positions: ``(M, 3)``; confidence: ``(M,)``; source_view: ``(M,)`` long; colors: ``(M, 3)``
            cell colours (needed by the adaptive thinning's colour test).
        K: ``(V, 3, 3)``; w2c: ``(V, 4, 4)`` the context cameras (image size ``height`` x ``width``).
    """
    M = positions.shape[0]
    V = K.shape[0]
    h, w = height // stride, width // stride
    keep = torch.ones(M, dtype=torch.bool, device=positions.device)
    if M == 0:
        return keep
    pos = positions.double()  # float64: the cell of a point lifted at a cell centre must not flip
    Kd, w2cd = K.double(), w2c.double()
    if budget.thresholds:
        keep &= confidence >= budget.min_confidence
    # log z of the kept point in each cell of each view (NaN: no kept point there)
    cover = torch.full((V, h, w), float("nan"), dtype=torch.float64, device=positions.device)
    for v in range(V):
        ids = torch.nonzero(source_view == v).squeeze(-1)
        if ids.numel() == 0:
            continue
        p = pos[ids]
        if budget.grid_step > 1:
            uv, z = project(p, Kd[v], w2cd[v])
            ci, cj = _cells(uv, stride)
            on_grid = (ci % budget.grid_step == 0) & (cj % budget.grid_step == 0)
            if budget.adaptive:
                cols = colors[ids] if colors is not None else torch.zeros_like(p)
                on_grid |= _detailed(ci, cj, torch.log(z.clamp_min(1e-30)), cols, h, w, budget)
            keep[ids] &= on_grid
        if budget.merges:
            for u in range(v):
                uv, z = project(p, Kd[u], w2cd[u])
                ci, cj = _cells(uv, stride)
                inside = (z > 0) & (ci >= 0) & (ci < h) & (cj >= 0) & (cj < w) & torch.isfinite(uv).all(-1)
                logz_kept = torch.full_like(z, float("nan"))
                logz_kept[inside] = cover[u, ci[inside], cj[inside]]
                # NaN (no kept point in that cell) compares False: not a duplicate
                duplicate = inside & ((torch.log(z.clamp_min(1e-30)) - logz_kept).abs() < budget.merge_tolerance)
                keep[ids] &= ~duplicate
            # this view's kept points now cover their own cells for the later views
            kept = ids[keep[ids]]
            uv, z = project(pos[kept], Kd[v], w2cd[v])
            ci, cj = _cells(uv, stride)
            inside = (z > 0) & (ci >= 0) & (ci < h) & (cj >= 0) & (cj < w)
            cover[v, ci[inside], cj[inside]] = torch.log(z[inside].clamp_min(1e-30))
    if not bool(keep.any()):
        keep[torch.argmax(confidence)] = True
    return keep


def keep_mask(points: PointSet, budget: PointBudget, stride: int = 4) -> Tensor:
    """``(B, M)`` bool: the points each batch element keeps under ``budget`` (before batch padding)."""
    cams = points.cameras
    masks = [_keep_one(points.positions[b].detach(), points.confidence[b].detach(), points.source_view[b],
                       cams.K[b].detach(), cams.w2c[b].detach(), cams.height, cams.width, budget, stride,
                       colors=points.colors[b].detach())
             for b in range(points.batch_size)]
    return torch.stack(masks) if masks else torch.ones(0, points.num_points, dtype=torch.bool)


def apply_budget(points: PointSet, budget: PointBudget | None, stride: int = 4, training: bool = False) -> PointSet:
    """``points`` pruned by ``budget`` (see the module docstring).

    Args:
        points: a point set, batch ``(B, M)``.
        budget: the budget; None or an identity budget returns ``points`` itself.
        stride: the lifting stride the points were made with (the preset's, 4).
        training: the model is in training mode: the budget applies only if ``budget.in_training``.
    Returns:
        a :class:`PointSet` with ``(B, M', ...)`` per-point tensors, M' ≤ M, the kept points in
        their original order; the per-view fields (images, cameras, depths, ...) are shared.
    """
    if budget is None or budget.is_identity or (training and not budget.in_training) or points.num_points == 0:
        return points
    return take_mask(points, keep_mask(points, budget, stride))


def take_mask(points: PointSet, keep: Tensor) -> PointSet:
    """The points where ``keep`` ``(B, M)`` is True; every batch element keeps as many as the one keeping most
    (the others are topped up with their own dropped points, most confident first), in their original order."""
    counts = keep.sum(1)
    target = int(counts.max())
    if target == points.num_points:
        return points
    rows = []
    for b in range(points.batch_size):
        kb = keep[b].clone()
        missing = target - int(counts[b])
        if missing > 0:  # top up with this element's own dropped points, most confident first
            dropped = torch.nonzero(~kb).squeeze(-1)
            order = torch.argsort(points.confidence[b, dropped].detach(), descending=True, stable=True)
            kb[dropped[order[:missing]]] = True
        rows.append(torch.nonzero(kb).squeeze(-1))  # ascending: original order kept
    index = torch.stack(rows).to(points.device)  # (B, M')
    return take_points(points, index)


def take_points(points: PointSet, index: Tensor) -> PointSet:
    """The points at ``index`` ``(B, M')`` long (per batch element); the per-view fields are shared as they are.

    Used by :func:`apply_budget` and to subsample a point set (``pointweave bench``'s cost growth in M).
    """
    return points.take(index)
