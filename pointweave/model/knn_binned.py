"""Exact K nearest projections by screen-space binning (the ``"binned"`` backend of :mod:`.knn`).

The in-front points are binned into square screen tiles (sorted by tile, then by point index).
Each query visits the tiles in Chebyshev rings around its own tile, keeping the K smallest
(distance, index) pairs, and stops once the K-th distance is strictly below the distance from
the query to everything not yet visited (the border of the visited block; the outermost tiles
extend to infinity, so points far outside the grid are still found). Ties therefore resolve
exactly as brute force does: float64 ``(u_q − u_j)² + (v_q − v_j)²`` (no fused multiply-add),
then the lower index.

The search runs in C (:mod:`.kernels`); without a compiler the caller falls back to cKDTree.
"""

from __future__ import annotations

import ctypes

import numpy as np

from . import kernels

__all__ = ["BinnedIndex", "available"]

_SOURCE = r"""
#include <stdint.h>
#include <math.h>

static inline int lex_less(double da, int64_t ia, double db, int64_t ib) {
    return da < db || (da == db && ia < ib);
}

/* queries (n, 2) float64; points (m, 2) float64 sorted by cell, pid (m) their original indices,
   cell_start (nx*ny + 1); out_idx (n, k) int64, out_count (n) int32 (valid slots, a prefix). */
void knn_binned(const double *queries, int64_t q0, int64_t q1, int k,
                const double *pts, const int64_t *pid, const int64_t *cell_start,
                int nx, int ny, double ox, double oy, double tile,
                double *work_d, int64_t *work_i, int64_t *out_idx, int32_t *out_count) {
    for (int64_t q = q0; q < q1; ++q) {
        const double qx = queries[2 * q], qy = queries[2 * q + 1];
        double *d = work_d;
        int64_t *id = work_i;
        double fx = (qx - ox) / tile, fy = (qy - oy) / tile;
        int cx = 0, cy = 0;
        if (fx == fx) cx = fx <= 0 ? 0 : (fx >= nx - 1 ? nx - 1 : (int)fx);
        if (fy == fy) cy = fy <= 0 ? 0 : (fy >= ny - 1 ? ny - 1 : (int)fy);
        int cnt = 0;
        for (int r = 0;; ++r) {
            int i0 = cx - r, i1 = cx + r, j0 = cy - r, j1 = cy + r;
            for (int j = j0; j <= j1; ++j) {
                if (j < 0 || j >= ny) continue;
                /* the ring: full first and last rows, only its two ends in between */
                const int step = (j == j0 || j == j1) ? 1 : 2 * r;
                for (int i = i0; i <= i1; i += step) {
                    if (i < 0 || i >= nx) continue;
                    const int64_t c = (int64_t)j * nx + i;
                    for (int64_t p = cell_start[c]; p < cell_start[c + 1]; ++p) {
                        const double dx = qx - pts[2 * p], dy = qy - pts[2 * p + 1];
                        const double d2 = dx * dx + dy * dy;
                        const int64_t pi = pid[p];
                        int pos;
                        if (cnt < k) pos = cnt++;
                        else if (lex_less(d2, pi, d[k - 1], id[k - 1])) pos = k - 1;
                        else continue;
                        while (pos > 0 && lex_less(d2, pi, d[pos - 1], id[pos - 1])) {
                            d[pos] = d[pos - 1]; id[pos] = id[pos - 1]; --pos;
                        }
                        d[pos] = d2; id[pos] = pi;
                    }
                }
            }
            if (i0 <= 0 && j0 <= 0 && i1 >= nx - 1 && j1 >= ny - 1) break;  /* every tile visited */
            if (cnt == k) {
                const double bx0 = i0 <= 0 ? -INFINITY : ox + i0 * tile;
                const double bx1 = i1 >= nx - 1 ? INFINITY : ox + (i1 + 1) * tile;
                const double by0 = j0 <= 0 ? -INFINITY : oy + j0 * tile;
                const double by1 = j1 >= ny - 1 ? INFINITY : oy + (j1 + 1) * tile;
                double b = qx - bx0;
                if (bx1 - qx < b) b = bx1 - qx;
                if (qy - by0 < b) b = qy - by0;
                if (by1 - qy < b) b = by1 - qy;
                /* strictly closer than anything unvisited (with a margin for the rounding of d2) */
                if (b > 0 && d[k - 1] < b * b * (1.0 - 1e-12)) break;
            }
        }
        for (int s = 0; s < cnt; ++s) out_idx[q * k + s] = id[s];
        for (int s = cnt; s < k; ++s) out_idx[q * k + s] = 0;
        out_count[q] = cnt;
    }
}
"""

_P = ctypes.c_void_p
_SIGS = {"knn_binned": (None, [_P, ctypes.c_int64, ctypes.c_int64, ctypes.c_int, _P, _P, _P, ctypes.c_int,
                               ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_double, _P, _P, _P, _P])}


def _lib():
    # no fused multiply-add: (du² + dv²) must round exactly as numpy's brute force does
    return kernels.load("knn_binned", _SOURCE, _SIGS, flags=("-ffp-contract=off",))


def available() -> bool:
    """True when the C search compiled (else callers use another backend)."""
    return _lib() is not None


class BinnedIndex:
    """Binned in-front points of one camera.

    Args:
        pts: ``(m, 2)`` float64 projections of the valid points; ids: ``(m,)`` int64 their indices (ascending).
        extent: ``(u0, v0, u1, v1)`` the screen region to tile (the queries' region, e.g. the image);
            None: the points' 1st–99th percentile box. Points and queries outside it are still exact.
        points_per_tile: target mean number of points per tile.
    """

    MAX_TILES = 1 << 16

    def __init__(self, pts: np.ndarray, ids: np.ndarray, extent: tuple[float, float, float, float] | None = None,
                 points_per_tile: float = 4.0):
        m = len(ids)
        if extent is None and m:
            lo = np.percentile(pts, 1, axis=0)
            hi = np.percentile(pts, 99, axis=0)
            extent = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        elif extent is None:
            extent = (0.0, 0.0, 1.0, 1.0)
        u0, v0, u1, v1 = (float(e) for e in extent)
        w, h = max(u1 - u0, 1e-9), max(v1 - v0, 1e-9)
        if m:
            inside = ((pts[:, 0] >= u0) & (pts[:, 0] <= u1) & (pts[:, 1] >= v0) & (pts[:, 1] <= v1)).sum()
        else:
            inside = 0
        tiles = min(self.MAX_TILES, max(1.0, max(int(inside), 1) / points_per_tile))
        tile = max(np.sqrt(w * h / tiles), 1e-9)
        self.nx = int(min(max(1, np.ceil(w / tile)), 4096))
        self.ny = int(min(max(1, np.ceil(h / tile)), 4096))
        self.ox, self.oy, self.tile = u0, v0, float(tile)
        if m:
            cx = np.clip(np.floor((pts[:, 0] - u0) / tile), 0, self.nx - 1).astype(np.int64)
            cy = np.clip(np.floor((pts[:, 1] - v0) / tile), 0, self.ny - 1).astype(np.int64)
            cell = cy * self.nx + cx
            order = np.argsort(cell, kind="stable")  # stable: index order within a tile
            self.pts = np.ascontiguousarray(pts[order], dtype=np.float64)
            self.pid = np.ascontiguousarray(ids[order], dtype=np.int64)
            counts = np.bincount(cell, minlength=self.nx * self.ny)
        else:
            self.pts = np.zeros((0, 2), np.float64)
            self.pid = np.zeros(0, np.int64)
            counts = np.zeros(self.nx * self.ny, np.int64)
        self.cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def query(self, q: np.ndarray, k: int, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``(n, 2)`` float64 queries -> indices ``(n, k)`` int64 (0 in empty slots) and mask ``(n, k)`` bool."""
        lib = _lib()
        if lib is None:
            raise RuntimeError("binned KNN kernel unavailable")
        q = np.ascontiguousarray(q, dtype=np.float64)
        n = q.shape[0]
        idx = np.zeros((n, k), np.int64)
        count = np.zeros(n, np.int32)
        if n == 0:
            return idx, np.zeros((n, k), bool)

        def run(s: int, e: int) -> None:
            wd = np.empty(k, np.float64)
            wi = np.empty(k, np.int64)
            lib.knn_binned(q.ctypes.data, s, e, k, self.pts.ctypes.data, self.pid.ctypes.data,
                           self.cell_start.ctypes.data, self.nx, self.ny, self.ox, self.oy, self.tile,
                           wd.ctypes.data, wi.ctypes.data, idx.ctypes.data, count.ctypes.data)

        kernels.parallel_ranges(n, threads, run)
        mask = np.arange(k)[None, :] < count[:, None]
        return idx, mask
