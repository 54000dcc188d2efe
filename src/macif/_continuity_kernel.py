"""Compiled (numba) loop of MACiF's circle refinement (:func:`macif.continuity._refine`).

The refinement runs for every accepted, corrected and reference section of every stem (a few
hundred times per tree, each a handful of rounds), and in numpy its cost was the per-call overhead
of some 20 small array operations per round. Here a round is one pass to find the band, one to
count its sectors and a selection per sector, then the compiled Hyper fit
(:func:`macif._jit.hyper_points`) and the disc IoU of
:func:`macif._scalar.disc_iou_scalar` (the same Python function, compiled).

Imported on first use, so ``import macif`` does not load numba; ``cache=True`` keeps the machine
code between runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._jit import JIT, atan2_bounded, disc_iou_compiled, hyper_points, near_sector_edge, shell_sort

#: Angular sectors of the balanced band (4.5 degrees each).
BAND_SECTORS = 80
#: A band stops when the circle moves less than this, metres.
SETTLED_M = 5e-4
#: Sectors of more points than this are merge-sorted, not insertion-sorted.
_INSERTION_SORT_MAX = 64

@njit(**JIT)
def _stable_sort_by(idx, key):  # pragma: no cover - compiled
    """Sort the indices ``idx`` in place by ``key[idx]``, equal keys keeping their order
    (insertion sort for the few dozen points of a bark sector; a stable merge sort for the
    thousands of a sector a branch runs through, where insertion sort took most of a second)."""
    if len(idx) > _INSERTION_SORT_MAX:
        idx[:] = idx[np.argsort(key[idx], kind="mergesort")]
        return
    for i in range(1, len(idx)):
        v = idx[i]
        j = i
        while j > 0 and key[idx[j - 1]] > key[v]:
            idx[j] = idx[j - 1]
            j -= 1
        idx[j] = v


@njit(**JIT)
def _balanced_band(x, y, a, b, r, band_m, xs, ys):  # pragma: no cover - compiled
    """Copy to ``xs, ys`` (relative to the centre) the points within ``band_m`` of the circle,
    at most the median count of the occupied sectors per sector, the closest first; returns
    their number.

    The order is that of ``np.lexsort((resid, sector))``: by sector, then residual, ties by index.
    """
    n = len(x)
    inside = np.empty(n, dtype=np.int64)
    resid = np.empty(n)
    m = 0
    for j in range(n):
        d = abs(math.hypot(x[j] - a, y[j] - b) - r)
        inside[m] = j
        resid[m] = d
        m += d <= band_m
    if m == 0:
        return 0
    sector = np.empty(m, dtype=np.int64)
    counts = np.zeros(BAND_SECTORS, dtype=np.int64)
    for i in range(m):
        j = inside[i]
        f = (atan2_bounded(y[j] - b, x[j] - a) + math.pi) / (2 * math.pi) * BAND_SECTORS
        if near_sector_edge(f, BAND_SECTORS / (2 * math.pi)):  # libm's atan2 only there
            f = (math.atan2(y[j] - b, x[j] - a) + math.pi) / (2 * math.pi) * BAND_SECTORS
        s = np.int64(math.floor(f)) % BAND_SECTORS
        sector[i] = s
        counts[s] += 1
    occupied = counts[counts > 0]
    shell_sort(occupied)
    k = len(occupied)
    cap = max(1, int((occupied[(k - 1) // 2] + occupied[k // 2]) / 2))
    starts = np.zeros(BAND_SECTORS + 1, dtype=np.int64)
    for s in range(BAND_SECTORS):
        starts[s + 1] = starts[s] + counts[s]
    by_sector = np.empty(m, dtype=np.int64)  # a stable counting sort of the band by sector
    fill = starts[:BAND_SECTORS].copy()
    for i in range(m):
        s = sector[i]
        by_sector[fill[s]] = i
        fill[s] += 1
    n_out = 0
    for s in range(BAND_SECTORS):
        members = by_sector[starts[s] : starts[s + 1]]
        if len(members) == 0:
            continue
        closest = members.copy()
        _stable_sort_by(closest, resid)
        for i in closest[:cap]:
            j = inside[i]
            xs[n_out] = x[j] - a
            ys[n_out] = y[j] - b
            n_out += 1
    return n_out


@njit(**JIT)
def refine_circle(
    x, y, a, b, r, band_m, rounds, min_points, min_iou
):  # pragma: no cover - compiled
    """:func:`macif.continuity._refine` of the circle ``(a, b, r)`` over the points ``x, y``."""
    xs = np.empty(len(x))
    ys = np.empty(len(x))
    for band in (band_m, band_m / 2):
        for _ in range(rounds):
            n_band = _balanced_band(x, y, a, b, r, band, xs, ys)
            if n_band < min_points:
                break
            da, db, new_r = hyper_points(xs, ys, n_band)
            new_a = da + a
            new_b = db + b
            if not (
                math.isfinite(new_r) and disc_iou_compiled(a, b, r, new_a, new_b, new_r) >= min_iou
            ):
                break
            moved = max(abs(new_a - a), abs(new_b - b), abs(new_r - r))
            a, b, r = new_a, new_b, new_r
            if moved < SETTLED_M:
                break
    return a, b, r
