"""K nearest points by projection (§3.2 candidate sets N_i), exact and without an (H·W) × M matrix.

For one target camera, the points in front of it (z-depth > ``depth_eps``) are projected to the
image plane; for every query pixel centre the candidates are the K points whose projections
are nearest in pixel units. "Nearest" is defined exactly, so that every backend equals brute
force bit for bit:

* the distance is the float64 squared distance ``(u_q − u_j)² + (v_q − v_j)²``, computed from
  the float32 projections converted to float64, in that order of operations;
* ties are broken by point index: candidates are sorted by (distance, index);
* fewer than K points in front of the camera → the missing slots are masked (index 0,
  ``mask`` False), never NaN.

Backends (``"auto"`` picks by device):

* ``"binned"`` (CPU, the ``"auto"`` choice there): the points binned into screen tiles and a ring
  search per query in C (:mod:`.knn_binned`); it needs a C compiler at first use and falls back
  to ``"kdtree"`` (one warning line) without one.
* ``"kdtree"`` (CPU): scipy's cKDTree over the projected in-front points, queried with k = K + 1;
  rows where the (K+1)-th distance is within 1e-9 (relative) of the K-th are re-solved with a
  ball query of that radius, so ties at the K-th place are resolved by index like brute force.
* ``"torch"`` (any device, the CUDA path): brute force over pixel chunks of bounded size
  (``chunk_elems`` = pixels × points per chunk), ``topk`` plus an exact re-sort and a stable
  full sort only on the rare rows with a tie at the K-th place.

Only the index selection happens here, under ``no_grad``; the geometry that the attention
differentiates is recomputed from the gathered points.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["ProjectedPointIndex", "brute_force_knn", "squared_distances"]

_TIE_RTOL = 1e-9


def squared_distances(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(n, 2), (n, k, 2) or (m, 2)`` float64 -> squared distances, the one formula every path uses."""
    if points.ndim == 3:
        dx = queries[:, None, 0] - points[..., 0]
        dy = queries[:, None, 1] - points[..., 1]
    else:
        dx = queries[:, None, 0] - points[None, :, 0]
        dy = queries[:, None, 1] - points[None, :, 1]
    return dx * dx + dy * dy


def brute_force_knn(uv: Tensor, valid: Tensor, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Reference: the full (n × M) distance matrix, sorted by (distance, index). For tests only."""
    pts = uv.detach().cpu().double().numpy()
    ok = valid.detach().cpu().numpy().astype(bool)
    q = queries.detach().cpu().double().numpy()
    ids = np.nonzero(ok)[0]
    n = q.shape[0]
    idx = np.zeros((n, k), dtype=np.int64)
    mask = np.zeros((n, k), dtype=bool)
    if len(ids):
        d2 = squared_distances(q, pts[ids])
        order = np.lexsort((np.broadcast_to(ids, d2.shape), d2), axis=-1)[:, :k]
        kk = order.shape[1]
        idx[:, :kk] = ids[order]
        mask[:, :kk] = True
    return torch.from_numpy(idx), torch.from_numpy(mask)


class ProjectedPointIndex:
    """A search structure over one camera's projected in-front points.

    Args:
        uv: ``(M, 2)`` projected pixel coordinates (any float dtype, any device).
        valid: ``(M,)`` bool, True for points in front of the camera with finite projections.
        backend: ``"auto"``, ``"binned"``, ``"kdtree"`` or ``"torch"``.
        workers: threads for the cKDTree query (−1: all cores).
        chunk_elems: bound on queries × points per brute-force chunk (torch backend; default 2^22
            on the CPU, 2^24 on a GPU, i.e. 32 MiB / 128 MiB of float64 distances).
        extent: ``(u0, v0, u1, v1)`` screen region the queries cover (binned backend: the tiled
            region; default the points' own); the result never depends on it, only the speed.
    """

    def __init__(self, uv: Tensor, valid: Tensor, backend: str = "auto", workers: int = 1,
                 chunk_elems: int | None = None, extent: tuple[float, float, float, float] | None = None):
        if backend == "auto":
            # binned over cKDTree by measurement (templeRing shipped weights, 4 views, 7357 points, 256²
            # queries in 2048-pixel chunks, 1 thread, CPU time, 3 target views): K = 5: 25-31 ms against
            # 65-273 ms; K = 20: 68-72 ms against 173-217 ms, identical results
            backend = "binned" if uv.device.type == "cpu" else "torch"
        if backend == "binned":
            from . import knn_binned

            if not knn_binned.available():
                backend = "kdtree"  # kernels.load warned once
        if backend not in ("binned", "kdtree", "torch"):
            raise ValueError(f"unknown KNN backend {backend!r}")
        self.backend = backend
        self.device = uv.device
        self.workers = workers
        if chunk_elems is None:
            chunk_elems = 1 << 22 if uv.device.type == "cpu" else 1 << 24
        self.chunk_elems = chunk_elems
        with torch.no_grad():
            valid = valid & torch.isfinite(uv).all(-1)
            if backend in ("kdtree", "binned"):
                ok = valid.cpu().numpy().astype(bool)
                self.ids = np.nonzero(ok)[0].astype(np.int64)
                self.pts = uv.detach().cpu().double().numpy()[self.ids]
            if backend == "kdtree":
                from scipy.spatial import cKDTree

                self.tree = cKDTree(self.pts) if len(self.ids) else None
            elif backend == "binned":
                from .knn_binned import BinnedIndex

                self.binned = BinnedIndex(self.pts, self.ids, extent)
            else:
                self.ids_t = torch.nonzero(valid).squeeze(-1)  # ascending
                self.pts_t = uv.detach().to(torch.float64)[self.ids_t]
        self.num_points = len(self.ids) if backend != "torch" else int(self.ids_t.numel())

    # ------------------------------------------------------------------ public
    def query(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """Queries ``(n, 2)`` -> indices ``(n, k)`` long and mask ``(n, k)`` bool, on the index's device."""
        if k < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        with torch.no_grad():
            if self.backend == "binned":
                idx, mask = self.binned.query(queries.detach().cpu().double().numpy(), k, threads=self.workers)
                return torch.from_numpy(idx).to(self.device), torch.from_numpy(mask).to(self.device)
            if self.backend == "kdtree":
                idx, mask = self._query_kdtree(queries.detach().cpu().double().numpy(), k)
                return torch.from_numpy(idx).to(self.device), torch.from_numpy(mask).to(self.device)
            return self._query_torch(queries.detach().to(self.device, torch.float64), k)

    # ------------------------------------------------------------------ kd-tree
    def _query_kdtree(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        n = q.shape[0]
        m = len(self.ids)
        idx = np.zeros((n, k), dtype=np.int64)
        mask = np.zeros((n, k), dtype=bool)
        if m == 0 or n == 0:
            return idx, mask
        kk = min(k, m)
        kq = min(kk + 1, m)
        _, j = self.tree.query(q, k=kq, workers=self.workers)
        j = np.asarray(j).reshape(n, kq)
        d2 = squared_distances(q, self.pts[j])
        # the tree sorts by distance; rows with a tie (or a rounding-level misorder) are re-sorted
        # by (distance, index) — local index order is point index order
        unsorted = np.nonzero((d2[:, 1:] <= d2[:, :-1]).any(1))[0] if kq > 1 else np.zeros(0, np.int64)
        if len(unsorted):
            order = np.lexsort((j[unsorted], d2[unsorted]), axis=-1)
            j[unsorted] = np.take_along_axis(j[unsorted], order, -1)
            d2[unsorted] = np.take_along_axis(d2[unsorted], order, -1)
        if kq > kk:
            # a tie (or a near-tie the tree may have ordered by rounding) at the K-th place
            near_tie = d2[:, kk] <= d2[:, kk - 1] * (1 + _TIE_RTOL) + 1e-300
            rows = np.nonzero(near_tie)[0]
            if len(rows):
                radius = np.sqrt(d2[rows, kk - 1]) * (1 + 1e-6) + 1e-12
                balls = self.tree.query_ball_point(q[rows], radius, workers=self.workers)
                for r, cand in zip(rows, balls, strict=True):
                    cand = np.asarray(cand, dtype=np.int64)
                    dd = squared_distances(q[r:r + 1], self.pts[cand])[0]
                    o = np.lexsort((cand, dd))[:kk]
                    j[r, :kk] = cand[o]
        idx[:, :kk] = self.ids[j[:, :kk]]
        mask[:, :kk] = True
        return idx, mask

    # ------------------------------------------------------------------ torch brute force in chunks
    def _query_torch(self, q: Tensor, k: int) -> tuple[Tensor, Tensor]:
        n = q.shape[0]
        m = self.num_points
        idx = torch.zeros(n, k, dtype=torch.long, device=self.device)
        mask = torch.zeros(n, k, dtype=torch.bool, device=self.device)
        if m == 0 or n == 0:
            return idx, mask
        kk = min(k, m)
        step = max(1, self.chunk_elems // m)
        p = self.pts_t
        for s in range(0, n, step):
            qc = q[s:s + step]
            dx = qc[:, None, 0] - p[None, :, 0]
            dy = qc[:, None, 1] - p[None, :, 1]
            d2 = dx * dx + dy * dy  # (nc, m) float64, same formula as numpy
            vals, j = torch.topk(d2, kk, dim=1, largest=False, sorted=True)
            # exact (distance, index) order within the selection: sort by index, then stable by value
            o = torch.argsort(j, dim=1)
            j = torch.gather(j, 1, o)
            vals = torch.gather(vals, 1, o)
            o = torch.sort(vals, dim=1, stable=True).indices
            j = torch.gather(j, 1, o)
            # rows whose K-th distance is shared with an unselected point: stable full sort
            kth = vals.max(dim=1).values
            tie = (d2 <= kth[:, None]).sum(1) > kk
            if bool(tie.any()):
                rows = torch.nonzero(tie).squeeze(-1)
                full = torch.sort(d2[rows], dim=1, stable=True).indices[:, :kk]
                j[rows] = full
            idx[s:s + step, :kk] = self.ids_t[j]
            mask[s:s + step, :kk] = True
        return idx, mask
