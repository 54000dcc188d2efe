"""Plane geometry of circles: circumcircles of point triples and the circle IoU.

All functions are vectorised over leading array dimensions; lengths are metres.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray

#: Relative size below which three points count as collinear (|cross| / (|p2-p1| |p3-p1|)).
COLLINEAR_TOLERANCE = 1e-10
#: Centre distance, relative to the larger radius, below which two discs count as concentric
#: (the lens formula divides by the distance; the IoU changes by less than this there).
CONCENTRIC_TOLERANCE = 1e-12


def circumcircle(
    p1: npt.ArrayLike, p2: npt.ArrayLike, p3: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Circle through three points, vectorised.

    Parameters
    ----------
    p1, p2, p3 : array-like of shape (..., 2)
        The three points, metres.

    Returns
    -------
    x_m, y_m, radius_m : ndarray of shape (...)
        Centre and radius; NaN where the points are collinear or coincide.
    valid : ndarray of bool, shape (...)
        False for degenerate triples.

    Notes
    -----
    Each triple is :func:`_circumcircle`, compiled (:mod:`macif._geometry_kernel`).
    """
    from ._geometry_kernel import circumcircles

    a, b, c = np.broadcast_arrays(*(np.asarray(p, dtype=np.float64) for p in (p1, p2, p3)))
    shape = a.shape[:-1]
    flat = [np.ascontiguousarray(p.reshape(-1, 2)[:, i]) for p in (a, b, c) for i in (0, 1)]
    x, y, radius, valid = circumcircles(*flat)
    return x.reshape(shape), y.reshape(shape), radius.reshape(shape), valid.reshape(shape)


def _circumcircle(
    x1: float, y1: float, x2: float, y2: float, x3: float, y3: float
) -> tuple[float, float, float, bool]:
    """Centre, radius and validity of the circle through three points, in plain floats.

    Degenerate (collinear or coincident, :data:`COLLINEAR_TOLERANCE`) triples give NaN, False.
    """
    bx, by = x2 - x1, y2 - y1
    cx, cy = x3 - x1, y3 - y1
    cross = bx * cy - by * cx
    b2 = bx * bx + by * by
    c2 = cx * cx + cy * cy
    scale = math.sqrt(b2 * c2)
    if not (scale > 0 and abs(cross) > COLLINEAR_TOLERANCE * scale):
        return math.nan, math.nan, math.nan, False
    ux = (cy * b2 - by * c2) / (2.0 * cross)
    uy = (bx * c2 - cx * b2) / (2.0 * cross)
    return x1 + ux, y1 + uy, math.hypot(ux, uy), True


def circle_iou(
    x1: npt.ArrayLike,
    y1: npt.ArrayLike,
    r1: npt.ArrayLike,
    x2: npt.ArrayLike,
    y2: npt.ArrayLike,
    r2: npt.ArrayLike,
) -> FloatArray:
    """Intersection over union (Jaccard index) of two discs, in closed form, vectorised.

    Returns NaN where a radius is not a positive finite number.

    Examples
    --------
    >>> float(circle_iou(0, 0, 1, 0, 0, 1))
    1.0
    >>> round(float(circle_iou(0, 0, 1, 0, 0, 0.5)), 6)
    0.25
    """
    if all(np.ndim(v) == 0 for v in (x1, y1, r1, x2, y2, r2)):
        # one pair (the MACiF propagation loop): the same formula with plain floats, ~50x faster
        return np.float64(_disc_iou(*(float(v) for v in (x1, y1, r1, x2, y2, r2))))
    x1, y1, r1, x2, y2, r2 = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x1, y1, r1, x2, y2, r2))
    )
    d = np.hypot(x1 - x2, y1 - y2)
    ok = (r1 > 0) & (r2 > 0) & np.isfinite(r1) & np.isfinite(r2) & np.isfinite(d)
    r1s = np.where(ok, r1, 1.0)
    r2s = np.where(ok, r2, 1.0)
    ds = np.where(ok, d, 0.0)
    contained = (ds <= np.abs(r1s - r2s)) | (ds <= CONCENTRIC_TOLERANCE * np.maximum(r1s, r2s))
    disjoint = ds >= r1s + r2s
    partial = ~contained & ~disjoint
    dp = np.where(partial, ds, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos1 = np.clip((dp**2 + r1s**2 - r2s**2) / (2 * dp * r1s), -1.0, 1.0)
        cos2 = np.clip((dp**2 + r2s**2 - r1s**2) / (2 * dp * r2s), -1.0, 1.0)
        kite = (-dp + r1s + r2s) * (dp + r1s - r2s) * (dp - r1s + r2s) * (dp + r1s + r2s)
        lens = (
            r1s**2 * np.arccos(cos1)
            + r2s**2 * np.arccos(cos2)
            - 0.5 * np.sqrt(np.maximum(kite, 0.0))
        )
    inter = np.where(contained, np.pi * np.minimum(r1s, r2s) ** 2, np.where(disjoint, 0.0, lens))
    union = np.pi * r1s**2 + np.pi * r2s**2 - inter
    return np.where(ok, np.minimum(inter / union, 1.0), np.nan)  # equal discs round to 1 + ulp


def _disc_iou(x1: float, y1: float, r1: float, x2: float, y2: float, r2: float) -> float:
    """:func:`circle_iou` of one pair of discs, in plain floats."""
    d = math.hypot(x1 - x2, y1 - y2)
    if not (r1 > 0 and r2 > 0 and math.isfinite(r1) and math.isfinite(r2) and math.isfinite(d)):
        return math.nan
    if d <= abs(r1 - r2) or d <= CONCENTRIC_TOLERANCE * max(r1, r2):
        inter = math.pi * min(r1, r2) ** 2
    elif d >= r1 + r2:
        inter = 0.0
    else:
        cos1 = min(1.0, max(-1.0, (d * d + r1 * r1 - r2 * r2) / (2 * d * r1)))
        cos2 = min(1.0, max(-1.0, (d * d + r2 * r2 - r1 * r1) / (2 * d * r2)))
        kite = (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)
        inter = (
            r1 * r1 * math.acos(cos1) + r2 * r2 * math.acos(cos2) - 0.5 * math.sqrt(max(kite, 0.0))
        )
    return min(inter / (math.pi * r1 * r1 + math.pi * r2 * r2 - inter), 1.0)
