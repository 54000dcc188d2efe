"""Compiled (numba) vote of the stem isolation's circle Hough transform
(:func:`macif.isolation._slab_peaks`).

Every voting point of a slab votes for the accumulator cells along its horizontal normal at
every radius, on both sides; in numpy that built three temporary arrays of points x radii x 2
per side, which took most of the isolation's time. Here one loop adds the votes, with the same
float32 arithmetic, so the accumulator is the same, vote for vote.

Imported on first use, so ``import macif`` does not load numba; ``cache=True`` keeps the machine
code between runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._jit import JIT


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
def neighbourhood_covariances(points, neighbours):  # pragma: no cover - compiled
    """Covariance matrices (m, 3, 3) of the points ``neighbours`` (m, k) indexes, as numpy's
    ``einsum("nki,nkj->nij") / k - outer(mean, mean)`` computes them (sums in the neighbours'
    order), without the (m, k, 3) gather."""
    m, k = neighbours.shape
    out = np.empty((m, 3, 3))
    mean = np.empty(3)
    for q in range(m):
        for a in range(3):
            s = 0.0
            for t in range(k):
                s += points[neighbours[q, t], a]
            mean[a] = s / k
        for a in range(3):
            for b in range(3):
                s = 0.0
                for t in range(k):
                    p = neighbours[q, t]
                    s += points[p, a] * points[p, b]
                out[q, a, b] = s / k - mean[a] * mean[b]
    return out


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
