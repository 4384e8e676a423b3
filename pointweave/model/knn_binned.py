"""Exact K nearest projections by screen-space binning (the ``"binned"`` backend of :mod:`.knn`).

The in-front points are binned into square screen tiles (sorted by tile, then by point index).
Each query visits the tiles in Chebyshev rings around its own tile, keeping the K smallest
(distance, index) pairs, and stops once the K-th distance is strictly below the distance from
the query to everything not yet visited (the border of the visited block; the outermost tiles
extend to infinity, so points far outside the grid are still found). Ties therefore resolve
exactly as brute force does: float64 ``(u_q − u_j)² + (v_q − v_j)²`` (no fused multiply-add),
then the lower index. A query skips, before the insertion, every point beyond the previous query's
K-th distance plus the two queries' separation (it cannot be among the K nearest, by the triangle
inequality): consecutive pixels then insert ~K candidates instead of ~5K. With that bound a query
scans just the block of tiles under the square [q ± √bound], which holds at least K points, in one
pass (its tiles in a row are one run of points); the ring search remains for the first query of a
range and as the fallback. templeRing, 256², K = 20, 1 thread, CPU time, side by side: ring search
108 ms a frame, + the skip 54 ms, + the one-block scan 33 ms.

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

/* insert the points [pa, pb) within the bound into the K best so far (d, id: sorted by (d2, index)) */
#define VISIT_RANGE(pa, pb)                                                             \
    for (int64_t p = (pa); p < (pb); ++p) {                                             \
        const double dx = qx - pts[2 * p], dy = qy - pts[2 * p + 1];                    \
        const double d2 = dx * dx + dy * dy;                                            \
        if (d2 > bound) continue;                                                       \
        const int64_t pi = pid[p];                                                      \
        int pos;                                                                        \
        if (cnt < k) pos = cnt++;                                                       \
        else if (lex_less(d2, pi, d[k - 1], id[k - 1])) pos = k - 1;                    \
        else continue;                                                                  \
        while (pos > 0 && lex_less(d2, pi, d[pos - 1], id[pos - 1])) {                  \
            d[pos] = d[pos - 1]; id[pos] = id[pos - 1]; --pos;                          \
        }                                                                               \
        d[pos] = d2; id[pos] = pi;                                                      \
    }
#define VISIT_TILE(c) VISIT_RANGE(cell_start[c], cell_start[(c) + 1])

static inline int tile_of(double v, double o, double tile, int n) {
    const double f = (v - o) / tile;
    return f <= 0 ? 0 : (f >= n - 1 ? n - 1 : (int)f);
}

/* queries (n, 2) float64; points (m, 2) float64 sorted by cell, pid (m) their original indices,
   cell_start (nx*ny + 1); row_pre (ny, nx+1) / col_pre (nx, ny+1): prefix counts of points along each
   tile row / column, so an empty stretch of a ring costs O(1); out_idx (n, k) int64, out_count (n) int32. */
void knn_binned(const double *queries, int64_t q0, int64_t q1, int k,
                const double *pts, const int64_t *pid, const int64_t *cell_start,
                const int64_t *row_pre, const int64_t *col_pre,
                int nx, int ny, double ox, double oy, double tile,
                double *work_d, int64_t *work_i, int64_t *out_idx, int32_t *out_count) {
    double pqx = 0.0, pqy = 0.0, pdk = INFINITY; /* the previous query and its K-th distance (squared) */
    for (int64_t q = q0; q < q1; ++q) {
        const double qx = queries[2 * q], qy = queries[2 * q + 1];
        double *d = work_d;
        int64_t *id = work_i;
        /* The previous query's K nearest lie within sqrt(pdk) + |q - q_prev| of this one (triangle
           inequality), so nothing farther can be among its K nearest: those points are skipped before
           the insertion, which was most of the search's time (neighbouring pixels: ~K survivors of the
           ~5K visited). The margin covers the rounding of d2; inf or NaN: no filter. */
        double bound = INFINITY;
        if (isfinite(pdk)) {
            const double sx = qx - pqx, sy = qy - pqy;
            const double r = sqrt(pdk) + sqrt(sx * sx + sy * sy);
            bound = r * r * (1.0 + 1e-9);
            if (!(bound >= 0)) bound = INFINITY;
        }
        int cnt = 0;
        if (bound < INFINITY) {
            /* every point within the bound lies in the block of tiles under the square [q ± sqrt(bound)]
               (widened past the rounding of the points' tile numbers), and at least K of them do: one
               scan of that block is exact. Its tiles in a row are consecutive cells, so one run of points. */
            const double rb = sqrt(bound) * (1.0 + 1e-6) +
                              1e-12 * (fabs(qx) + fabs(qy) + fabs(ox) + fabs(oy) + tile);
            const int ix0 = tile_of(qx - rb, ox, tile, nx), ix1 = tile_of(qx + rb, ox, tile, nx);
            const int iy0 = tile_of(qy - rb, oy, tile, ny), iy1 = tile_of(qy + rb, oy, tile, ny);
            for (int j = iy0; j <= iy1; ++j) {
                VISIT_RANGE(cell_start[(int64_t)j * nx + ix0], cell_start[(int64_t)j * nx + ix1 + 1])
            }
            if (cnt == k) goto found;
            cnt = 0; /* not reached in exact arithmetic; the ring search below decides */
            bound = INFINITY;
        }
        double fx = (qx - ox) / tile, fy = (qy - oy) / tile;
        int cx = 0, cy = 0;
        if (fx == fx) cx = fx <= 0 ? 0 : (fx >= nx - 1 ? nx - 1 : (int)fx);
        if (fy == fy) cy = fy <= 0 ? 0 : (fy >= ny - 1 ? ny - 1 : (int)fy);
        for (int r = 0;; ++r) {
            const int i0 = cx - r, i1 = cx + r, j0 = cy - r, j1 = cy + r;
            const int ia = i0 < 0 ? 0 : i0, ib = i1 >= nx ? nx - 1 : i1;
            /* the ring: rows j0 and j1 over [ia, ib], columns i0 and i1 over the rows between */
            for (int side = 0; side < 2; ++side) {
                const int j = side ? j1 : j0;
                if (j < 0 || j >= ny || (side && j1 == j0)) continue;
                const int64_t *rp = row_pre + (int64_t)j * (nx + 1);
                if (rp[ib + 1] == rp[ia]) continue;
                for (int i = ia; i <= ib; ++i) { const int64_t c = (int64_t)j * nx + i; VISIT_TILE(c) }
            }
            if (r > 0) {
                const int ja = j0 + 1 < 0 ? 0 : j0 + 1, jb = j1 - 1 >= ny ? ny - 1 : j1 - 1;
                for (int side = 0; side < 2 && ja <= jb; ++side) {
                    const int i = side ? i1 : i0;
                    if (i < 0 || i >= nx) continue;
                    const int64_t *cp = col_pre + (int64_t)i * (ny + 1);
                    if (cp[jb + 1] == cp[ja]) continue;
                    for (int j = ja; j <= jb; ++j) { const int64_t c = (int64_t)j * nx + i; VISIT_TILE(c) }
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
    found:
        pqx = qx; pqy = qy; pdk = cnt == k ? d[k - 1] : INFINITY;
        for (int s = 0; s < cnt; ++s) out_idx[q * k + s] = id[s];
        for (int s = cnt; s < k; ++s) out_idx[q * k + s] = 0;
        out_count[q] = cnt;
    }
}
"""

_P = ctypes.c_void_p
_SIGS = {"knn_binned": (None, [_P, ctypes.c_int64, ctypes.c_int64, ctypes.c_int, _P, _P, _P, _P, _P, ctypes.c_int,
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
        extent: ``(u0, v0, u1, v1)`` the queries' screen region (e.g. the image), tiled together with the
            points' 1st–99th percentile box; None: that box alone. Anything outside is still exact.
        points_per_tile: target mean number of points per tile.
    """

    MAX_SIDE = 1024

    def __init__(self, pts: np.ndarray, ids: np.ndarray, extent: tuple[float, float, float, float] | None = None,
                 points_per_tile: float = 4.0):
        m = len(ids)
        # the tiled region: the queries' extent and the points' own 1st-99th percentile box (the outermost
        # tiles extend to infinity and take the rest); tiles sized to the points' density in their box
        if m:
            lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
        else:
            lo, hi = np.zeros(2), np.ones(2)
        if extent is None:
            extent = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        u0, v0 = min(float(extent[0]), float(lo[0])), min(float(extent[1]), float(lo[1]))
        u1, v1 = max(float(extent[2]), float(hi[0])), max(float(extent[3]), float(hi[1]))
        w, h = max(u1 - u0, 1e-9), max(v1 - v0, 1e-9)
        box = max(float((hi[0] - lo[0]) * (hi[1] - lo[1])), 1e-18)
        tile = max(np.sqrt(box * points_per_tile / max(m, 1)), 1e-9)
        cols = int(min(max(1, np.ceil(w / tile)), self.MAX_SIDE))
        rows = int(min(max(1, np.ceil(h / tile)), self.MAX_SIDE))
        tile = max(tile, w / cols, h / rows)
        self.nx, self.ny = cols, rows
        self.ox, self.oy, self.tile = u0, v0, float(tile)
        if m:
            cx = np.clip(np.floor((pts[:, 0] - self.ox) / tile), 0, self.nx - 1).astype(np.int64)
            cy = np.clip(np.floor((pts[:, 1] - self.oy) / tile), 0, self.ny - 1).astype(np.int64)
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
        grid = counts.reshape(self.ny, self.nx)
        self.row_pre = np.ascontiguousarray(np.pad(np.cumsum(grid, 1), ((0, 0), (1, 0))), dtype=np.int64)
        self.col_pre = np.ascontiguousarray(np.pad(np.cumsum(grid.T, 1), ((0, 0), (1, 0))), dtype=np.int64)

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
                           self.cell_start.ctypes.data, self.row_pre.ctypes.data, self.col_pre.ctypes.data,
                           self.nx, self.ny, self.ox, self.oy, self.tile,
                           wd.ctypes.data, wi.ctypes.data, idx.ctypes.data, count.ctypes.data)

        kernels.parallel_ranges(n, threads, run)
        mask = np.arange(k)[None, :] < count[:, None]
        return idx, mask
