"""Algebraic circle fits: Kasa, Pratt, Taubin and Hyper, vectorised over many point subsets.

All four work on moments of the points centred on their centroid (float64), which makes them
invariant to large coordinate offsets such as UTM ones. Hyper and Pratt share the centre and
``eta``; they differ only in the radius (``R_H**2 = R_P**2 - 4 eta``). See ``docs/algorithms.md``
§2.2.

References
----------
Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE Trans. Instrum. Meas.
25(1), 8-14. https://doi.org/10.1109/TIM.1976.6312298
Pratt, V. (1987). Direct least-squares fitting of algebraic surfaces. SIGGRAPH 21(4), 145-152.
https://doi.org/10.1145/37402.37420
Taubin, G. (1991). Estimation of planar curves, surfaces... IEEE TPAMI 13(11), 1115-1138.
https://doi.org/10.1109/34.103273
Al-Sharadqah, A., Chernov, N. (2009). Error analysis for circle fitting algorithms. Electronic
Journal of Statistics 3, 886-911. https://doi.org/10.1214/09-EJS419
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from .._scalar import NEWTON_MAX_ITER, newton_root_scalar
from .._typing import FloatArray
from .._validation import check_xy
from ..errors import InvalidInputError
from ._result import CircleFit, geometric_residuals

AlgebraicVariant = Literal["kasa", "pratt", "taubin", "hyper"]
ALGEBRAIC_VARIANTS: tuple[str, ...] = ("kasa", "pratt", "taubin", "hyper")

def _central_moments(x: FloatArray, y: FloatArray) -> tuple[FloatArray, ...]:
    """Moments of points centred per row: arrays of shape (k, n) -> 8 arrays of shape (k,)."""
    xm = x.mean(axis=-1, keepdims=True)
    ym = y.mean(axis=-1, keepdims=True)
    u = x - xm
    v = y - ym
    z = u * u + v * v
    # one reduction over the six products instead of six (small sections are overhead-bound)
    mxx, myy, mxy, mxz, myz, mzz = np.stack([u * u, v * v, u * v, u * z, v * z, z * z]).mean(axis=-1)
    return xm[..., 0], ym[..., 0], mxx, myy, mxy, mxz, myz, mzz


def degenerate_scatter(mxx: FloatArray, myy: FloatArray, mxy: FloatArray) -> FloatArray:
    """True where centred points are collinear or coincident (singular 2x2 scatter matrix)."""
    mz = mxx + myy
    return (mxx * myy - mxy * mxy) <= 1e-12 * mz * mz  # type: ignore[no-any-return]


def _newton_root(
    a0: FloatArray, a1: FloatArray, a2: FloatArray, a3: FloatArray, a4: float
) -> FloatArray:
    """Root of ``a0 + a1 e + a2 e^2 + a3 e^3 + a4 e^4`` by Newton from 0, as Chernov stops it."""
    if a0.size == 1:  # one circle: plain floats are ~50x faster than size-1 arrays
        root = newton_root_scalar(
            float(a0.flat[0]),
            float(a1.flat[0]),
            float(a2.flat[0]),
            float(np.asarray(a3).flat[0]),
            a4,
        )
        return np.full(a0.shape, root)
    eta = np.zeros_like(a0)
    p = a0.copy()
    active = np.ones(a0.shape, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(NEWTON_MAX_ITER):
            dp = a1 + eta * (2 * a2 + eta * (3 * a3 + 4 * a4 * eta))
            eta_new = eta - p / dp
            p_new = a0 + eta_new * (a1 + eta_new * (a2 + eta_new * (a3 + a4 * eta_new)))
            step_ok = active & np.isfinite(eta_new) & (eta_new != eta) & (np.abs(p_new) < np.abs(p))
            eta = np.where(step_ok, eta_new, eta)
            p = np.where(step_ok, p_new, p)
            active = step_ok
            if not active.any():
                break
    return eta


def algebraic_circles(
    x: FloatArray, y: FloatArray, variant: AlgebraicVariant = "hyper"
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Fit one circle per row of ``x``, ``y`` (shape (k, n)): centres and radii, shape (k,).

    Rows whose points are degenerate (collinear, coincident) give NaN.
    """
    if len(x) == 1 and variant == "hyper" and x.shape[1] >= 3:
        from ._hyper_rlts_kernel import hyper_circle  # the compiled Hyper fit, same formulas

        a1, b1, r1 = hyper_circle(np.ascontiguousarray(x[0]), np.ascontiguousarray(y[0]))
        return np.array([a1]), np.array([b1]), np.array([r1])
    moments = _central_moments(x, y)
    if len(x) == 1:  # numpy scalars are several times faster than 1-element arrays
        a, b, r = circles_from_moments(*(np.float64(m[0]) for m in moments), variant)
        return np.reshape(a, 1), np.reshape(b, 1), np.reshape(r, 1)
    return circles_from_moments(*moments, variant)


def circles_from_moments(
    xm: FloatArray,
    ym: FloatArray,
    mxx: FloatArray,
    myy: FloatArray,
    mxy: FloatArray,
    mxz: FloatArray,
    myz: FloatArray,
    mzz: FloatArray,
    variant: AlgebraicVariant = "hyper",
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Circles from centroids ``xm, ym`` and central moments (docs/algorithms.md §2.2), shape (k,).

    The moments are means over each point set of ``u**2, v**2, u v, u z, v z, z**2`` with
    ``u, v`` the coordinates relative to the centroid and ``z = u**2 + v**2``.
    """
    mz = mxx + myy
    degenerate = degenerate_scatter(mxx, myy, mxy)
    with np.errstate(divide="ignore", invalid="ignore"):
        if variant == "kasa":
            det = mxx * myy - mxy * mxy
            a = 0.5 * (mxz * myy - myz * mxy) / det
            b = 0.5 * (myz * mxx - mxz * mxy) / det
            r2 = a * a + b * b + mz
        else:
            cov_xy = mxx * myy - mxy * mxy
            var_z = mzz - mz * mz
            a0 = mxz * (mxz * myy - myz * mxy) + myz * (myz * mxx - mxz * mxy) - var_z * cov_xy
            a1 = var_z * mz + 4 * cov_xy * mz - mxz * mxz - myz * myz
            if variant == "taubin":
                a2 = -3 * mz * mz - mzz
                eta = _newton_root(a0, a1, a2, 4 * mz, 0.0)
            else:  # hyper and pratt share eta and the centre
                a2 = 4 * cov_xy - 3 * mz * mz - mzz
                eta = _newton_root(a0, a1, a2, np.zeros_like(a0), 4.0)
            det = eta * eta - eta * mz + cov_xy
            a = (mxz * (myy - eta) - myz * mxy) / (2 * det)
            b = (myz * (mxx - eta) - mxz * mxy) / (2 * det)
            offset = {"taubin": 0.0, "hyper": -2.0, "pratt": 2.0}[variant]
            r2 = a * a + b * b + mz + offset * eta
        radius = np.sqrt(np.where(r2 > 0, r2, np.nan))
    bad = degenerate | ~np.isfinite(radius) | ~np.isfinite(a) | ~np.isfinite(b)
    return (
        np.where(bad, np.nan, a + xm),
        np.where(bad, np.nan, b + ym),
        np.where(bad, np.nan, radius),
    )


def fit_circle_algebraic(xy: npt.ArrayLike, *, variant: AlgebraicVariant = "hyper") -> CircleFit:
    """Algebraic circle fit (Kasa, Pratt, Taubin or Hyper) of planar points.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    variant : {"kasa", "pratt", "taubin", "hyper"}, default="hyper"
        Which algebraic fit.

    Returns
    -------
    CircleFit
        ``success=False`` with fewer than 3 points or degenerate (collinear) points.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    >>> fit = fit_circle_algebraic(np.c_[3 + 0.2 * np.cos(t), 4 + 0.2 * np.sin(t)])
    >>> round(fit.x_m, 9), round(fit.y_m, 9), round(fit.radius_m, 9)
    (3.0, 4.0, 0.2)
    """
    if variant not in ALGEBRAIC_VARIANTS:
        raise InvalidInputError(f"variant must be one of {ALGEBRAIC_VARIANTS}, got {variant!r}")
    pts = check_xy(xy)
    n = len(pts)
    if n < 3:
        return CircleFit.failure(variant, n, f"needs at least 3 points, got {n}")
    origin = pts.mean(axis=0)
    local = pts - origin
    a, b, r = algebraic_circles(local[None, :, 0], local[None, :, 1], variant)
    if not np.isfinite(r[0]):
        return CircleFit.failure(variant, n, "degenerate points (collinear or coincident)")
    res = geometric_residuals(local, a[0], b[0], r[0])
    return CircleFit(
        float(a[0] + origin[0]),
        float(b[0] + origin[1]),
        float(r[0]),
        float(np.sqrt(np.mean(res**2))),
        n,
        variant,
    )
