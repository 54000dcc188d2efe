"""HyperRLTS: repeated least trimmed squares with the Hyper fit (Nurunnabi et al.).

For ``n_iter`` random triples of points: the exact circle through the triple, the ``h`` points
(50 %) closest to its perimeter, a Hyper refit of those; the refit with the lowest mean squared
residual wins. MACiF fits every section with it first (paper section 3.4). Fully vectorised over
the iterations: the triples are drawn here with the numpy Generator, and the per-candidate work
(residuals, the h-th smallest by selection, the h-subset moments, the Hyper refit and its
objective) and the reweighting step run in compiled numba loops
(:mod:`macif.fit._hyper_rlts_kernel`), ~6x faster than the former vectorised numpy code.

References
----------
Nurunnabi, A., Sadahiro, Y., Laefer, D. F. (2018). Robust statistical approaches for circle
fitting in laser scanning three-dimensional point cloud data. Pattern Recognition 81, 417-431.
https://doi.org/10.1016/j.patcog.2018.04.010
"""

from __future__ import annotations

import itertools
import math
from types import ModuleType
from typing import Literal

import numpy as np
import numpy.typing as npt

from .._scalar import circumcircle_scalar
from .._typing import FloatArray, RNGLike
from .._validation import check_choice, check_in_range, check_rng, check_xy
from ..errors import InvalidInputError
from ._result import CircleFit

METHOD = "hyper_rlts"


def n_iterations(
    probability: float = 0.9999, outlier_fraction: float = 0.5, sample_size: int = 3
) -> int:
    """Random subsets needed so one is outlier-free with ``probability`` (docs/algorithms.md §2.3).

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


def _draw_triples(
    x: FloatArray, y: FloatArray, n_iter: int, rng: np.random.Generator
) -> FloatArray:
    """Up to ``n_iter`` non-degenerate random triples' circumcircles, shape (k, 3): x, y, r.

    Degenerate triples (repeated index, collinear) are redrawn and not counted, with at most
    ``10 * n_iter`` draws in total.
    """
    from .._geometry_kernel import triple_circles

    found: list[FloatArray] = []
    n_found = 0
    n_drawn = 0
    while n_found < n_iter and n_drawn < 10 * n_iter:
        batch = max(2 * (n_iter - n_found), 8)
        good = triple_circles(x, y, rng.integers(0, len(x), size=(batch, 3)))
        n_drawn += batch
        found.append(good)
        n_found += len(good)
    circles = found[0] if len(found) == 1 else np.concatenate(found)
    return circles[:n_iter]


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
        max_points=max_points,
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
    check_in_range(h_frac, "h_frac", 0, 1)
    if max_points is not None and max_points < 3:
        raise InvalidInputError(f"max_points must be at least 3, got {max_points!r}")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return [CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")] * n_runs
    rng = check_rng(rng, name="rng")
    n_iter = n_iterations() if n_iter is None else int(n_iter)
    # centred on the centroid; contiguous columns for the kernels (an axis-0 mean of the (n, 2)
    # array costs more than the whole rest of this set-up)
    x_all = pts[:, 0].copy()
    y_all = pts[:, 1].copy()
    origin = (float(x_all.sum()) / n, float(y_all.sum()) / n)  # = .mean(), without its overhead
    x_all -= origin[0]
    y_all -= origin[1]
    if n == 3:
        corners = (float(v) for pair in zip(x_all, y_all) for v in pair)
        cx, cy, r, valid = circumcircle_scalar(*corners)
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
    x, y = x_all, y_all
    if max_points is not None and n > max_points:
        keep = np.sort(rng.choice(n, int(max_points), replace=False))
        x, y = x_all[keep], y_all[keep]
    m = len(x)
    seeds = _draw_triples(x, y, n_iter * n_runs, rng)
    if len(seeds) == 0:
        return [
            CircleFit.failure(METHOD, n, "all random triples were collinear or repeated")
        ] * n_runs
    h = max(3, math.ceil(h_frac * m))
    kernel = _kernel()
    a, b, r, mse = kernel.lts_search(x, y, seeds, h, mse_on == "trimmed").T
    ok = np.isfinite(mse) & np.isfinite(r)
    if r_max_m is not None:
        ok &= r <= r_max_m
    score = np.where(ok, mse, np.inf)
    fits = []
    for start, stop in _blocks(len(seeds), n_runs):
        if stop == start or not np.isfinite(score[start:stop]).any():
            fits.append(
                CircleFit.failure(
                    METHOD, n, "no refined circle was valid (degenerate or above r_max_m)"
                )
            )
            continue
        best = start + int(np.argmin(score[start:stop]))
        quality = {"mse_m2": float(mse[best]), "n_iter": float(stop - start), "h": float(h)}
        ca, cb, cr = float(a[best]), float(b[best]), float(r[best])
        rmse = math.sqrt(mse[best])
        if reweight:
            ra, rb, rr, rrmse, n_inliers = kernel.reweight(
                x_all, y_all, ca, cb, cr, float(reweight_cutoff)
            )
            if n_inliers >= 3 and math.isfinite(rr):  # else keep the LTS circle
                ca, cb, cr, rmse = ra, rb, rr, rrmse
                quality["n_inliers"] = float(n_inliers)
        fits.append(CircleFit(ca + origin[0], cb + origin[1], cr, rmse, n, METHOD, quality=quality))
    return fits


def _blocks(n_items: int, n_blocks: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of ``n_blocks`` consecutive blocks as :func:`numpy.array_split` cuts
    ``n_items`` (the first ``n_items % n_blocks`` blocks one longer)."""
    size, extra = divmod(n_items, n_blocks)
    bounds = [0]
    for i in range(n_blocks):
        bounds.append(bounds[-1] + size + (i < extra))
    return list(itertools.pairwise(bounds))


def _kernel() -> ModuleType:
    """The numba kernels, imported on first use so ``import macif`` does not load numba."""
    from . import _hyper_rlts_kernel

    return _hyper_rlts_kernel


__all__ = ["fit_circle_hyper_rlts", "hyper_rlts_runs", "n_iterations"]
