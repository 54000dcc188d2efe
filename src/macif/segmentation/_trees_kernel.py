"""Compiled (numba) loop of :func:`macif.segmentation.trees._nearest_axis`.

Every point above the ground is compared with every stem axis: a plain double loop compiled
runs ~20x faster than the chunked numpy broadcasting it replaces, in no extra memory. Imported
on first use, so ``import macif`` does not load numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._jit import JIT


@njit(**JIT)
def nearest_axis(x, y, z, ox, oy, oz, sx, sy):  # pragma: no cover - compiled
    """Index of the nearest axis of every point and its horizontal distance, metres.

    Axis ``k`` passes through ``(ox[k], oy[k], oz[k])`` and shifts ``(sx[k], sy[k])`` per metre
    of elevation; the distance is taken in the horizontal plane at the point's elevation. Ties
    go to the lower axis index (as ``np.argmin``).
    """
    n = len(x)
    nearest = np.empty(n, dtype=np.intp)
    distance = np.empty(n)
    for i in range(n):
        best = 0
        best_d2 = np.inf
        for k in range(len(ox)):
            rise = z[i] - oz[k]
            dx = x[i] - (ox[k] + rise * sx[k])
            dy = y[i] - (oy[k] + rise * sy[k])
            d2 = dx * dx + dy * dy
            if d2 < best_d2:
                best = k
                best_d2 = d2
        nearest[i] = best
        distance[i] = math.sqrt(best_d2)
    return nearest, distance
