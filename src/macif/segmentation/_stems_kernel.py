"""Compiled (numba) verticality of the stem detection (:func:`macif.segmentation.stems._verticality`).

Per point, the covariance of its neighbours (in coordinates local to the point, so nothing
cancels) and the eigenvector of its smallest eigenvalue (:func:`macif._jit.smallest_eigenpair`),
in one pass without numpy's (m, k, 3) gathers and batched ``eigh``: 0.03 s instead of 0.18-0.23 s
for the 63 000 stripe points of the 30 m TLS benchmark plot. Imported on first use, so
``import macif`` does not load numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._jit import JIT, smallest_eigenpair

#: Fewer neighbours than this within the radius: verticality 0.
MIN_NEIGHBOURS = 5


@njit(**JIT)
def block_verticality(points, distance, index, first):  # pragma: no cover - compiled
    """``1 - |n_z|`` of the points ``first, first + 1, ...`` (``n`` the smallest-variance
    direction of their neighbours), whose neighbours' distances and indices (m, k) a KD-tree
    query gave (``inf`` past the radius); 0 with fewer than :data:`MIN_NEIGHBOURS`."""
    m, k = index.shape
    out = np.zeros(m)
    local = np.empty((k, 3))
    cov = np.empty((3, 3))
    vec = np.empty((3, 3))
    mean = np.empty(3)
    for q in range(m):
        centre = first + q
        n = 0
        for t in range(k):
            if math.isfinite(distance[q, t]):
                j = index[q, t]
                for a in range(3):
                    local[n, a] = points[j, a] - points[centre, a]
                n += 1
        if n < MIN_NEIGHBOURS:
            continue
        for a in range(3):
            s = 0.0
            for t in range(n):
                s += local[t, a]
            mean[a] = s / n
        for a in range(3):
            for b in range(a, 3):
                s = 0.0
                for t in range(n):
                    s += local[t, a] * local[t, b]
                cov[a, b] = s / n - mean[a] * mean[b]
                cov[b, a] = cov[a, b]
        smallest_eigenpair(cov, vec)
        out[q] = 1.0 - abs(vec[2, 0])
    return out
