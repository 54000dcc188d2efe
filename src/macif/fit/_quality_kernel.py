"""Compiled (numba) loop of :func:`macif.fit.quality.section_quality`.

A stem fit asks for the quality of several circles of every section (the initial fit, MACiF's
candidates, the final circle): a few thousand calls per tree, where numpy's per-call overhead
dominated. Imported on first use, so ``import macif`` does not load numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._jit import JIT, atan2_bounded, near_sector_edge

#: Relative distance to a threshold within which a point's distance is taken from ``hypot``
#: (``sqrt(dx**2 + dy**2)`` differs from it by a few 1e-16 relative): every comparison then
#: comes out as with ``hypot`` everywhere, as the numpy version computed it.
_NEAR = 1e-12


@njit(**JIT)
def _sector(dx, dy, n_sectors):  # pragma: no cover - compiled
    """Sector of the angle ``atan2(dx, dy)`` among ``n_sectors`` equal sectors (taken modulo
    the count): ``floor(angle / (2 pi / n_sectors))``, with ``math.atan2`` only next to an edge
    (:func:`macif._jit.atan2_bounded`)."""
    width = 2 * math.pi / n_sectors
    f = atan2_bounded(dx, dy) / width
    if near_sector_edge(f, 1 / width):
        f = math.atan2(dx, dy) / width
    return np.int64(math.floor(f)) % n_sectors


@njit(**JIT)
def quality_values(
    x, y, a, b, r, n_sectors, width_m, times_r, band_lo, band_hi, per_sector, min_cci, max_cci
):  # pragma: no cover - compiled
    """Sector occupancy (%), inner points and arc coverage of the circle (a, b, r) over ``x, y``.

    The parameters and rules are those of :func:`macif.fit.quality.section_quality`.
    """
    n = len(x)
    dist = np.empty(n)
    ring_hit = np.zeros(n_sectors, dtype=np.bool_)
    n_band = 0
    n_inner = 0
    ring_lo, ring_hi, inner = r - width_m, r + width_m, times_r * r
    cci_lo, cci_hi = band_lo * r, band_hi * r
    for j in range(n):
        dx = x[j] - a
        dy = y[j] - b
        d = math.sqrt(dx * dx + dy * dy)  # within 4 ulp of hypot, at a fraction of its cost ...
        near = min(abs(d - ring_lo), abs(d - ring_hi), abs(d - inner), abs(d - cci_lo),
                   abs(d - cci_hi))
        if near <= _NEAR * max(d, r):  # ... so only next to a threshold can they disagree
            d = math.hypot(dx, dy)
        dist[j] = d
        if ring_lo < d < ring_hi:  # 3DFin's angle convention: atan2(dx, dy), x and y swapped
            ring_hit[_sector(dx, dy, n_sectors)] = True
        n_band += cci_lo <= d <= cci_hi
        n_inner += d < inner
    n_cci = min(max(n_band // per_sector, min_cci), max_cci)
    band_hit = np.zeros(n_cci, dtype=np.bool_)
    for j in range(n):
        if cci_lo <= dist[j] <= cci_hi:
            band_hit[_sector(x[j] - a, y[j] - b, n_cci)] = True
    return 100.0 * ring_hit.sum() / n_sectors, float(n_inner), band_hit.sum() / n_cci
