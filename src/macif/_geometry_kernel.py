"""Compiled (numba) loops over :func:`macif._scalar.circumcircle_scalar`: every triple's circle.

One formula for every caller: :func:`macif.geometry.circumcircle` (vectorised), the random
triples of HyperRLTS (:func:`triple_circles`) and RHT. Imported on first use, so ``import macif``
does not load numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._jit import JIT, circumcircle_compiled


@njit(**JIT)
def circumcircles(x1, y1, x2, y2, x3, y3):  # pragma: no cover - compiled
    """Centres, radii and validity of the circles through ``(x1[i], y1[i])``, ... (arrays)."""
    n = len(x1)
    cx = np.empty(n)
    cy = np.empty(n)
    r = np.empty(n)
    valid = np.empty(n, dtype=np.bool_)
    for i in range(n):
        cx[i], cy[i], r[i], valid[i] = circumcircle_compiled(
            x1[i], y1[i], x2[i], y2[i], x3[i], y3[i]
        )
    return cx, cy, r, valid


@njit(**JIT)
def triple_circles(x, y, idx):  # pragma: no cover - compiled
    """Circles (rows x, y, r) through the points ``idx[i]`` of ``x, y``, in the order of ``idx``,
    leaving out triples with a repeated index or degenerate points."""
    out = np.empty((idx.shape[0], 3))
    k = 0
    for i in range(idx.shape[0]):
        i1, i2, i3 = idx[i, 0], idx[i, 1], idx[i, 2]
        if i1 in (i2, i3) or i2 == i3:
            continue
        a, b, r, ok = circumcircle_compiled(x[i1], y[i1], x[i2], y[i2], x[i3], y[i3])
        if ok:
            out[k, 0] = a
            out[k, 1] = b
            out[k, 2] = r
            k += 1
    return out[:k]
