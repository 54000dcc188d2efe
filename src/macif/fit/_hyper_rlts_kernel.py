"""Compiled (numba) HyperRLTS: centring, the candidates, the ranking, the LTS refits and the
reweighting, one call per fit (:func:`fit_triples`).

The random triples are drawn by the numpy Generator in :mod:`macif.fit.hyper_rlts`; this module
does the rest: the triples' circles, the shortlist (a candidate's h-th smallest algebraic
residual on a subsample, found by counting before any selection), and per refitted candidate
the residuals to the triple's circle, the h-th smallest by selection, the h-subset (ties to the
lower point index) gathered into contiguous arrays, its centred moments, the Hyper fit with the
Newton stopping rules of :func:`macif._scalar.newton_root_scalar`, and the objective. It mirrors
:func:`macif.fit.algebraic.circles_from_moments` (``"hyper"``) and :func:`macif.robust.robust_z`
to rounding: sums run over four fixed accumulators here, pairwise in numpy (differences ~1e-16
relative). Loops are written so the compiler vectorises them without reassociating anything
(no reductions in the residual loops, integer min/max and counts).

``cache=True`` keeps the machine code in ``__pycache__`` (or numba's user cache directory), so
only the first call on a machine compiles; ``error_model="numpy"`` gives IEEE results (inf, NaN)
instead of ``ZeroDivisionError``, as the numpy code does.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._geometry_kernel import triple_circles
from .._jit import JIT, hyper_points, insert_ranked, shell_sort, sum4
from ..robust import MAD_NORMAL_SCALE


@njit(**JIT)
def centred_columns(pts, limit):  # pragma: no cover - compiled
    """The columns of ``pts`` (n, 2) less their means, the means, and whether every
    coordinate was finite and within ``limit`` in magnitude (one pass instead of numpy's
    copy, ``isfinite`` and ``abs().max()``)."""
    n = pts.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    bad = 0
    for j in range(n):
        u = pts[j, 0]
        v = pts[j, 1]
        x[j] = u
        y[j] = v
        bad += not (abs(u) <= limit and abs(v) <= limit)  # NaN fails the comparison too
    ox = sum4(x, n) / n
    oy = sum4(y, n) / n
    for j in range(n):
        x[j] -= ox
        y[j] -= oy
    return x, y, ox, oy, bad == 0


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


#: :func:`_kth_within` narrows its window until at most this many values are left in it (on
#: the stem sections, a counting pass costs less than selecting among a dozen more values).
_SELECT_AT = 6


@njit(**JIT)
def _kth(values, buf, k):  # pragma: no cover - compiled
    """The k-th smallest (0-based) of non-negative finite ``values`` (left unchanged; ``buf``:
    scratch, n + 1)."""
    lo, top = _nonnegative_range(values)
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
        if n_in <= _SELECT_AT:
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
def _refit(x, y, ca, cb, cr, h, trimmed, dist, work, xs, ys):  # pragma: no cover - compiled
    """Hyper refit of the h-subset of the circle (ca, cb, cr) and its objective.

    ``dist``: scratch (m,); ``work, xs, ys``: scratch (m + 1,). Returns ``(a, b, r, objective)``;
    NaN objective where the refit is degenerate.
    """
    m = len(x)
    for j in range(m):  # no reduction in this loop: it vectorises
        dx = x[j] - ca
        dy = y[j] - cb
        dist[j] = abs(math.sqrt(dx * dx + dy * dy) - cr)
    lo, top = _nonnegative_range(dist)
    kth = _kth_within(dist, work, h - 1, lo, top)
    _gather_subset(x, y, dist, h, kth, xs, ys)
    a, b, r = hyper_points(xs, ys, h)
    if not math.isfinite(r):
        return a, b, r, np.nan
    if not trimmed:
        return a, b, r, _sum_squared_residuals(xs, ys, h, a, b, r, work) / h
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
    return a, b, r, (s + (h - n_below) * kth) / h


@njit(**JIT)
def _rank_score(xr, yr, ca, cb, cr, hs, bound, buf, work):  # pragma: no cover - compiled
    """The hs-th smallest algebraic residual ``| |p - c|**2 - r**2 | / (2 r)`` (the geometric
    one to first order, without a square root) over the ranking sample ``xr, yr``, or +inf
    when counting shows it exceeds ``bound`` (then nothing is selected).

    ``buf``: scratch of the sample's length; ``work``: one more.
    """
    s = len(xr)
    r2 = cr * cr
    limit = bound * (2.0 * cr) * (1.0 + 1e-12)  # inf when there is no bound yet
    c = 0
    for j in range(s):  # branch-free: stores and counts in one vectorised loop
        dx = xr[j] - ca
        dy = yr[j] - cb
        a = abs(dx * dx + dy * dy - r2)
        buf[j] = a
        c += a <= limit
    if c < hs:
        return np.inf
    lo, top = _nonnegative_range(buf)
    return _kth_within(buf, work, hs - 1, lo, top) / (2.0 * cr)


@njit(**JIT)
def _shortlist(xr, yr, seeds, start, stop, hs, n_keep, buf, work):  # pragma: no cover
    """Indices (ascending) of the ``n_keep`` candidates of ``seeds[start:stop]`` with the
    smallest rank score (:func:`_rank_score`; ties to the lower index).

    A candidate is scored in full only when counting shows it can beat the current
    ``n_keep``-th best, so most cost one vectorised pass over the sample.
    """
    best = np.full(n_keep, np.inf)
    index = np.full(n_keep, -1, dtype=np.int64)
    n_in = 0
    for i in range(start, stop):
        ca = seeds[i, 0]
        cb = seeds[i, 1]
        cr = seeds[i, 2]
        if not (math.isfinite(ca) and math.isfinite(cb) and cr > 0 and math.isfinite(cr)):
            continue
        bound = best[n_keep - 1] if n_in == n_keep else np.inf
        score = _rank_score(xr, yr, ca, cb, cr, hs, bound, buf, work)
        if n_in == n_keep and not score < bound:
            continue
        n_in = insert_ranked(best, index, n_in, score, i)  # after equal scores (lower i)
    return np.sort(index[:n_in])


@njit(**JIT)
def _best_refit(x, y, seeds, order, h, trimmed, r_max, row, scratch):  # pragma: no cover
    """The candidate of ``seeds[order]`` whose refit has the lowest objective (ties to the first
    in ``order``) among the valid ones (finite, radius <= ``r_max``): a, b, r and objective in
    ``row[:4]`` (NaN if none is valid). Returns whether one was."""
    dist = scratch[0][: len(x)]  # the scratch is sized for all points, the search may see fewer
    work, xs, ys = scratch[1], scratch[2], scratch[3]
    row[:4] = np.nan
    found = False
    for i in order:
        ca = seeds[i, 0]
        cb = seeds[i, 1]
        cr = seeds[i, 2]
        if not (math.isfinite(ca) and math.isfinite(cb) and math.isfinite(cr)):
            continue
        a, b, r, obj = _refit(x, y, ca, cb, cr, h, trimmed, dist, work, xs, ys)
        if math.isfinite(obj) and math.isfinite(r) and r <= r_max and (not found or obj < row[3]):
            row[0], row[1], row[2], row[3] = a, b, r, obj
            found = True
    return found


@njit(**JIT)
def fit_seeds(x_all, y_all, x, y, seeds, n_runs, h, trimmed, r_max, n_keep, rank_points,
              cutoff):  # pragma: no cover - compiled
    """HyperRLTS of ``n_runs`` consecutive blocks of the candidate circles ``seeds`` (k, 3), as
    :func:`numpy.array_split` cuts them.

    The LTS search runs on ``x, y`` (centred, metres); the reweighting step (when ``cutoff`` is
    not NaN) on ``x_all, y_all``. With ``n_keep > 0`` each block's candidates are first ranked on
    ``rank_points`` of the points (every ``m / rank_points``-th, or all when fewer) by
    :func:`_rank_score`, keeping the h-subset's share (``ceil(h * s / m)`` of ``s``), and only
    the ``n_keep`` best are refitted on all points; when none of those is valid, all are.
    ``n_keep = 0``: every candidate is refitted (the exhaustive search).

    Returns a float64 array (n_runs, 10): the LTS winner's a, b, r and objective (NaN: no valid
    refit), the reweighted a, b, r and RMSE, the number of inliers (0: not reweighted, keep
    the LTS circle), and the block's number of candidates.
    """
    m = len(x)
    n = len(x_all)
    k = seeds.shape[0]
    out = np.full((n_runs, 10), np.nan)
    scratch = (np.empty(n), np.empty(n + 1), np.empty(n + 1), np.empty(n + 1))
    s = min(m, rank_points)
    take = (np.arange(s) * m) // s
    xr = x[take]
    yr = y[take]
    hs = max(3, math.ceil(h * s / m))
    buf = np.empty(s)
    work = np.empty(s + 1)
    size, extra = divmod(k, n_runs)
    start = 0
    for run in range(n_runs):
        stop = start + size + (run < extra)
        row = out[run]
        row[8] = 0.0
        row[9] = stop - start
        found = False
        if 0 < n_keep < stop - start:
            order = _shortlist(xr, yr, seeds, start, stop, hs, n_keep, buf, work)
            found = _best_refit(x, y, seeds, order, h, trimmed, r_max, row, scratch)
        if not found:  # the exhaustive search, or no valid refit in the shortlist
            every = np.arange(start, stop)
            found = _best_refit(x, y, seeds, every, h, trimmed, r_max, row, scratch)
        if found and not math.isnan(cutoff):
            _reweight(x_all, y_all, row, cutoff, scratch)
        start = stop
    return out


@njit(**JIT)
def fit_triples(pts, limit, keep, idx, n_need, n_runs, h, trimmed, r_max, n_keep, rank_points,
                cutoff):  # pragma: no cover - compiled
    """:func:`fit_seeds` from the raw points and the drawn triples, in one call.

    ``pts`` (n, 2): the points, metres; ``keep``: the indices the LTS search sees (empty: all);
    ``idx`` (k, 3): point triples (indices into the kept points); the first ``n_need``
    non-degenerate ones (:func:`macif._geometry_kernel.triple_circles`) are the candidates. Returns ``(out, ox, oy, status)``:
    :func:`fit_seeds`' array, the centroid the fit is relative to, and 0 (done), 1 (a
    coordinate is not finite or beyond ``limit``: nothing computed) or 2 (fewer than
    ``n_need`` good triples: nothing computed).
    """
    x_all, y_all, ox, oy, ok = centred_columns(pts, limit)
    if not ok:
        return np.empty((0, 10)), ox, oy, 1
    x, y = (x_all[keep], y_all[keep]) if len(keep) else (x_all, y_all)
    circles = triple_circles(x, y, idx)
    if circles.shape[0] < n_need:
        return np.empty((0, 10)), ox, oy, 2
    seeds = circles[:n_need]
    out = fit_seeds(x_all, y_all, x, y, seeds, n_runs, h, trimmed, r_max, n_keep, rank_points,
                    cutoff)
    return out, ox, oy, 0


@njit(**JIT)
def _median(values, buf):  # pragma: no cover - compiled
    """Median of non-negative finite ``values``, the mean of the two middle values for even n
    (as ``np.median``); ``buf``: scratch, n + 1."""
    n = len(values)
    upper = _kth(values, buf, n // 2)
    if n % 2:
        return upper
    # the largest value below the upper middle one (as bit patterns: the loop vectorises), or
    # the upper middle one itself when it is tied with the value below it
    bits = values.view(np.int64)
    below_bits = np.int64(0)
    n_below = 0
    for j in range(n):
        below = values[j] < upper
        b = bits[j] if below else np.int64(0)
        below_bits = b if b > below_bits else below_bits
        n_below += below
    if n_below < n // 2:
        return upper
    lower_arr = np.empty(1, dtype=np.int64)
    lower_arr[0] = below_bits
    return (lower_arr.view(np.float64)[0] + upper) / 2


@njit(**JIT)
def _reweight(x, y, row, cutoff, scratch):  # pragma: no cover - compiled
    """The reweighting step: a Hyper refit of the points whose robust z-score of the residual to
    the circle ``row[:3]`` is ``<= cutoff``; a, b, r, RMSE and the number of inliers go to
    ``row[4:9]`` when there are at least 3 and the refit is valid (else ``row[8] = 0``)."""
    res, buf, xs, ys = scratch
    n = len(x)
    a = row[0]
    b = row[1]
    r = row[2]
    dist = res[:n]
    for j in range(n):  # sqrt, not math.hypot: this loop vectorises (hypot is a libm call)
        dx = x[j] - a
        dy = y[j] - b
        dist[j] = math.sqrt(dx * dx + dy * dy)
    med = _median(dist, buf) - r  # the median residual: the same order as the distances'
    for j in range(n):
        dist[j] = abs((dist[j] - r) - med)
    limit = cutoff * (MAD_NORMAL_SCALE * _median(dist, buf))  # z <= cutoff, z = dev / spread
    if math.isnan(limit):  # an infinite cutoff and no spread: every point is an inlier
        limit = np.inf
    n_in = 0
    for j in range(n):  # branch-free gather of the inliers, in index order
        xs[n_in] = x[j]
        ys[n_in] = y[j]
        n_in += dist[j] <= limit
    row[8] = 0.0
    if n_in < 3:
        return
    ra, rb, rr = hyper_points(xs, ys, n_in)
    if not math.isfinite(rr):
        return
    row[4], row[5], row[6] = ra, rb, rr
    row[7] = math.sqrt(_sum_squared_residuals(xs, ys, n_in, ra, rb, rr, buf) / n_in)
    row[8] = n_in


@njit(**JIT)
def hyper_circle(x, y):  # pragma: no cover - compiled
    """Hyper circle (a, b, r) of all points ``x, y``: the single-fit path of
    :func:`macif.fit.algebraic.algebraic_circles` (MACiF's refinements call it thousands of
    times per stem, where numpy's per-call overhead dominates)."""
    return hyper_points(x, y, len(x))
