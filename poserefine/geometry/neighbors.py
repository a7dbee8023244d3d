"""Exact nearest neighbours between small 3-D point clouds, by a uniform grid searched in rings (compiled, numba).

L_geom asks, at every refinement step, for the nearest point of a ~2000-point cloud to each of ~2000 others, in both
directions. A SciPy KD-tree answers in about 1 ms per direction plus 0.35 ms to build; this grid in about half of
that, and it is exact: cells are searched ring by ring around the query's cell, and the search stops once the best
distance found is no larger than the distance from the query to the nearest unsearched cell. Without numba it falls back to the KD-tree (same answer).

Points are ``(N, 3)`` float arrays in any unit (the loss passes metres, camera frame).
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba

    _COMPILED = True
except Exception:  # a broken numba install must not break the loss: the KD-tree takes over
    numba = None
    _COMPILED = False

__all__ = ["PointGrid"]

_MAX_CELLS_PER_AXIS = 64


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if _COMPILED else fn


@_jit
def _build(points, origin, h, dims):  # pragma: no cover - compiled
    n = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    cell = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx = min(max(int((points[i, 0] - origin[0]) / h), 0), nx - 1)
        cy = min(max(int((points[i, 1] - origin[1]) / h), 0), ny - 1)
        cz = min(max(int((points[i, 2] - origin[2]) / h), 0), nz - 1)
        cell[i] = (cx * ny + cy) * nz + cz
    start = np.zeros(nx * ny * nz + 1, dtype=np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(nx * ny * nz):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return start, order


@_jit
def _gap(v, lo_cell, hi_cell, origin, h, n):  # pragma: no cover - compiled
    """Distance from coordinate ``v`` to the nearest cell outside ``[lo_cell, hi_cell]`` along one axis (inf where
    the grid ends)."""
    below = v - (origin + lo_cell * h) if lo_cell > 0 else np.inf
    above = (origin + (hi_cell + 1) * h) - v if hi_cell < n - 1 else np.inf
    return max(min(below, above), 0.0)


@_jit
def _query(points, start, order, origin, h, dims, queries, out):  # pragma: no cover - compiled
    nx, ny, nz = dims[0], dims[1], dims[2]
    max_ring = max(nx, max(ny, nz))
    for q in range(queries.shape[0]):
        x, y, z = queries[q, 0], queries[q, 1], queries[q, 2]
        cx = min(max(int(math.floor((x - origin[0]) / h)), 0), nx - 1)
        cy = min(max(int(math.floor((y - origin[1]) / h)), 0), ny - 1)
        cz = min(max(int(math.floor((z - origin[2]) / h)), 0), nz - 1)
        best, best_i = np.inf, -1
        for r in range(max_ring + 1):
            for ix in range(max(cx - r, 0), min(cx + r, nx - 1) + 1):
                for iy in range(max(cy - r, 0), min(cy + r, ny - 1) + 1):
                    shell = abs(ix - cx) == r or abs(iy - cy) == r
                    for iz in range(max(cz - r, 0), min(cz + r, nz - 1) + 1):
                        if not shell and abs(iz - cz) != r:
                            continue  # an inner cell, searched in an earlier ring
                        c = (ix * ny + iy) * nz + iz
                        for k in range(start[c], start[c + 1]):
                            p = order[k]
                            dx, dy, dz = points[p, 0] - x, points[p, 1] - y, points[p, 2] - z
                            d2 = dx * dx + dy * dy + dz * dz
                            if d2 < best or (d2 == best and p < best_i):
                                best, best_i = d2, p
            if best_i < 0:
                continue
            # every unsearched cell lies beyond the block searched so far: stop when the best is no farther than
            # the nearest such cell
            gap = min(_gap(x, cx - r, cx + r, origin[0], h, nx), min(_gap(y, cy - r, cy + r, origin[1], h, ny),
                                                                     _gap(z, cz - r, cz + r, origin[2], h, nz)))
            if best <= gap * gap:
                break
        out[q] = best_i


class PointGrid:
    """A fixed reference cloud prepared for nearest-neighbour queries.

    Args:
        points: ``(M, 3)`` reference points, ``M >= 1``.
    """

    def __init__(self, points: np.ndarray):
        points = np.ascontiguousarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f"need a non-empty (M, 3) cloud, got {points.shape}")
        self.points = points
        if not _COMPILED:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(points)
            return
        lo, hi = points.min(0), points.max(0)
        extent = float((hi - lo).max())
        # the spacing of n points over an extent^2 surface patch: about one point per cell the surface crosses
        # (measured on 2000-point surfaces: 2x larger cells are 20 % slower, 2x smaller ones 2x slower)
        h = max(extent / math.sqrt(len(points)), extent / _MAX_CELLS_PER_AXIS, 1e-12)
        self._origin = lo
        self._h = h
        self._dims = np.minimum(np.floor((hi - lo) / h).astype(np.int64) + 1, _MAX_CELLS_PER_AXIS)
        self._start, self._order = _build(points, self._origin, h, self._dims)

    def nearest(self, queries: np.ndarray) -> np.ndarray:
        """``(N,)`` int64 index of the nearest reference point of every query ``(N, 3)`` (ties: the lower index)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        if queries.ndim != 2 or queries.shape[1] != 3:
            raise ValueError(f"queries must be (N, 3), got {queries.shape}")
        if not _COMPILED:
            return self._tree.query(queries, k=1)[1].astype(np.int64)
        out = np.empty(len(queries), dtype=np.int64)
        _query(self.points, self._start, self._order, self._origin, self._h, self._dims, queries, out)
        return out
