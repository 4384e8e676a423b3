"""The binned KNN backend at the extremes: equal to brute force, ties and invalid points included."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pointweave.cameras import pixel_grid
from pointweave.model import knn_binned
from pointweave.model.knn import ProjectedPointIndex, brute_force_knn

pytestmark = pytest.mark.skipif(not knn_binned.available(), reason="no C compiler: the binned backend falls back")


def _check(uv: torch.Tensor, valid: torch.Tensor, queries: torch.Tensor, k: int, **kw) -> None:
    ref_idx, ref_mask = brute_force_knn(uv, valid, queries, k)
    idx, mask = ProjectedPointIndex(uv, valid, backend="binned", **kw).query(queries, k)
    assert torch.equal(mask, ref_mask)
    assert torch.equal(torch.where(mask, idx, 0), torch.where(ref_mask, ref_idx, 0))
    assert int(idx.min()) >= 0 and int(idx.max()) < max(uv.shape[0], 1)


_coord = st.one_of(
    st.floats(-20, 60, allow_nan=False, width=32),  # around a 40x32 image
    st.sampled_from([0.5, 1.5, 3.0, -0.5, 16.0]),  # exact pixel centres and lattice points: ties
    st.floats(-1e30, 1e30, allow_nan=False).map(lambda v: float(np.float32(v))),  # far outside
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pts=st.lists(st.tuples(_coord, _coord, st.booleans()), min_size=0, max_size=80),
       k=st.integers(1, 24), extent=st.sampled_from([None, (0.0, 0.0, 40.0, 32.0), (5.0, 5.0, 6.0, 6.0)]))
def test_binned_equals_brute_force(pts, k, extent):
    uv = torch.tensor([[p[0], p[1]] for p in pts], dtype=torch.float32).reshape(-1, 2)
    valid = torch.tensor([p[2] for p in pts], dtype=torch.bool).reshape(-1)
    queries = torch.cat([pixel_grid(8, 10).reshape(-1, 2) * 4, torch.tensor([[-1e6, 3.0], [1e31, -1e31]])])
    _check(uv, valid, queries, k, extent=extent)


@pytest.mark.parametrize("k", [1, 5, 20, 50])
def test_all_points_in_one_pixel_and_all_behind(k):
    uv = torch.full((30, 2), 7.25)
    queries = pixel_grid(16, 16).reshape(-1, 2)
    _check(uv, torch.ones(30, dtype=torch.bool), queries, k)  # 30 exact ties everywhere: lowest indices
    idx, mask = ProjectedPointIndex(uv, torch.zeros(30, dtype=torch.bool), backend="binned").query(queries, k)
    assert not mask.any() and idx.eq(0).all()  # everything behind the camera: all slots masked


def test_huge_coordinates_and_non_finite_projections():
    g = torch.Generator().manual_seed(0)
    uv = (torch.rand(400, 2, generator=g) - 0.5) * 1e7
    uv[:20] = torch.rand(20, 2, generator=g) * 16  # a few inside the image
    uv[20] = float("inf")
    uv[21, 0] = float("nan")
    queries = pixel_grid(16, 16).reshape(-1, 2)
    for k in (1, 20, 40):
        _check(uv, torch.ones(400, dtype=torch.bool), queries, k, extent=(0, 0, 16, 16))


def test_dense_clustered_points_like_a_render():
    """A cluster plus sparse background, K up to 32: the ring search stops early but exactly."""
    g = torch.Generator().manual_seed(1)
    uv = torch.cat([torch.randn(1200, 2, generator=g) * 4 + 15, torch.rand(150, 2, generator=g) * 32])
    uv = torch.round(uv * 2) / 2  # many equal distances
    valid = torch.rand(len(uv), generator=g) > 0.1
    queries = pixel_grid(32, 32).reshape(-1, 2)
    for k in (5, 20, 32):
        _check(uv, valid, queries, k, extent=(0, 0, 32, 32))
        _check(uv, valid, queries, k, workers=2)  # threads split the queries: same result


def test_falls_back_to_kdtree_without_the_kernel(monkeypatch):
    monkeypatch.setattr(knn_binned, "available", lambda: False)
    index = ProjectedPointIndex(torch.rand(50, 2) * 8, torch.ones(50, dtype=torch.bool), backend="auto")
    assert index.backend == "kdtree"
    assert np.all(index.query(pixel_grid(8, 8).reshape(-1, 2), 4)[1].numpy())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(order=st.permutations(list(range(64))), jumps=st.lists(st.tuples(_coord, _coord), max_size=6),
       k=st.integers(1, 24), seed=st.integers(0, 2**16))
def test_previous_query_bound_in_any_query_order(order, jumps, k, seed):
    """Each query skips points beyond the previous query's K-th distance + their separation: exact whatever
    the order (neighbours, repeats, far jumps, queries outside the image between them)."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.round(torch.rand(90, 2, generator=g) * 48) / 2  # lattice points: many ties
    valid = torch.rand(90, generator=g) > 0.2
    grid = pixel_grid(8, 8).reshape(-1, 2) * 3
    queries = torch.cat([grid[torch.tensor(order)], torch.tensor(jumps, dtype=torch.float32).reshape(-1, 2),
                         grid[:4], grid[:4]])  # the same query twice in a row: a zero shift
    _check(uv, valid, queries, k, extent=(0.0, 0.0, 24.0, 24.0))
