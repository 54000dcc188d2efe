"""Randomized Hough transform circle fit, as 3D Forest implements it (Trochta et al. 2017).

``variant="3dforest"`` (default) reproduces 3D Forest's ``HoughTransform.cpp``
(``docs/algorithms.md`` §2.4) with its quirks: 200 random triples, indices re-drawn only pairwise, the
circumcentre from the two perpendicular bisectors, the radius truncated to integer millimetres,
collinear triples kept as a ``(0, 0, 0)`` candidate that still votes, and three *independent*
1-D windowed vote counts - on ``|x|`` (window 5 mm), ``|y|`` (4.9 mm) and the radius (< 5 mm) -
so the centre may combine the x of one candidate with the y of another.

``variant="corrected"`` fixes the bugs (``docs/algorithms.md`` §2.4): three distinct indices, degenerate
triples excluded, signed values, the radius unquantised, and a joint mode: the densest 5 mm bin
of ``(x, y, r)``, estimated by the mean of its members.

Frame: both variants work on the points centred on their centroid, so the results are
translation invariant. For ``"3dforest"`` the ``|x|``, ``|y|`` quirk therefore folds candidates
symmetric about the centroid (in 3D Forest, about its project origin).

References
----------
Trochta, J., Krucek, M., Vrska, T., Kral, K. (2017). 3D Forest: An application for descriptions
of three-dimensional forest structures using terrestrial LiDAR. PLoS ONE 12(5), e0176871.
https://doi.org/10.1371/journal.pone.0176871
Xu, L., Oja, E., Kultanen, P. (1990). A new curve detection method: Randomized Hough transform
(RHT). Pattern Recognition Letters 11(5), 331-338. https://doi.org/10.1016/0167-8655(90)90042-Z
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from .._typing import FloatArray, IntArray, RNGLike
from .._validation import check_choice, check_positive_int, check_rng, check_xy
from ..geometry import circumcircle
from ._result import CircleFit, geometric_residuals

METHOD = "rht"
RHT_VARIANTS: tuple[str, ...] = ("3dforest", "corrected")
#: 3D Forest's default iteration count (GUI "Number of Iterations").
N_ITER = 200
#: 3D Forest's vote windows: |x| and |y| in metres, radius in integer millimetres (strict <).
WINDOW_X_M = 0.005
WINDOW_Y_M = 0.0049
WINDOW_R_MM = 5
#: Bin size of the corrected variant's joint (x, y, r) mode, metres.
BIN_M = 0.005


def _redraw_equal(idx: IntArray, other: IntArray, n: int, rng: np.random.Generator) -> None:
    """Re-draw ``idx`` in place wherever it equals ``other`` (3D Forest's ``while`` loops)."""
    same = idx == other
    while same.any():
        idx[same] = rng.integers(0, n, size=int(same.sum()))
        same = idx == other


def _triples_3dforest(n: int, n_iter: int, rng: np.random.Generator) -> IntArray:
    """Index triples re-drawn pairwise only: r2 != r1, then r3 != r1, then r3 != r2."""
    idx = rng.integers(0, n, size=(3, n_iter))
    _redraw_equal(idx[1], idx[0], n, rng)
    _redraw_equal(idx[2], idx[0], n, rng)
    _redraw_equal(idx[2], idx[1], n, rng)
    return idx


def _triples_distinct(n: int, n_iter: int, rng: np.random.Generator) -> IntArray:
    """Uniformly random triples of three distinct indices (rejection of repeats)."""
    idx = rng.integers(0, n, size=(3, n_iter))
    repeated = (idx[0] == idx[1]) | (idx[0] == idx[2]) | (idx[1] == idx[2])
    while repeated.any():
        idx[:, repeated] = rng.integers(0, n, size=(3, int(repeated.sum())))
        repeated = (idx[0] == idx[1]) | (idx[0] == idx[2]) | (idx[1] == idx[2])
    return idx


def _bisector_centres(p1: FloatArray, p2: FloatArray, p3: FloatArray) -> tuple[FloatArray, ...]:
    """3D Forest's circumcentre: intersection of the bisectors of p1p2 and p2p3.

    Returns centre x, y and a mask of collinear triples (equal slopes). As in 3D Forest, a
    horizontal p1p2 (``p1.y == p2.y``) gives a non-finite centre; a horizontal p2p3 is handled.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        f1 = (p2[:, 0] - p1[:, 0]) / (p1[:, 1] - p2[:, 1])
        f2 = (p3[:, 0] - p2[:, 0]) / (p2[:, 1] - p3[:, 1])
        m1 = 0.5 * (p1 + p2)
        m2 = 0.5 * (p2 + p3)
        horizontal = p2[:, 1] == p3[:, 1]
        x = np.where(
            horizontal, m2[:, 0], (f1 * m1[:, 0] - f2 * m2[:, 0] + m2[:, 1] - m1[:, 1]) / (f1 - f2)
        )
        y = f1 * (x - m1[:, 0]) + m1[:, 1]
    return x, y, f1 == f2


def _window_votes(values: FloatArray, window: float) -> IntArray:
    """``#{j : |v_j - v_i| < window}`` for every i, by sorting (NaN values get and give 0)."""
    finite = np.isfinite(values)
    ordered = np.sort(values[finite])
    votes = np.searchsorted(ordered, values + window, "left") - np.searchsorted(
        ordered, values - window, "right"
    )
    return np.where(finite, votes, 0)


def _mode_3dforest(x: FloatArray, y: FloatArray, r_mm: FloatArray) -> tuple[float, ...]:
    """Independent 1-D modes of |x|, |y| and the integer radius; first index wins ties.

    Returns x, y, radius (metres) and the radius' vote count.
    """
    ix = int(np.argmax(_window_votes(np.abs(x), WINDOW_X_M)))
    iy = int(np.argmax(_window_votes(np.abs(y), WINDOW_Y_M)))
    # integer millimetres: |dr| < 5 mm  <=>  |dr| <= 4 mm, so a window of 4.5 mm is exact
    r_votes = _window_votes(r_mm, WINDOW_R_MM - 0.5)
    ir = int(np.argmax(r_votes))
    return float(x[ix]), float(y[iy]), float(r_mm[ir]) / 1000.0, float(r_votes[ir])


def _mode_joint(x: FloatArray, y: FloatArray, r: FloatArray) -> tuple[float, ...]:
    """Mean of the members of the densest 5 mm bin of (x, y, r); first bin wins ties.

    Returns x, y, radius (metres) and the bin's member count.
    """
    cells = np.floor(np.column_stack([x, y, r]) / BIN_M).astype(np.int64)
    _, first, inverse, counts = np.unique(
        cells, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    best = np.flatnonzero(counts == counts.max())
    winner = best[np.argmin(first[best])]
    members = inverse.ravel() == winner
    return (
        float(x[members].mean()),
        float(y[members].mean()),
        float(r[members].mean()),
        float(counts[winner]),
    )


def fit_circle_rht(
    xy: npt.ArrayLike,
    *,
    n_iter: int = N_ITER,
    variant: Literal["3dforest", "corrected"] = "3dforest",
    rng: RNGLike = None,
) -> CircleFit:
    """Randomized Hough transform circle fit of planar points.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    n_iter : int, default=200
        Random triples (3D Forest's default).
    variant : {"3dforest", "corrected"}, default="3dforest"
        3D Forest's algorithm with its quirks, or the corrected one (see the module docstring).
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; an int is a seed.

    Returns
    -------
    CircleFit
        ``quality["votes_r"]`` is the winning radius' vote count (``"3dforest"``) or
        ``quality["votes"]`` the winning bin's size (``"corrected"``). ``success=False`` with
        fewer than 3 points or when the winning radius is not positive. The ``"3dforest"``
        radius is truncated to whole millimetres.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    >>> fit = fit_circle_rht(np.c_[0.2 * np.cos(t), 0.2 * np.sin(t)], rng=0)
    >>> round(fit.radius_m, 3)
    0.2
    """
    check_choice(variant, RHT_VARIANTS, "variant")
    check_positive_int(n_iter, "n_iter")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")
    rng = check_rng(rng, name="rng")
    origin = pts.mean(axis=0)
    local = pts - origin
    if variant == "3dforest":
        idx = _triples_3dforest(n, int(n_iter), rng)
        p1, p2, p3 = local[idx[0]], local[idx[1]], local[idx[2]]
        cx, cy, collinear = _bisector_centres(p1, p2, p3)
        with np.errstate(invalid="ignore"):
            r_mm = np.floor(np.ceil(np.hypot(p1[:, 0] - cx, p1[:, 1] - cy) * 1e5) / 100)
        # collinear slots keep 3D Forest's initial (0, 0, 0) and still vote
        cx, cy, r_mm = (np.where(collinear, 0.0, v) for v in (cx, cy, r_mm))
        a, b, radius, votes = _mode_3dforest(cx, cy, r_mm)
        quality = {"votes_r": votes}
    else:
        idx = _triples_distinct(n, int(n_iter), rng)
        cx, cy, r, valid = circumcircle(local[idx[0]], local[idx[1]], local[idx[2]])
        if not valid.any():
            return CircleFit.failure(METHOD, n, "every random triple was collinear")
        a, b, radius, votes = _mode_joint(cx[valid], cy[valid], r[valid])
        quality = {"votes": votes}
    if not (math.isfinite(radius) and radius > 0 and math.isfinite(a) and math.isfinite(b)):
        return CircleFit.failure(METHOD, n, "no positive radius won the vote (degenerate points)")
    res = geometric_residuals(local, a, b, radius)
    return CircleFit(
        a + float(origin[0]),
        b + float(origin[1]),
        radius,
        float(np.sqrt(np.mean(res**2))),
        n,
        METHOD,
        quality=quality,
    )


__all__ = ["RHT_VARIANTS", "fit_circle_rht"]
