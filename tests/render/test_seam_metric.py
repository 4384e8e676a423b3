"""benchmarks/seam_metric.py: the seam band and its split into interior seam / coverage edge / one or more views."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

_SCRIPT = Path(__file__).parents[2] / "benchmarks" / "seam_metric.py"
_SPEC = importlib.util.spec_from_file_location("seam_metric", _SCRIPT)
seam_metric = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(seam_metric)


def _context(valid_a: torch.Tensor, valid_b: torch.Tensor) -> torch.Tensor:
    """Two retrieval views' validity ``(H, W)`` -> W ``(1, 10, H, W)`` (colour and occlusion random)."""
    H, W = valid_a.shape
    ctx = torch.rand(1, 10, H, W)
    ctx[:, 3], ctx[:, 8] = valid_a.float(), valid_b.float()
    return ctx


def test_a_footprint_edge_inside_the_other_view_is_interior_seam_on_both_sides():
    H, W, band = 20, 40, 2
    a = torch.ones(H, W, dtype=torch.bool)
    b = torch.zeros(H, W, dtype=torch.bool)
    b[:, 20:] = True  # view b's footprint ends at x = 20; view a covers everything
    ctx = _context(a, b)
    mask = seam_metric.band_mask(ctx, band)
    assert mask[0, :, 18:22].all() and not mask[0, :, :17].any() and not mask[0, :, 23:].any()
    parts = seam_metric.split_band(ctx, mask, band)
    assert torch.equal(parts["interior"], mask) and not parts["edge"].any() and not parts["uncovered"].any()
    assert parts["interior_one_view"][0, :, 18:20].all() and parts["interior_more_views"][0, :, 20:22].all()
    assert not (parts["interior_one_view"] & parts["interior_more_views"]).any()
    assert torch.equal(parts["interior_one_view"] | parts["interior_more_views"], parts["interior"])
    assert parts["rest_one_view"][0, :, :17].all() and parts["rest_more_views"][0, :, 23:].all()


def test_the_band_next_to_pixels_no_view_sees_is_coverage_edge():
    H, W, band = 20, 40, 2
    a = torch.ones(H, W, dtype=torch.bool)
    a[:, :10] = False  # nothing sees x < 10
    b = a.clone()
    ctx = _context(a, b)
    mask = seam_metric.band_mask(ctx, band)
    parts = seam_metric.split_band(ctx, mask, band)
    assert parts["uncovered"][0, :, :10].all() and not parts["uncovered"][0, :, 10:].any()
    assert parts["edge"].any() and torch.equal(parts["edge"], mask) and not parts["interior"].any()
    # the covered pixels outside the band are the rest, split by how many views see them
    assert torch.equal(~mask & ~parts["uncovered"], parts["rest_one_view"] | parts["rest_more_views"])
    assert not parts["rest_one_view"].any()


def test_db_pools_squared_error_and_says_none_for_no_pixels():
    assert seam_metric.db(0.0, 0) is None
    assert abs(seam_metric.db(4 * 0.01, 4) - 20.0) < 1e-9


_BORDER = Path(__file__).parents[2] / "benchmarks" / "border_depth.py"
_BSPEC = importlib.util.spec_from_file_location("border_depth", _BORDER)
border_depth = importlib.util.module_from_spec(_BSPEC)
_BSPEC.loader.exec_module(border_depth)


def test_border_distance_is_zero_on_the_border_and_grows_inward():
    d = border_depth.border_distance(6, 9)
    assert d[0].eq(0).all() and d[:, 0].eq(0).all() and d[-1].eq(0).all() and d[:, -1].eq(0).all()
    assert int(d.max()) == 2 and int(d[2, 4]) == 2 and int(d[1, 1]) == 1


def test_binned_errors_put_each_point_in_the_bin_of_its_border_distance():
    H, W = 80, 80
    distance = border_depth.border_distance(H, W)
    points = torch.zeros(1, H, W)
    pred = torch.ones(1, H, W)
    points[0, 0, 40], pred[0, 0, 40] = 2.0, 1.0  # on the border, 50 % off
    points[0, 40, 40] = 1.0  # the centre, exact
    points[0, 10, 40], pred[0, 10, 40] = 1.25, 1.0  # 10 px in, 20 % off
    bins = border_depth.binned_errors(pred, points, distance)
    assert set(bins) == {lo for lo, _ in border_depth.BINS}
    assert bins[0].tolist() == [0.5] and bins[32].tolist() == [0.0]
    assert bins[8].tolist() == [pytest.approx(0.2)] and bins[4].numel() == 0 and bins[16].numel() == 0
