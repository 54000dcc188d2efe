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
from .fit._quality_kernel import quality_values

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


#: The code :func:`accept_sections` writes into ``status`` for an accepted section (else 0).
ACCEPTED = 1


@njit(**JIT)
def chain_prediction(
    chain_z, chain_c, n, z, window, span_m, max_radius_slope
):  # pragma: no cover - compiled
    """Centre and radius at height ``z`` from the first ``n`` circles ``chain_c`` (x, y, r) at
    heights ``chain_z`` of a reference chain: the median of the last ``window`` circles plus the
    least-squares slope over the circles within ``span_m`` of the last one (the radius slope
    bounded by ``max_radius_slope``; NaN: unbounded), taken at ``z``. Sums in written order."""
    z_last = chain_z[n - 1]
    n_span = 0
    z_sum = 0.0
    z_min = np.inf
    z_max = -np.inf
    c_sum = np.zeros(3)
    for i in range(n):
        if abs(chain_z[i] - z_last) <= span_m:
            n_span += 1
            z_sum += chain_z[i]
            z_min = min(z_min, chain_z[i])
            z_max = max(z_max, chain_z[i])
            for m in range(3):
                c_sum[m] += chain_c[i, m]
    slope = np.zeros(3)
    if n_span >= 2 and z_max > z_min:
        z_mean = z_sum / n_span
        dzz = 0.0
        dzc = np.zeros(3)
        for i in range(n):
            if abs(chain_z[i] - z_last) <= span_m:
                dz = chain_z[i] - z_mean
                dzz += dz * dz
                for m in range(3):
                    dzc[m] += dz * (chain_c[i, m] - c_sum[m] / n_span)
        for m in range(3):
            slope[m] = dzc[m] / dzz
        if not math.isnan(max_radius_slope):
            slope[2] = min(max(slope[2], -max_radius_slope), max_radius_slope)
    start = max(0, n - window)
    k = n - start
    recent = np.empty(k)
    z_recent = 0.0
    for i in range(start, n):
        z_recent += chain_z[i]
    out = np.empty(3)
    for m in range(3):
        recent[:] = chain_c[start:n, m]
        recent.sort()
        median = (recent[(k - 1) // 2] + recent[k // 2]) / 2
        out[m] = median + slope[m] * (z - z_recent / k)
    return out[0], out[1], max(out[2], 1e-6)


@njit(**JIT)
def accept_sections(
    x, y, starts, z, init, valid, empty, j, step, run, max_carried,
    chain_z, chain_c, n_chain, window, span_m, max_radius_slope,
    refine, band_m, rounds, min_points, min_iou,
    by_prediction, taper, coverage, iou_threshold, radius_tolerance, radius_tolerance_m,
    min_arc_coverage, n_sectors, width_m, times_r, band_lo, band_hi, per_sector, min_cci, max_cci,
    out, status, iou_ref, quality, has_quality, predicted,
):  # pragma: no cover - compiled
    """MACiF's propagation (:func:`macif.continuity.correct_sections`) from section ``j`` in
    direction ``step`` while each section's (refined) initial circle is accepted: it agrees
    with the chain's prediction (or its last circle) and passes the guards. Fills ``out``,
    ``status`` (:data:`ACCEPTED`), ``iou_ref``, ``quality``/``has_quality`` (sector occupancy,
    inner points, arc coverage of the coverage guard, whose settings ``n_sectors`` to ``max_cci``
    are those of :func:`macif.fit._quality_kernel.quality_values`) and grows the chain.

    Section ``i``'s points are ``x, y[starts[i]:starts[i + 1]]``. Stops at the first section
    that needs the Monte Carlo search, with its prediction in ``predicted``, or at the end of
    the stem or the carried run. Returns ``(j, n_chain, run)``: the section reached, the
    chain's length and the carried run (0 after an accepted section).
    """
    n = len(z)
    while 0 <= j < n and run < max_carried:
        if empty[j]:
            j += step
            continue
        la = chain_c[n_chain - 1, 0]
        lb = chain_c[n_chain - 1, 1]
        lr = chain_c[n_chain - 1, 2]
        pa, pb, pr = chain_prediction(chain_z, chain_c, n_chain, z[j], window, span_m,
                                      max_radius_slope)  # fmt: skip
        predicted[0] = pa
        predicted[1] = pb
        predicted[2] = pr
        if not valid[j]:
            return j, n_chain, run
        xs = x[starts[j] : starts[j + 1]]
        ys = y[starts[j] : starts[j + 1]]
        a, b, r = init[j, 0], init[j, 1], init[j, 2]
        if refine:
            a, b, r = refine_circle(xs, ys, a, b, r, band_m, rounds, min_points, min_iou)
        iou_ref[j] = disc_iou_compiled(la, lb, lr, a, b, r)
        iou = disc_iou_compiled(pa, pb, pr, a, b, r) if by_prediction else iou_ref[j]
        if not iou >= iou_threshold:
            return j, n_chain, run
        if taper and abs(r - pr) > max(radius_tolerance * pr, radius_tolerance_m):
            return j, n_chain, run
        if coverage:
            occupancy, inner, arc = quality_values(
                xs, ys, a, b, r, n_sectors, width_m, times_r, band_lo, band_hi, per_sector,
                min_cci, max_cci,
            )  # fmt: skip
            if not arc >= min_arc_coverage:
                return j, n_chain, run
            quality[j, 0] = occupancy
            quality[j, 1] = inner
            quality[j, 2] = arc
            has_quality[j] = True
        out[j, 0] = a
        out[j, 1] = b
        out[j, 2] = r
        status[j] = ACCEPTED
        chain_z[n_chain] = z[j]
        chain_c[n_chain, 0] = a
        chain_c[n_chain, 1] = b
        chain_c[n_chain, 2] = r
        n_chain += 1
        run = 0
        j += step
    return j, n_chain, run
