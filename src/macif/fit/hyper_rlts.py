"""HyperRLTS: repeated least trimmed squares with the Hyper fit (Nurunnabi et al.).

For ``n_iter`` random triples of points: the exact circle through the triple, the ``h`` points
(50 %) closest to its perimeter, a Hyper refit of those; the refit with the lowest mean squared
residual wins. MACiF fits every section with it first (paper section 3.4). Fully vectorised over
the iterations: one ``argpartition`` and one batched Hyper fit, no Python loop over iterations.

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
from ._result import CircleFit
from .algebraic import algebraic_circles

METHOD = "hyper_rlts"


def n_iterations(probability: float = 0.9999, outlier_fraction: float = 0.5, sample_size: int = 3) -> int:
    """Random subsets needed so one is outlier-free with ``probability`` (ALGORITHMS.md 2.2).

    ``ceil(log(1 - P) / log(1 - (1 - eps)**h0))``; the defaults give the paper's 69.

    >>> n_iterations()
    69
    """
    if not (0 < probability < 1 and 0 <= outlier_fraction < 1 and sample_size >= 1):
        raise InvalidInputError(
            "n_iterations needs 0 < probability < 1, 0 <= outlier_fraction < 1, sample_size >= 1"
        )
    return math.ceil(math.log(1 - probability) / math.log(1 - (1 - outlier_fraction) ** sample_size))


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


def fit_circle_hyper_rlts(
    xy: npt.ArrayLike,
    *,
    n_iter: int | None = None,
    h_frac: float = 0.5,
    mse_on: Literal["hsubset", "trimmed"] = "hsubset",
    r_max_m: float | None = None,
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
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; an int is a seed.

    Returns
    -------
    CircleFit
        ``quality["mse_m2"]`` is the winning objective; ``rmse_m`` its square root.
    """
    check_choice(mse_on, ("hsubset", "trimmed"), "mse_on")
    if not 0 < h_frac <= 1:
        raise InvalidInputError(f"h_frac must be in (0, 1], got {h_frac!r}")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")
    rng = np.random.default_rng(rng)
    n_iter = n_iterations() if n_iter is None else int(n_iter)
    origin = pts.mean(axis=0)
    local = pts - origin
    if n == 3:
        cx, cy, r, valid = circumcircle(local[0], local[1], local[2])
        if not valid:
            return CircleFit.failure(METHOD, n, "the 3 points are collinear")
        return CircleFit(float(cx + origin[0]), float(cy + origin[1]), float(r), 0.0, n, METHOD,
                         quality={"mse_m2": 0.0})
    seeds = _draw_triples(local, n_iter, rng)
    if len(seeds) == 0:
        return CircleFit.failure(METHOD, n, "all random triples were collinear or repeated")
    h = max(3, math.ceil(h_frac * n))
    d2 = (np.hypot(local[None, :, 0] - seeds[:, 0:1], local[None, :, 1] - seeds[:, 1:2]) - seeds[:, 2:3]) ** 2
    if h < n:
        subset = np.argpartition(d2, h - 1, axis=1)[:, :h]
    else:
        subset = np.broadcast_to(np.arange(n), (len(seeds), n))
    sx = local[subset, 0]
    sy = local[subset, 1]
    a, b, r = algebraic_circles(sx, sy, "hyper")
    with np.errstate(invalid="ignore"):
        if mse_on == "hsubset":
            mse = ((np.hypot(sx - a[:, None], sy - b[:, None]) - r[:, None]) ** 2).mean(axis=1)
        else:
            all_d2 = (np.hypot(local[None, :, 0] - a[:, None], local[None, :, 1] - b[:, None]) - r[:, None]) ** 2
            mse = np.partition(all_d2, h - 1, axis=1)[:, :h].mean(axis=1)
    ok = np.isfinite(mse) & np.isfinite(r)
    if r_max_m is not None:
        ok &= r <= r_max_m
    if not ok.any():
        return CircleFit.failure(METHOD, n, "no refined circle was valid (degenerate or above r_max_m)")
    best = int(np.argmin(np.where(ok, mse, np.inf)))
    return CircleFit(
        float(a[best] + origin[0]),
        float(b[best] + origin[1]),
        float(r[best]),
        float(np.sqrt(mse[best])),
        n,
        METHOD,
        quality={"mse_m2": float(mse[best]), "n_iter": float(len(seeds)), "h": float(h)},
    )


__all__ = ["fit_circle_hyper_rlts", "n_iterations"]
