"""numba settings and the compiled helpers every kernel shares.

Every ``_..._kernel`` module compiles with :data:`JIT` and takes its shared helpers from here;
this module imports no kernel and no module that calls one, so no import cycle can pass through
it. The plain-float formulas of :mod:`macif._scalar` are compiled here once for all kernels.

``cache=True`` keeps the machine code in ``__pycache__`` (or numba's user cache directory), so
only the first call on a machine compiles; ``error_model="numpy"`` gives IEEE results (inf, NaN)
instead of ``ZeroDivisionError``, as the numpy code does; ``nogil`` lets threads run kernels in
parallel. A kernel's cache is keyed on its own file only: after editing a helper here, delete the
``__pycache__/*.nbi`` and ``*.nbc`` files of the kernels that call it, or a stale one may still
call the old helper. Imported on first use of a kernel, so ``import macif`` does not load numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._scalar import circumcircle_scalar, disc_iou_scalar, newton_root_scalar

#: Options of every compiled function of macif.
JIT = {"cache": True, "error_model": "numpy", "nogil": True}

#: The Hyper fit's Newton root (:func:`macif._scalar.newton_root_scalar`), compiled.
newton_root = njit(**JIT)(newton_root_scalar)
#: Circle through three points (:func:`macif._scalar.circumcircle_scalar`), compiled.
circumcircle_compiled = njit(**JIT)(circumcircle_scalar)
#: IoU of two discs (:func:`macif._scalar.disc_iou_scalar`), compiled.
disc_iou_compiled = njit(**JIT)(disc_iou_scalar)


#: Sums keep their written order (no fastmath reassociation): reassociated SIMD sums depend on
#: the arrays' memory alignment, so two processes could differ in the last bit, and results
#: must be identical whichever worker or machine computes them. The long sums are instead split
#: by hand over four accumulators (:func:`sum4`): a fixed order, and independent dependency
#: chains the processor overlaps.


@njit(**JIT)
def sum4(x, n):  # pragma: no cover - compiled
    """Sum of ``x[:n]`` over four accumulators (indices by remainder mod 4), added pairwise."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    for j in range(0, n - 3, 4):
        s0 += x[j]
        s1 += x[j + 1]
        s2 += x[j + 2]
        s3 += x[j + 3]
    for j in range(n - n % 4, n):
        s0 += x[j]
    return (s0 + s1) + (s2 + s3)


@njit(**JIT)
def hyper_points(x, y, n):  # pragma: no cover - compiled
    """Hyper circle (a, b, r) of the first ``n`` points of ``x, y``; NaN if degenerate.

    Mirrors :func:`macif.fit.algebraic.circles_from_moments` (``"hyper"``) on the moments about
    the points' centroid.
    """
    xm = sum4(x, n) / n
    ym = sum4(y, n) / n
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    sxz = 0.0
    syz = 0.0
    szz = 0.0
    for j in range(n):
        u = x[j] - xm
        v = y[j] - ym
        z = u * u + v * v
        sxx += u * u
        syy += v * v
        sxy += u * v
        sxz += u * z
        syz += v * z
        szz += z * z
    mxx = sxx / n
    myy = syy / n
    mxy = sxy / n
    mxz = sxz / n
    myz = syz / n
    mzz = szz / n
    mz = mxx + myy
    cov_xy = mxx * myy - mxy * mxy
    if cov_xy <= 1e-12 * mz * mz:  # degenerate_scatter
        return np.nan, np.nan, np.nan
    var_z = mzz - mz * mz
    a0 = mxz * (mxz * myy - myz * mxy) + myz * (myz * mxx - mxz * mxy) - var_z * cov_xy
    a1 = var_z * mz + 4 * cov_xy * mz - mxz * mxz - myz * myz
    a2 = 4 * cov_xy - 3 * mz * mz - mzz
    eta = newton_root(a0, a1, a2, 0.0, 4.0)
    det = eta * eta - eta * mz + cov_xy
    a = (mxz * (myy - eta) - myz * mxy) / (2 * det)
    b = (myz * (mxx - eta) - mxz * mxy) / (2 * det)
    r2 = a * a + b * b + mz - 2.0 * eta
    if not r2 > 0:
        return np.nan, np.nan, np.nan
    r = math.sqrt(r2)
    if not (math.isfinite(r) and math.isfinite(a) and math.isfinite(b)):
        return np.nan, np.nan, np.nan
    return a + xm, b + ym, r


#: Largest error of :func:`atan2_bounded`, radians (its polynomial's 1e-5, with room).
ATAN2_ERROR = 4e-5


@njit(**JIT)
def atan2_bounded(y, x):  # pragma: no cover - compiled
    """``atan2(y, x)`` within :data:`ATAN2_ERROR`: the octant's ``atan`` by the polynomial of
    Abramowitz & Stegun 4.4.49 (error <= 1e-5 on [0, 1]), a third of libm's cost. For sector
    indices: where a sector edge is nearer than the error, the caller asks ``math.atan2``."""
    ax = abs(x)
    ay = abs(y)
    big = max(ax, ay)
    if big == 0.0:
        return 0.0
    z = min(ax, ay) / big
    z2 = z * z
    t = z * (0.9998660 + z2 * (-0.3302995 + z2 * (0.1801410 + z2 * (-0.0851330 + z2 * 0.0208351))))
    if ay > ax:
        t = math.pi / 2 - t
    if x < 0:
        t = math.pi - t
    return -t if y < 0 else t


@njit(**JIT)
def near_sector_edge(f, per_radian):  # pragma: no cover - compiled
    """Whether ``f``, a sector position (``per_radian`` sectors a radian) computed from
    :func:`atan2_bounded`, may fall in another sector with ``math.atan2``: within its error
    (and 1e-9 for rounding) of an integer."""
    return abs(f - round(f)) <= ATAN2_ERROR * per_radian + 1e-9


#: Shell sort gaps (Ciura), largest first.
GAPS = (701, 301, 132, 57, 23, 10, 4, 1)


@njit(**JIT)
def insert_ranked(values, labels, n_in, value, label):  # pragma: no cover - compiled
    """Insert ``(value, label)`` into the first ``n_in`` entries of ``values, labels`` (kept in
    ascending ``(value, label)`` order, ``len(values)`` at most: a full list drops its last).
    The caller checks first that a full list's last entry is worse. Returns the new length."""
    k = len(values)
    u = n_in if n_in < k else k - 1
    while u > 0 and (values[u - 1] > value or (values[u - 1] == value and labels[u - 1] > label)):
        values[u] = values[u - 1]
        labels[u] = labels[u - 1]
        u -= 1
    values[u] = value
    labels[u] = label
    return min(n_in + 1, k)


#: Jacobi sweeps :func:`smallest_eigenpair` allows (a symmetric 3 x 3 needs 4-6 to converge to
#: rounding; the cap only bounds a pathological input).
_MAX_SWEEPS = 32


@njit(**JIT)
def smallest_eigenpair(a, v):  # pragma: no cover - compiled
    """The smallest eigenvalue of the symmetric 3 x 3 ``a`` (overwritten: diagonalised) and its
    unit eigenvector in ``v[:, 0]`` after the swap (``v``: 3 x 3 scratch, the eigenvectors in its
    columns), by cyclic Jacobi rotations (Golub & Van Loan, Matrix Computations, 4th ed., 8.5).
    Returns the eigenvalue and the trace."""
    trace = a[0, 0] + a[1, 1] + a[2, 2]
    for i in range(3):
        for j in range(3):
            v[i, j] = 1.0 if i == j else 0.0
    for _ in range(_MAX_SWEEPS):
        off = abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2])
        scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2])
        if off <= 1e-17 * scale or off == 0.0:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    t = t if theta >= 0 else -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                a[p, p] -= t * apq
                a[q, q] += t * apq
                a[p, q] = 0.0
                a[q, p] = 0.0
                r = 3 - p - q  # the third index
                arp = a[r, p]
                arq = a[r, q]
                a[r, p] = a[p, r] = c * arp - s * arq
                a[r, q] = a[q, r] = s * arp + c * arq
                for i in range(3):
                    vip = v[i, p]
                    viq = v[i, q]
                    v[i, p] = c * vip - s * viq
                    v[i, q] = s * vip + c * viq
    low = 0
    for i in range(1, 3):
        if a[i, i] < a[low, low]:
            low = i
    if low != 0:
        for i in range(3):
            v[i, 0], v[i, low] = v[i, low], v[i, 0]
    return a[low, low], trace


@njit(**JIT)
def shell_sort(a):  # pragma: no cover - compiled
    """Sort ``a`` in place (Shell sort: a few lines, where ``np.sort`` takes seconds to
    compile)."""
    n = len(a)
    for gap in GAPS:
        for i in range(gap, n):
            v = a[i]
            j = i
            while j >= gap and a[j - gap] > v:
                a[j] = a[j - gap]
                j -= gap
            a[j] = v
