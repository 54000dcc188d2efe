"""Plane geometry of circles: circumcircles of point triples and the circle IoU.

All functions are vectorised over leading array dimensions; lengths are metres.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ._scalar import (
    CONCENTRIC_TOLERANCE,
    disc_iou_scalar,
)
from ._typing import FloatArray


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
    Each triple is :func:`macif._scalar.circumcircle_scalar`, compiled (:mod:`macif._geometry_kernel`).
    """
    from ._geometry_kernel import circumcircles

    a, b, c = np.broadcast_arrays(*(np.asarray(p, dtype=np.float64) for p in (p1, p2, p3)))
    shape = a.shape[:-1]
    flat = [np.ascontiguousarray(p.reshape(-1, 2)[:, i]) for p in (a, b, c) for i in (0, 1)]
    x, y, radius, valid = circumcircles(*flat)
    return x.reshape(shape), y.reshape(shape), radius.reshape(shape), valid.reshape(shape)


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
        return np.float64(disc_iou_scalar(*(float(v) for v in (x1, y1, r1, x2, y2, r2))))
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
