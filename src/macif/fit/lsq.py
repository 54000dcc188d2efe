"""Geometric least-squares circle fit: the "LS" of 3DFin and of the MACiF paper.

The default ``variant="geometric_reduced"`` minimises ``sum (r_i - mean(r))**2`` over the centre
only, with ``r_i = ||p_i - c||`` and the radius eliminated (``R = mean(r_i)``), by MINPACK's
Levenberg-Marquardt (``scipy.optimize.leastsq``, ``maxfev=2000``) from the centroid: exactly
``dendromatics.sections.fit_circle`` (3DFin) and the SciPy-Cookbook "leastsq" circle
(``docs/algorithms.md`` §2.1). ``variant="lm"`` is the full Levenberg-Marquardt over ``(a, b, R)``
minimising ``sum (r_i - R)**2`` from the Hyper fit (``docs/algorithms.md`` §2.1). Both work on points
centred on their centroid in float64, so UTM-sized offsets cost no precision.

References
----------
Laino, D., Cabo, C., Prendes, C., et al. (2024). 3DFin: a software for automated 3D forest
inventories from terrestrial point clouds. Forestry 97(4), 479-496.
https://doi.org/10.1093/forestry/cpae020
Chernov, N., Lesort, C. (2005). Least squares fitting of circles. Journal of Mathematical
Imaging and Vision 23, 239-252. https://doi.org/10.1007/s10851-005-0482-8
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import leastsq

from .._typing import FloatArray
from .._validation import check_choice, check_xy
from ._result import CircleFit, geometric_residuals
from .algebraic import algebraic_circles, degenerate_scatter

METHOD = "lsq"
LSQ_VARIANTS: tuple[str, ...] = ("geometric_reduced", "lm")
#: MINPACK evaluation cap used by dendromatics.
MAXFEV = 2000


def _reduced_residuals(c: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    r = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2)
    return r - r.mean()  # type: ignore[no-any-return]


def _full_residuals(p: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    return np.hypot(x - p[0], y - p[1]) - p[2]  # type: ignore[no-any-return]


def _full_jacobian(p: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    dx = x - p[0]
    dy = y - p[1]
    r = np.hypot(dx, dy)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.column_stack([-dx / r, -dy / r, -np.ones_like(r)])


def fit_circle_lsq(
    xy: npt.ArrayLike, *, variant: Literal["geometric_reduced", "lm"] = "geometric_reduced"
) -> CircleFit:
    """Geometric least-squares circle fit of planar points.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    variant : {"geometric_reduced", "lm"}, default="geometric_reduced"
        ``"geometric_reduced"``: 3DFin's fit (centre by MINPACK LM from the centroid, radius the
        mean distance); ``"lm"``: LM over centre and radius from the Hyper fit.

    Returns
    -------
    CircleFit
        ``success=False`` with fewer than 3 points, collinear or coincident points, or when
        MINPACK reports no convergence (``quality["ier"]`` is its flag).

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    >>> fit = fit_circle_lsq(np.c_[5e5 + 0.2 * np.cos(t), 4.5e6 + 0.2 * np.sin(t)])
    >>> round(fit.x_m - 5e5, 9), round(fit.y_m - 4.5e6, 9), round(fit.radius_m, 9)
    (0.0, 0.0, 0.2)
    """
    check_choice(variant, LSQ_VARIANTS, "variant")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")
    origin = pts.mean(axis=0)
    local = pts - origin
    x = local[:, 0]
    y = local[:, 1]
    if degenerate_scatter(np.mean(x * x), np.mean(y * y), np.mean(x * y)):
        return CircleFit.failure(METHOD, n, "degenerate points (collinear or coincident)")
    with np.errstate(divide="ignore", invalid="ignore"):
        if variant == "geometric_reduced":
            centre, ier = leastsq(_reduced_residuals, np.zeros(2), args=(x, y), maxfev=MAXFEV)
            a, b = centre
            radius = float(np.hypot(x - a, y - b).mean())
        else:
            a0, b0, r0 = algebraic_circles(x[None, :], y[None, :], "hyper")
            start = np.array([a0[0], b0[0], r0[0]])
            if not np.isfinite(start).all():
                return CircleFit.failure(METHOD, n, "the Hyper start of the LM fit failed")
            params, ier = leastsq(
                _full_residuals, start, args=(x, y), Dfun=_full_jacobian, maxfev=MAXFEV
            )
            a, b, radius = params
            radius = abs(float(radius))
    if ier not in (1, 2, 3, 4):
        return CircleFit.failure(METHOD, n, f"MINPACK did not converge (ier={ier})", ier=float(ier))
    if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(radius) and radius > 0):
        return CircleFit.failure(METHOD, n, "the least-squares fit is not finite")
    res = geometric_residuals(local, a, b, radius)
    return CircleFit(
        float(a + origin[0]),
        float(b + origin[1]),
        float(radius),
        float(np.sqrt(np.mean(res**2))),
        n,
        METHOD,
        quality={"ier": float(ier)},
    )


__all__ = ["LSQ_VARIANTS", "fit_circle_lsq"]
