"""SfM points as depth supervision for real training items (issue #17): ``--point-depth-weight``.

Real captures have no depth maps, only the SfM points their views observe; the loss compares the
context views' predicted depth with those points alone, and the items keep every point whatever the
input thinning shows the model.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.cli import main
from pipelines.training.data import Example, collate, flip_example
from pipelines.training.losses import LossConfig, NVSLoss
from pipelines.training.sparse_aug import SparseAugment, SparseDepthDataset


def _example(seed: int = 0, points: bool = True, V: int = 2, H: int = 16, W: int = 16) -> Example:
    g = torch.Generator().manual_seed(seed)
    sparse = torch.zeros(V, H, W)
    if points:
        idx = torch.randperm(V * H * W, generator=g)[:20]
        sparse.view(-1)[idx] = 0.5 + 3.0 * torch.rand(20, generator=g)
    return Example(context_images=torch.rand(V, 3, H, W, generator=g), context_K=torch.eye(3).expand(V, 3, 3),
                   context_w2c=torch.eye(4).expand(V, 4, 4), context_near=torch.full((V,), 0.4),
                   context_far=torch.full((V,), 8.0), context_depth=None,
                   target_images=torch.rand(1, 3, H, W, generator=g), target_K=torch.eye(3)[None],
                   target_w2c=torch.eye(4)[None], target_near=torch.full((1,), 0.4), target_far=torch.full((1,), 8.0),
                   target_depth=None, scale=1.0, regime="scene", item_id=seed,
                   context_sparse=sparse.clone() if points else None, context_points=sparse if points else None)


def _loss(weight: float, pred_depth: torch.Tensor, batch) -> tuple[torch.Tensor, dict]:
    nvs = NVSLoss(LossConfig(perceptual_weight=0.0, point_depth_weight=weight))
    image = batch.target_images.clone()
    out = SimpleNamespace(image=image, depth=None, points=SimpleNamespace(depths=pred_depth))
    return nvs(out, batch)


def test_point_loss_is_the_capped_relative_error_over_the_points_alone():
    batch = collate([_example(0), _example(1, points=False)])
    pts = batch.context_points
    assert pts.shape == (2, 2, 16, 16) and not pts[1].any()  # an item without points is all zeros
    known = pts > 0
    pred = torch.where(known, pts * 1.1, torch.full_like(pts, 2.0))  # 10 % too far everywhere ...
    flat = pred.view(-1)
    first, second = torch.nonzero(known.view(-1))[:2, 0]
    flat[first] = pts.view(-1)[first] * 10.0  # ... but one outlier 10x too far
    flat[second] = pts.view(-1)[second]  # and one exact
    pred = pred.clone().requires_grad_(True)
    loss, parts = _loss(0.5, pred, batch)
    rel = torch.full((int(known.sum()),), 1.0 - 1.0 / 1.1)
    rel[0], rel[1] = 0.2, 0.0  # the outlier is capped (1 - 1/10 = 0.9 > 0.2)
    assert parts["point_inv_depth_l1"] == pytest.approx(float(rel.mean()), rel=1e-5)
    assert float(loss) == pytest.approx(0.5 * float(rel.mean()), rel=1e-5)  # the image L1 is 0 here
    loss.backward()
    grad = pred.grad.view(-1)
    assert grad[first] == 0 and not bool(grad[~known.view(-1)].any())  # no pull from an outlier or a pixel
    inliers = known.view(-1).clone()
    inliers[first] = inliers[second] = False
    assert bool((grad[inliers] > 0).all())  # too far: the loss pushes every inlier nearer


@settings(max_examples=25, deadline=None)
@given(log_scale=st.floats(-2, 3), seed=st.integers(0, 1000))
def test_point_loss_vanishes_on_exact_depth_and_is_finite_at_any_scale(log_scale, seed):
    # training depths are in the normalized frame (LagerNVS and the near guard): 1e-2 to 1e3 covers them;
    # below ~1e-6 the loss's clamp of the prediction, there against division by zero, takes over
    example = _example(seed)
    scale = 10.0 ** log_scale
    example = dataclasses.replace(example, context_points=example.context_points * scale)
    batch = collate([example])
    exact = torch.where(batch.context_points > 0, batch.context_points, torch.full_like(batch.context_points, scale))
    loss, parts = _loss(1.0, exact, batch)
    assert parts["point_inv_depth_l1"] == pytest.approx(0.0, abs=1e-5)
    off, parts = _loss(1.0, exact * 1.1, batch)
    assert torch.isfinite(off) and parts["point_inv_depth_l1"] > 0


def test_no_points_or_no_weight_means_no_term():
    for batch, weight in ((collate([_example(0, points=False)]), 1.0), (collate([_example(0)]), 0.0)):
        _, parts = _loss(weight, torch.ones(1, 2, 16, 16), batch)
        assert "point_inv_depth_l1" not in parts


def test_input_thinning_never_touches_the_supervision_points():
    class Items(torch.utils.data.Dataset):
        def __getitem__(self, i):
            return _example(int(i))

        def __len__(self):
            return 50

    ds = SparseDepthDataset(Items(), SparseAugment(drop_all=0.5, keep_min=0.2))
    items = [ds[i] for i in range(20)]
    assert any(e.context_sparse is None for e in items)
    for i, e in enumerate(items):
        assert torch.equal(e.context_points, _example(i).context_points)
        if e.context_sparse is not None:  # the input is a subset of the supervision
            assert bool(((e.context_sparse == 0) | (e.context_sparse == e.context_points)).all())
    flipped = flip_example(items[0])
    assert torch.equal(flipped.context_points, items[0].context_points.flip(-1))


def test_train_cli_offers_the_point_weight_with_a_range():
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--point-depth-weight", "-1"])
    assert exit_info.value.code == 2
