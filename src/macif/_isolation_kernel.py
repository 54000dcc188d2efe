"""Compiled (numba) parts of the stem isolation (:mod:`macif.isolation`): the surface normals
of the voxel centroids (exact k-nearest neighbours on a lattice, covariances, a 3 x 3 Jacobi
eigen-solve), and the vote of the circle Hough transform with its 3 x 3 sums and 7 x 7 peaks.

Every voting point of a slab votes for the accumulator cells along its horizontal normal at
every radius, on both sides; in numpy that built three temporary arrays of points x radii x 2
per side, which took most of the isolation's time. Here one loop adds the votes, with the same
float32 arithmetic, so the accumulator is the same, vote for vote. The neighbour search and the
sums replace scipy's KD-tree and ``uniform_filter`` (the same neighbours and counts): a pool
worker that fits stems then never imports scipy's spatial and ndimage packages (a third of a
second of CPU at each worker's start), and the search is 1.5x faster than the KD-tree on the
centroids.

Imported on first use, so ``import macif`` does not load numba; ``cache=True`` keeps the machine
code between runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._jit import JIT, insert_ranked, smallest_eigenpair


@njit(**JIT)
def vote_centres(at, normal_xy, steps_cells, nx, ny):  # pragma: no cover - compiled
    """Votes per cell (flat, ``nx * ny``) of the points at ``at`` (float32, cell units) along
    their normals ``normal_xy`` at the distances ``steps_cells`` (cell units) on both sides;
    votes outside the ``nx`` x ``ny`` lattice are dropped."""
    acc = np.zeros(nx * ny)
    for i in range(at.shape[0]):
        for j in range(steps_cells.shape[0]):
            along_x = np.float32(normal_xy[i, 0] * steps_cells[j])
            along_y = np.float32(normal_xy[i, 1] * steps_cells[j])
            for sign in (np.float32(1.0), np.float32(-1.0)):
                ix = math.floor(at[i, 0] + sign * along_x)
                iy = math.floor(at[i, 1] + sign * along_y)
                if 0 <= ix < nx and 0 <= iy < ny:
                    acc[ix * ny + iy] += 1.0
    return acc


@njit(**JIT)
def _covariance(points, neighbours, q, cov, mean):  # pragma: no cover - compiled
    """Covariance (3, 3, divided by k) of the points ``neighbours[q]`` indexes, into ``cov``:
    the mean of the products less the product of the means (sums in the neighbours' order)."""
    k = neighbours.shape[1]
    for a in range(3):
        s = 0.0
        for t in range(k):
            s += points[neighbours[q, t], a]
        mean[a] = s / k
    for a in range(3):
        for b in range(a, 3):
            s = 0.0
            for t in range(k):
                p = neighbours[q, t]
                s += points[p, a] * points[p, b]
            cov[a, b] = s / k - mean[a] * mean[b]
            cov[b, a] = cov[a, b]


#: Most cells of :func:`nearest_neighbours`' lattice (its cells grow beyond this): 16 MiB of offsets.
_MAX_LATTICE_CELLS = 2**21


@njit(**JIT)
def nearest_neighbours(points, query, k, cell):  # pragma: no cover - compiled
    """Indices (m, k) of the ``k`` nearest of ``points`` (n, 3, finite; ``k <= n``) to each
    point ``query`` (m,) indexes, nearest first, ties to the lower index: exact, as a KD-tree
    query gives them.

    The points are binned in a lattice of cubic cells of side ``cell`` (larger when the lattice
    would exceed :data:`_MAX_LATTICE_CELLS`); each query scans the cells around its own in
    cubes of growing half-width R cells until its k-th distance is at most ``R * cell``: no
    point outside the cube is nearer. Any ``cell`` gives the same neighbours; about the k-th
    neighbour distance is fastest.
    """
    n = points.shape[0]
    lo = np.empty(3)
    span = np.empty(3)
    for a in range(3):
        lo[a] = points[:, a].min()
        span[a] = points[:, a].max() - lo[a]
    while (span[0] / cell + 1) * (span[1] / cell + 1) * (span[2] / cell + 1) > _MAX_LATTICE_CELLS:
        cell *= 2.0
    nx = int(span[0] / cell) + 1
    ny = int(span[1] / cell) + 1
    nz = int(span[2] / cell) + 1
    cell_of = np.empty(n, dtype=np.int64)
    for j in range(n):
        ix = int((points[j, 0] - lo[0]) / cell)
        iy = int((points[j, 1] - lo[1]) / cell)
        iz = int((points[j, 2] - lo[2]) / cell)
        cell_of[j] = (ix * ny + iy) * nz + iz
    order = np.argsort(cell_of, kind="mergesort")  # stable: a cell's points by index
    start = np.zeros(nx * ny * nz + 1, dtype=np.int64)
    for j in range(n):
        start[cell_of[j] + 1] += 1
    for c in range(nx * ny * nz):
        start[c + 1] += start[c]
    xyz = np.empty((n, 3))  # the points in cell order, for contiguous scans
    for t in range(n):
        for a in range(3):
            xyz[t, a] = points[order[t], a]
    m = len(query)
    out = np.empty((m, k), dtype=np.int64)
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    widest = max(nx, max(ny, nz))
    for q in range(m):
        qx = points[query[q], 0]
        qy = points[query[q], 1]
        qz = points[query[q], 2]
        cx = int((qx - lo[0]) / cell)
        cy = int((qy - lo[1]) / cell)
        cz = int((qz - lo[2]) / cell)
        found = 0
        radius = 0
        while True:
            for ix in range(max(cx - radius, 0), min(cx + radius, nx - 1) + 1):
                for iy in range(max(cy - radius, 0), min(cy + radius, ny - 1) + 1):
                    on_shell = abs(ix - cx) == radius or abs(iy - cy) == radius
                    for iz in range(max(cz - radius, 0), min(cz + radius, nz - 1) + 1):
                        if not on_shell and abs(iz - cz) != radius:
                            continue  # inside the cube scanned before
                        c = (ix * ny + iy) * nz + iz
                        for t in range(start[c], start[c + 1]):
                            ex = xyz[t, 0] - qx
                            ey = xyz[t, 1] - qy
                            ez = xyz[t, 2] - qz
                            d = ex * ex + ey * ey + ez * ez
                            j = order[t]
                            if found == k and not (
                                d < best_d[k - 1] or (d == best_d[k - 1] and j < best_i[k - 1])
                            ):
                                continue
                            found = insert_ranked(best_d, best_i, found, d, j)
            reach = radius * cell * (1.0 - 1e-9)  # margin for the rounding of the cell indices
            if (found == k and best_d[k - 1] <= reach * reach) or radius >= widest:
                break
            radius += 1
        for u in range(k):
            out[q, u] = best_i[u]
    return out


@njit(**JIT)
def neighbourhood_normals(points, neighbours):  # pragma: no cover - compiled
    """Unit normals (m, 3) and surface variations (m,) of the neighbourhoods ``neighbours``
    (m, k) indexes into ``points``: each covariance's eigenvector of the smallest eigenvalue,
    and that eigenvalue over the sum of the three (Pauly et al. 2002), without numpy's
    (m, 3, 3) arrays and batched ``eigh``."""
    m = neighbours.shape[0]
    normals = np.empty((m, 3))
    variation = np.empty(m)
    cov = np.empty((3, 3))
    vec = np.empty((3, 3))
    mean = np.empty(3)
    for q in range(m):
        _covariance(points, neighbours, q, cov, mean)
        low, trace = smallest_eigenpair(cov, vec)
        variation[q] = low / max(trace, 1e-30)
        for i in range(3):
            normals[q, i] = vec[i, 0]
    return normals, variation


@njit(**JIT)
def _box_maximum(a, half):  # pragma: no cover - compiled
    """Maximum over each cell's ``2 half + 1`` neighbours along the first axis of ``a`` (2-D),
    cells beyond the ends counting as 0 (row by row, so the loops vectorise)."""
    n, m = a.shape
    out = a.copy()
    for d in range(1, half + 1):
        for i in range(n):
            for j in range(m):
                below = a[i - d, j] if i >= d else 0.0
                above = a[i + d, j] if i + d < n else 0.0
                out[i, j] = max(out[i, j], max(below, above))
    return out


@njit(**JIT)
def box_sums(acc):  # pragma: no cover - compiled
    """Sum over each cell's 3 x 3 box of ``acc`` (2-D vote counts), cells outside the lattice
    counting as 0: exact for counts (integers below 2**53), one pass per axis."""
    n, m = acc.shape
    rows = acc.copy()
    for i in range(n):
        if i > 0:
            for j in range(m):
                rows[i, j] += acc[i - 1, j]
        if i + 1 < n:
            for j in range(m):
                rows[i, j] += acc[i + 1, j]
    out = rows.copy()
    for i in range(n):
        for j in range(1, m):
            out[i, j] += rows[i, j - 1]
        for j in range(m - 1):
            out[i, j] += rows[i, j + 1]
    return out


@njit(**JIT)
def local_peaks(acc, half):  # pragma: no cover - compiled
    """Cells of ``acc`` (2-D, no NaN) that are positive and equal to the maximum of their
    ``(2 half + 1)**2`` box, cells outside the lattice counting as 0: the cells of
    ``(acc == scipy.ndimage.maximum_filter(acc, 2 half + 1, mode="constant")) & (acc > 0)``
    (a maximum is exact: the same cells)."""
    box = _box_maximum(_box_maximum(acc, half).T.copy(), half).T
    return (acc == box) & (acc > 0)


#: Relative distance to a band's edge within which a point's distance is taken from ``hypot``:
#: ``sqrt(dx**2 + dy**2)`` is within a few 1e-16 of it, so every count comes out as with hypot.
_NEAR_EDGE = 1e-12


@njit(**JIT)
def rim_counts(x, y, a, b, r, t):  # pragma: no cover - compiled
    """Points within ``t`` of the circle ``(a, b, r)`` and points ``t`` to ``3 t`` from it
    (distances as ``hypot`` gives them)."""
    inside = 0
    beside = 0
    for j in range(len(x)):
        dx = x[j] - a
        dy = y[j] - b
        d = math.sqrt(dx * dx + dy * dy)
        edge = min(abs(d - (r - t)), abs(d - (r + t)), abs(d - (r - 3 * t)), abs(d - (r + 3 * t)))
        if edge <= _NEAR_EDGE * max(d, r):
            d = math.hypot(dx, dy)
        e = abs(d - r)
        inside += e <= t
        beside += (e > t) & (e <= 3 * t)
    return inside, beside
