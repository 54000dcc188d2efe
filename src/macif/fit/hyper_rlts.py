"""HyperRLTS: repeated least trimmed squares with the Hyper fit (Nurunnabi et al.).

For ``n_iter`` random triples of points: the exact circle through the triple, the ``h`` points
(50 %) closest to its perimeter, a Hyper refit of those; the refit with the lowest mean squared
residual wins. MACiF fits every section with it first (paper section 3.4). Fully vectorised over
the iterations: residuals from matrix products, one ``partition`` for the h-subsets, their
moments from one mask-weighted matrix product and one batched Hyper fit.

References
----------
Nurunnabi, A., Sadahiro, Y., Laefer, D. F. (2018). Robust statistical approaches for circle
fitting in laser scanning three-dimensional point cloud data. Pattern Recognition 81, 417-431.
https://doi.org/10.1016/j.patcog.2018.04.010
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from .._typing import FloatArray, RNGLike
from .._validation import check_choice, check_xy
from ..errors import InvalidInputError
from ..geometry import circumcircle
from ..robust import robust_z
from ._result import CircleFit
from .algebraic import algebraic_circles, circles_from_moments

METHOD = "hyper_rlts"


def n_iterations(
    probability: float = 0.9999, outlier_fraction: float = 0.5, sample_size: int = 3
) -> int:
    """Random subsets needed so one is outlier-free with ``probability`` (ALGORITHMS.md 2.2).

    ``ceil(log(1 - P) / log(1 - (1 - eps)**h0))``; the defaults give the paper's 69.

    >>> n_iterations()
    69
    """
    if not (0 < probability < 1 and 0 <= outlier_fraction < 1 and sample_size >= 1):
        raise InvalidInputError(
            "n_iterations needs 0 < probability < 1, 0 <= outlier_fraction < 1, sample_size >= 1"
        )
    p_clean = (1 - outlier_fraction) ** sample_size
    return math.ceil(math.log(1 - probability) / math.log(1 - p_clean))


def _draw_triples(local: FloatArray, n_iter: int, rng: np.random.Generator) -> FloatArray:
    """Up to ``n_iter`` non-degenerate random triples' circumcircles, shape (k, 3): x, y, r.

    Degenerate triples (repeated index, collinear) are redrawn and not counted, with at most
    ``10 * n_iter`` draws in total.
    """
    n = len(local)
    found: list[FloatArray] = []
    n_found = 0
    n_drawn = 0
    while n_found < n_iter and n_drawn < 10 * n_iter:
        batch = max(2 * (n_iter - n_found), 8)
        idx = rng.integers(0, n, size=(batch, 3))
        n_drawn += batch
        distinct = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        idx = idx[distinct]
        cx, cy, r, valid = circumcircle(local[idx[:, 0]], local[idx[:, 1]], local[idx[:, 2]])
        good = np.column_stack([cx, cy, r])[valid]
        found.append(good)
        n_found += len(good)
    circles = np.concatenate(found) if found else np.empty((0, 3))
    return circles[:n_iter]


def _abs_residuals(
    basis: FloatArray, w: FloatArray, a: FloatArray, b: FloatArray, r: FloatArray
) -> FloatArray:
    """``| ||p_j - c_i|| - r_i |`` for k circles and n points, shape (k, n), metres.

    ``basis`` is ``[x; y; 1]`` (3, n) and ``w = x**2 + y**2``: the squared distances come from one
    matrix product, ``w - 2 a x - 2 b y + a**2 + b**2``, and the rest is done in place.
    """
    coef = np.column_stack([-2.0 * a, -2.0 * b, a * a + b * b])
    d = coef @ basis
    d += w
    np.maximum(d, 0.0, out=d)
    np.sqrt(d, out=d)
    d -= r[:, None]
    return np.abs(d, out=d)


def _h_subsets(dist: FloatArray, h: int) -> FloatArray:
    """0/1 weights (k, n) of the ``h`` smallest values of each row; ties go to lower indices."""
    kth = np.partition(dist, h - 1, axis=1)[:, h - 1 : h]
    weights = np.less_equal(dist, kth, out=np.empty_like(dist), casting="unsafe")
    excess = np.flatnonzero(weights.sum(axis=1) > h)
    if len(excess):
        rows = dist[excess]
        below = rows < kth[excess]
        tied = rows == kth[excess]
        n_keep = h - below.sum(axis=1, keepdims=True)
        weights[excess] = below | (tied & (np.cumsum(tied, axis=1) <= n_keep))
    return weights


def _subset_moments(weights: FloatArray, features: FloatArray, h: int) -> tuple[FloatArray, ...]:
    """Centroids and central moments of each weighted subset, from one matrix product.

    ``features`` holds per point ``[w**2, w x, w y, w, x**2, x y, y**2, x, y]``; with ``g = (w, x,
    y, 1)`` and the subset means ``G = E[g g^T]``, ``z = g . (1, -2 mx, -2 my, |m|**2)`` is linear
    in ``g``, so every moment of :func:`~macif.fit.algebraic.circles_from_moments` is a
    quadratic form of ``G``.
    """
    e_ww, e_wx, e_wy, e_w, e_xx, e_xy, e_yy, e_x, e_y = (weights @ features / h).T
    m2 = e_x * e_x + e_y * e_y
    # c = G (1, -2 mx, -2 my, |m|^2)
    c0 = e_ww - 2 * e_x * e_wx - 2 * e_y * e_wy + m2 * e_w
    c1 = e_wx - 2 * e_x * e_xx - 2 * e_y * e_xy + m2 * e_x
    c2 = e_wy - 2 * e_x * e_xy - 2 * e_y * e_yy + m2 * e_y
    c3 = e_w - m2
    mxz = c1 - e_x * c3
    myz = c2 - e_y * c3
    mzz = c0 - 2 * e_x * c1 - 2 * e_y * c2 + m2 * c3
    return (e_x, e_y, e_xx - e_x * e_x, e_yy - e_y * e_y, e_xy - e_x * e_y, mxz, myz, mzz)


def fit_circle_hyper_rlts(
    xy: npt.ArrayLike,
    *,
    n_iter: int | None = None,
    h_frac: float = 0.5,
    mse_on: Literal["hsubset", "trimmed"] = "hsubset",
    r_max_m: float | None = None,
    reweight: bool = True,
    reweight_cutoff: float = 2.5,
    max_points: int | None = None,
    rng: RNGLike = None,
) -> CircleFit:
    """HyperRLTS circle fit of planar points.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    n_iter : int, optional
        Random triples; default :func:`n_iterations` ``()`` = 69 (P = 0.9999, eps = 0.5, h0 = 3).
    h_frac : float, default=0.5
        Share of the points kept closest to each candidate circle, ``h = ceil(h_frac * n)``.
    mse_on : {"hsubset", "trimmed"}, default="hsubset"
        Objective of the refit: mean squared residual over the h-subset it was fitted on, or the
        mean of the ``h`` smallest squared residuals over all points (the exact LTS objective).
    r_max_m : float, optional
        Reject refits with a larger radius (a dense straight branch fits a huge circle well).
    reweight : bool, default=True
        Finish with the reweighting step of reweighted LTS (Rousseeuw; Nurunnabi et al.'s
        RLTS): a Hyper refit of every point whose residual to the winning circle has a robust
        z-score <= ``reweight_cutoff``. Not described in the MACiF paper; ``False`` gives the
        paper's plain LTS winner. It halves the spread of the radius on real sections (TreeScope
        DBH RMSE over seeds 0-9: median 1.53 cm without, 1.09 cm with).
    reweight_cutoff : float, default=2.5
        Robust z-score cutoff of the reweighting step (MACiF's Rz cutoff).
    max_points : int, optional
        Cap on the points the LTS search sees (a seeded random sample; see
        :func:`hyper_rlts_runs`); default: all.
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; an int is a seed.

    Returns
    -------
    CircleFit
        ``quality["mse_m2"]`` is the winning objective; ``rmse_m`` its square root.
    """
    return hyper_rlts_runs(
        xy,
        1,
        n_iter=n_iter,
        h_frac=h_frac,
        mse_on=mse_on,
        r_max_m=r_max_m,
        reweight=reweight,
        reweight_cutoff=reweight_cutoff,
        rng=rng,
    )[0]


def hyper_rlts_runs(
    xy: npt.ArrayLike,
    n_runs: int,
    *,
    n_iter: int | None = None,
    h_frac: float = 0.5,
    mse_on: Literal["hsubset", "trimmed"] = "hsubset",
    r_max_m: float | None = None,
    reweight: bool = True,
    reweight_cutoff: float = 2.5,
    max_points: int | None = None,
    rng: RNGLike = None,
) -> list[CircleFit]:
    """``n_runs`` independent HyperRLTS fits of the same points, computed in one batch.

    The triples of all runs are drawn at once (run ``i`` gets the ``i``-th block of ``n_iter``),
    so this is one vectorised pass instead of ``n_runs`` calls; ``n_runs=1`` is exactly
    :func:`fit_circle_hyper_rlts` (same options). MACiF's Monte Carlo refits use it.

    ``max_points`` (default None: all) caps the points the LTS search sees with a seeded random
    sample; the reweighting step still refits from every point. It bounds the cost on the very
    dense sections of simulated branches (tens of thousands of points).
    """
    check_choice(mse_on, ("hsubset", "trimmed"), "mse_on")
    if not 0 < h_frac <= 1:
        raise InvalidInputError(f"h_frac must be in (0, 1], got {h_frac!r}")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return [CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")] * n_runs
    rng = np.random.default_rng(rng)
    n_iter = n_iterations() if n_iter is None else int(n_iter)
    origin = pts.mean(axis=0)
    local = pts - origin
    if n == 3:
        cx, cy, r, valid = circumcircle(local[0], local[1], local[2])
        if not valid:
            return [CircleFit.failure(METHOD, n, "the 3 points are collinear")] * n_runs
        fit = CircleFit(
            float(cx + origin[0]),
            float(cy + origin[1]),
            float(r),
            0.0,
            n,
            METHOD,
            quality={"mse_m2": 0.0},
        )
        return [fit] * n_runs
    # the LTS search runs on at most max_points of the points; the reweighting step uses all
    sample = local
    if max_points is not None and n > max_points:
        sample = local[np.sort(rng.choice(n, int(max_points), replace=False))]
    m = len(sample)
    seeds = _draw_triples(sample, n_iter * n_runs, rng)
    if len(seeds) == 0:
        return [
            CircleFit.failure(METHOD, n, "all random triples were collinear or repeated")
        ] * n_runs
    h = max(3, math.ceil(h_frac * m))
    x = sample[:, 0]
    y = sample[:, 1]
    w = x * x + y * y
    basis = np.vstack([x, y, np.ones(m)])
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = _h_subsets(_abs_residuals(basis, w, seeds[:, 0], seeds[:, 1], seeds[:, 2]), h)
        features = np.column_stack([w * w, w * x, w * y, w, x * x, x * y, y * y, x, y])
        moments = _subset_moments(weights, features, h)
        a, b, r = circles_from_moments(*moments, "hyper")
        # distances to the refined centres: |p - c| = residual + r
        dist = _abs_residuals(basis, w, a, b, np.zeros_like(r))
        if mse_on == "hsubset":
            # mean (d - r)^2 = E[d^2] - 2 r E[d] + r^2, with E[d^2] from the subset moments
            mx, my, mxx, myy = moments[:4]
            mean_d2 = mxx + myy + (mx - a) ** 2 + (my - b) ** 2
            mean_d = np.einsum("ij,ij->i", dist, weights) / h
            mse = np.maximum(mean_d2 - 2 * r * mean_d + r * r, 0.0)
        else:
            dist -= r[:, None]
            dist *= dist
            mse = np.partition(dist, h - 1, axis=1)[:, :h].mean(axis=1)
    ok = np.isfinite(mse) & np.isfinite(r)
    if r_max_m is not None:
        ok &= r <= r_max_m
    score = np.where(ok, mse, np.inf)
    fits = []
    for block in np.array_split(np.arange(len(seeds)), n_runs):
        if block.size == 0 or not np.isfinite(score[block]).any():
            fits.append(
                CircleFit.failure(
                    METHOD, n, "no refined circle was valid (degenerate or above r_max_m)"
                )
            )
            continue
        best = int(block[np.argmin(score[block])])
        quality = {"mse_m2": float(mse[best]), "n_iter": float(block.size), "h": float(h)}
        ca, cb, cr = float(a[best]), float(b[best]), float(r[best])
        rmse = float(np.sqrt(mse[best]))
        if reweight:
            refit = _reweighted(local, ca, cb, cr, reweight_cutoff)
            if refit is not None:
                ca, cb, cr, rmse, n_inliers = refit
                quality["n_inliers"] = float(n_inliers)
        fits.append(
            CircleFit(
                ca + float(origin[0]), cb + float(origin[1]), cr, rmse, n, METHOD, quality=quality
            )
        )
    return fits


def _reweighted(
    local: FloatArray, a: float, b: float, r: float, cutoff: float
) -> tuple[float, float, float, float, int] | None:
    """The reweighting step of reweighted LTS (ALGORITHMS.md 2.6): Hyper refit of the inliers.

    Inliers are the points whose geometric residual to the LTS circle has a robust z-score
    (median, MAD x 1.4826) of at most ``cutoff``. Returns None (keep the LTS circle) when fewer
    than 3 inliers remain or the refit is degenerate.
    """
    residual = np.hypot(local[:, 0] - a, local[:, 1] - b) - r
    inliers = robust_z(residual) <= cutoff
    if inliers.sum() < 3:
        return None
    ra, rb, rr = algebraic_circles(local[inliers, 0][None, :], local[inliers, 1][None, :], "hyper")
    if not np.isfinite(rr[0]):
        return None
    d = np.hypot(local[inliers, 0] - ra[0], local[inliers, 1] - rb[0]) - rr[0]
    return (
        float(ra[0]),
        float(rb[0]),
        float(rr[0]),
        float(np.sqrt(np.mean(d * d))),
        int(inliers.sum()),
    )


__all__ = ["fit_circle_hyper_rlts", "hyper_rlts_runs", "n_iterations"]
