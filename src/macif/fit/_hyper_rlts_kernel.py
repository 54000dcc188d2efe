"""Compiled (numba) inner loops of HyperRLTS: the LTS search over candidates and the reweighting.

The random triples are drawn by the numpy Generator in :mod:`macif.fit.hyper_rlts`; this module
does the per-candidate work: residuals to the triple's circle, the h-th smallest by selection, the
h-subset (ties to the lower point index) gathered into contiguous arrays, its centred moments,
the Hyper fit with the Newton stopping rules of :func:`macif._scalar.newton_root_scalar`,
and the objective. It mirrors :func:`macif.fit.algebraic.circles_from_moments` (``"hyper"``) and
:func:`macif.robust.robust_z` to rounding: sums run over four fixed accumulators here, pairwise
in numpy (differences ~1e-16 relative). Loops are written so the compiler vectorises them
without reassociating anything (no reductions in the residual loops, integer min/max).

``cache=True`` keeps the machine code in ``__pycache__`` (or numba's user cache directory), so
only the first call on a machine compiles; ``error_model="numpy"`` gives IEEE results (inf, NaN)
instead of ``ZeroDivisionError``, as the numpy code does.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._jit import JIT, hyper_points, shell_sort, sum4
from ..robust import MAD_NORMAL_SCALE


@njit(**JIT)
def _sum_squared_residuals(x, y, n, a, b, r, buf):  # pragma: no cover - compiled
    """Sum of ``(|p - c| - r)**2`` over the first ``n`` points (``buf``: scratch, >= n).

    Two passes: the squared residuals (a loop without a sum, which vectorises), then
    :func:`macif._jit.sum4`.
    """
    for j in range(n):
        dx = x[j] - a
        dy = y[j] - b
        e = math.sqrt(dx * dx + dy * dy) - r
        buf[j] = e * e
    return sum4(buf, n)


@njit(**JIT)
def _gather_subset(x, y, values, h, kth, xs, ys):  # pragma: no cover - compiled
    """Copy to ``xs, ys`` the ``h`` points with the smallest ``values`` (``kth``: the h-th
    smallest), in index order; ties at ``kth`` go to the lower indices. ``xs, ys``: m + 1."""
    m = len(x)
    n = 0
    for j in range(m):  # branch-free: every point is written, only those kept advance n
        xs[n] = x[j]
        ys[n] = y[j]
        n += values[j] <= kth
    if n == h:  # no surplus ties (the usual case)
        return
    n_tied = h
    for j in range(m):
        n_tied -= values[j] < kth
    n = 0
    for j in range(m):
        v = values[j]
        take = v < kth or (v == kth and n_tied > 0)
        n_tied -= v == kth and take
        xs[n] = x[j]
        ys[n] = y[j]
        n += take


@njit(**JIT)
def _select(work, k):  # pragma: no cover - compiled
    """The k-th smallest (0-based) of ``work`` (reordered in place): quickselect, median of 3.

    Falls back to sorting the remaining range if the partitioning stops shrinking it fast.
    """
    lo = 0
    hi = len(work) - 1
    budget = 64
    while hi > lo:
        budget -= 1
        if budget == 0:
            shell_sort(work[lo : hi + 1])
            return work[k]
        mid = (lo + hi) >> 1
        a = work[lo]
        b = work[mid]
        c = work[hi]
        pivot = (b if b < c else max(a, c)) if a < b else (a if a < c else max(b, c))
        i = lo
        j = hi
        while i <= j:
            while work[i] < pivot:
                i += 1
            while work[j] > pivot:
                j -= 1
            if i <= j:
                tmp = work[i]
                work[i] = work[j]
                work[j] = tmp
                i += 1
                j -= 1
        # now work[lo..j] <= pivot, work[i..hi] >= pivot, work[j+1..i-1] == pivot
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return work[k]
    return work[k]


@njit(**JIT)
def _count_below(values, t):  # pragma: no cover - compiled
    c = 0
    for j in range(len(values)):  # indexed, not ``for v in values``: this one vectorises
        c += values[j] < t
    return c


@njit(**JIT)
def _nonnegative_range(values):  # pragma: no cover - compiled
    """Smallest and largest of non-negative finite ``values`` (at least one).

    Compared as their int64 bit patterns, which order non-negative doubles as their values do:
    the integer min/max loop vectorises, a float one (NaN rules) does not.
    """
    bits = values.view(np.int64)
    lo = bits[0]
    top = bits[0]
    for j in range(len(bits)):
        b = bits[j]
        lo = b if b < lo else lo
        top = b if b > top else top
    both = np.empty(2, dtype=np.int64)
    both[0] = lo
    both[1] = top
    both_f = both.view(np.float64)
    return both_f[0], both_f[1]


@njit(**JIT)
def _kth(values, buf, k):  # pragma: no cover - compiled
    """The k-th smallest (0-based) of ``values`` (left unchanged; ``buf``: scratch, n + 1)."""
    lo = np.inf
    top = -np.inf
    for j in range(len(values)):
        lo = min(lo, values[j])
        top = max(top, values[j])
    return _kth_within(values, buf, k, lo, top)


@njit(**JIT)
def _kth_within(values, buf, k, lo, top):  # pragma: no cover - compiled
    """:func:`_kth` given the smallest (``lo``) and largest (``top``) of ``values``.

    Narrows a value window ``[lo, hi)`` known to hold it with branch-free counting passes
    (alternately interpolating and bisecting), then selects within the few values left in it
    (:func:`_select`). Exact: the window only decides which values the final selection sees.
    """
    n = len(values)
    hi = np.inf  # window lo <= v < hi
    n_lo = 0  # values < lo
    n_hi = n  # values < hi
    for it in range(64):
        n_in = n_hi - n_lo
        if n_in <= 24:
            break
        upper = top if hi == np.inf else hi
        frac = (k - n_lo + 0.5) / n_in if it % 2 == 0 else 0.5  # interpolate, bisect
        t = lo + (upper - lo) * frac
        if not (lo < t < upper):
            break
        c = _count_below(values, t)
        if c <= k:
            lo = t
            n_lo = c
        else:
            hi = t
            n_hi = c
    m = 0
    for j in range(n):
        v = values[j]
        buf[m] = v
        m += (v >= lo) & (v < hi)
    return _select(buf[:m], k - n_lo)


@njit(**JIT)
def lts_search(x, y, seeds, h, trimmed):  # pragma: no cover - compiled
    """Hyper refits of the h-subsets of every candidate circle and their objectives.

    Parameters
    ----------
    x, y : float64 arrays (m,)
        Points (centred), metres.
    seeds : float64 array (k, 3)
        Candidate circles x, y, r.
    h : int
        Subset size, ``3 <= h <= m``.
    trimmed : bool
        Objective: mean of the h smallest squared residuals over all points (True) or the mean
        squared residual over the h-subset (False).

    Returns
    -------
    out : float64 array (k, 4)
        Refit a, b, r and objective; NaN where the refit is degenerate.
    """
    m = len(x)
    k = seeds.shape[0]
    out = np.empty((k, 4))
    dist = np.empty(m)
    work = np.empty(m + 1)  # +1: branch-free gathers write one past the end
    xs = np.empty(m + 1)
    ys = np.empty(m + 1)
    for i in range(k):
        ca = seeds[i, 0]
        cb = seeds[i, 1]
        cr = seeds[i, 2]
        if not (math.isfinite(ca) and math.isfinite(cb) and math.isfinite(cr)):
            out[i, :] = np.nan
            continue
        for j in range(m):  # no reduction in this loop: it vectorises
            dx = x[j] - ca
            dy = y[j] - cb
            dist[j] = abs(math.sqrt(dx * dx + dy * dy) - cr)
        lo, top = _nonnegative_range(dist)
        kth = _kth_within(dist, work, h - 1, lo, top)
        _gather_subset(x, y, dist, h, kth, xs, ys)
        a, b, r = hyper_points(xs, ys, h)
        out[i, 0] = a
        out[i, 1] = b
        out[i, 2] = r
        if not math.isfinite(r):
            out[i, 3] = np.nan
            continue
        if trimmed:
            for j in range(m):
                dx = x[j] - a
                dy = y[j] - b
                e = math.sqrt(dx * dx + dy * dy) - r
                dist[j] = e * e
            kth = _kth(dist, work, h - 1)
            s = 0.0
            n_below = 0
            for j in range(m):
                e2 = dist[j]
                below = e2 < kth
                s += e2 if below else 0.0
                n_below += below
            out[i, 3] = (s + (h - n_below) * kth) / h
        else:
            out[i, 3] = _sum_squared_residuals(xs, ys, h, a, b, r, work) / h
    return out


@njit(**JIT)
def _median(values, buf):  # pragma: no cover - compiled
    """Median of ``values``, the mean of the two middle values for even n (as ``np.median``)."""
    n = len(values)
    upper = _kth(values, buf, n // 2)
    if n % 2:
        return upper
    lower = -np.inf
    for j in range(n):  # the largest value below the upper middle one, or a tie of it
        v = values[j]
        lower = max(lower, v) if v < upper else lower
    n_below = 0
    for j in range(n):
        n_below += values[j] < upper
    if n_below < n // 2:  # the lower middle value ties the upper one
        lower = upper
    return (lower + upper) / 2


@njit(**JIT)
def reweight(x, y, a, b, r, cutoff):  # pragma: no cover - compiled
    """Hyper refit of the points with robust z-score ``<= cutoff`` to the circle (a, b, r).

    Returns ``(a, b, r, rmse, n_inliers)``; ``n_inliers < 3`` or a NaN radius means "keep the
    LTS circle".
    """
    n = len(x)
    res = np.empty(n)
    buf = np.empty(n + 1)
    for j in range(n):
        res[j] = math.hypot(x[j] - a, y[j] - b) - r
    med = _median(res, buf)
    for j in range(n):
        res[j] = abs(res[j] - med)
    spread = MAD_NORMAL_SCALE * _median(res, buf)
    xs = np.empty(n + 1)
    ys = np.empty(n + 1)
    n_in = 0
    for j in range(n):  # branch-free gather of the inliers, in index order
        z = res[j] / spread if spread > 0 else (np.inf if res[j] > 0 else 0.0)
        xs[n_in] = x[j]
        ys[n_in] = y[j]
        n_in += z <= cutoff
    if n_in < 3:
        return np.nan, np.nan, np.nan, np.nan, n_in
    ra, rb, rr = hyper_points(xs, ys, n_in)
    if not math.isfinite(rr):
        return np.nan, np.nan, np.nan, np.nan, n_in
    return ra, rb, rr, math.sqrt(_sum_squared_residuals(xs, ys, n_in, ra, rb, rr, buf) / n_in), n_in


@njit(**JIT)
def hyper_circle(x, y):  # pragma: no cover - compiled
    """Hyper circle (a, b, r) of all points ``x, y``: the single-fit path of
    :func:`macif.fit.algebraic.algebraic_circles` (MACiF's refinements call it thousands of
    times per stem, where numpy's per-call overhead dominates)."""
    return hyper_points(x, y, len(x))
