"""The candidate sets N_i (§3.2): exact K nearest projections, equal to brute force bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointweave.cameras import Cameras, look_at_w2c, pixel_grid
from pointweave.model.knn import ProjectedPointIndex, brute_force_knn
from pointweave.model.synthetic import intrinsics

BACKENDS = ["binned", "kdtree", "torch"]


def _check(uv: torch.Tensor, valid: torch.Tensor, queries: torch.Tensor, k: int, backend: str, **kw) -> None:
    ref_idx, ref_mask = brute_force_knn(uv, valid, queries, k)
    index = ProjectedPointIndex(uv, valid, backend=backend, **kw)
    idx, mask = index.query(queries, k)
    assert torch.equal(mask, ref_mask)
    assert torch.equal(torch.where(mask, idx, 0), torch.where(ref_mask, ref_idx, 0))
    # masked slots still hold a usable index (0), never garbage
    assert int(idx.min()) >= 0 and int(idx.max()) < max(uv.shape[0], 1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_points_equal_brute_force(backend, seed):
    g = torch.Generator().manual_seed(seed)
    M = 600
    uv = torch.rand(M, 2, generator=g) * torch.tensor([48.0, 40.0]) - 4  # some outside the image
    valid = torch.rand(M, generator=g) > 0.2  # 20 % "behind the camera"
    queries = pixel_grid(40, 48).reshape(-1, 2)
    for k in (1, 5, 20):
        _check(uv, valid, queries, k, backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_ties_are_broken_by_index(backend):
    # points on the pixel-centre lattice and duplicates: many exactly equal distances
    g = torch.Generator().manual_seed(3)
    base = pixel_grid(12, 12).reshape(-1, 2)
    uv = torch.cat([base, base[torch.randperm(len(base), generator=g)[:60]], base + 0.5, base[:30]])
    uv = uv[torch.randperm(len(uv), generator=g)]
    valid = torch.ones(len(uv), dtype=torch.bool)
    valid[::7] = False
    queries = torch.cat([pixel_grid(12, 12).reshape(-1, 2), pixel_grid(12, 12).reshape(-1, 2) + 0.5])
    for k in (1, 2, 4, 9, 20):
        _check(uv, valid, queries, k, backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_k_larger_than_points_and_no_points(backend):
    uv = torch.tensor([[1.0, 1.0], [3.0, 2.0], [0.5, 7.0]])
    queries = pixel_grid(6, 6).reshape(-1, 2)
    valid = torch.tensor([True, False, True])
    _check(uv, valid, queries, 20, backend)
    idx, mask = ProjectedPointIndex(uv, valid, backend=backend).query(queries, 20)
    assert mask.sum(1).eq(2).all()
    none = torch.zeros(3, dtype=torch.bool)
    idx, mask = ProjectedPointIndex(uv, none, backend=backend).query(queries, 5)
    assert not mask.any() and idx.eq(0).all()


def test_torch_backend_chunking_does_not_change_the_result():
    g = torch.Generator().manual_seed(4)
    uv = torch.rand(300, 2, generator=g) * 30
    valid = torch.ones(300, dtype=torch.bool)
    q = pixel_grid(30, 30).reshape(-1, 2)
    a = ProjectedPointIndex(uv, valid, backend="torch", chunk_elems=1 << 22).query(q, 7)
    b = ProjectedPointIndex(uv, valid, backend="torch", chunk_elems=1000).query(q, 7)  # 3 queries a chunk
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_projected_scene_with_points_behind_the_camera(backend):
    """Random 3D points around a camera: candidates are the in-front points nearest in projection."""
    g = torch.Generator().manual_seed(5)
    H, W = 24, 32
    K = intrinsics(H, W, 70.0).float()
    w2c = look_at_w2c(torch.tensor([0.1, 0.0, -1.0]), torch.tensor([0.0, 0.0, 3.0])).float()
    cam = Cameras(K, w2c, H, W)
    pts = torch.randn(2000, 3, generator=g) * 2 + torch.tensor([0.0, 0.0, 1.0])  # many behind
    uv, z = cam.project(pts)
    front = z > 1e-6
    assert (~front).sum() > 200
    queries = pixel_grid(H, W).reshape(-1, 2)
    _check(uv, front, queries, 20, backend)
    idx, mask = ProjectedPointIndex(uv, front, backend=backend).query(queries, 20)
    assert bool(front[idx[mask]].all())


def test_kdtree_matches_numpy_lexsort_definition():
    """The documented definition: float64 (du² + dv²), then index."""
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [2.0, 2.0]])
    q = torch.tensor([[0.0, 0.0], [0.5, 0.5]])
    idx, mask = ProjectedPointIndex(uv, torch.ones(5, dtype=torch.bool), backend="kdtree").query(q, 3)
    assert idx[0].tolist() == [0, 1, 2]  # 1, 2, 3 tie at distance 1: lowest indices win
    assert idx[1].tolist() == [0, 1, 2]  # 0, 1, 2 tie at distance 0.5
    d = np.array([0.5, 0.5, 0.5, 2.5, 4.5])
    assert np.argsort(d, kind="stable")[:3].tolist() == idx[1].tolist()
