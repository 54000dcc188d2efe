"""Plain-float formulas shared by the numpy code and the compiled (numba) kernels.

Each function here is ordinary Python on floats: the numpy modules call it for a single item
(where plain floats are much faster than size-1 arrays) and :mod:`macif._jit` compiles the very
same function for the kernels, so both paths compute one formula. This module imports nothing
heavy and nothing else of macif, so any module may import it.
"""

from __future__ import annotations

import math

#: Relative size below which three points count as collinear (|cross| / (|p2-p1| |p3-p1|)).
COLLINEAR_TOLERANCE = 1e-10
#: Centre distance, relative to the larger radius, below which two discs count as concentric
#: (the lens formula divides by the distance; the IoU changes by less than this there).
CONCENTRIC_TOLERANCE = 1e-12


#: Newton iteration cap of Chernov's reference implementations.
NEWTON_MAX_ITER = 99


def circumcircle_scalar(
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


def disc_iou_scalar(x1: float, y1: float, r1: float, x2: float, y2: float, r2: float) -> float:
    """:func:`macif.geometry.circle_iou` of one pair of discs, in plain floats."""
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


def newton_root_scalar(a0: float, a1: float, a2: float, a3: float, a4: float) -> float:
    """:func:`macif.fit.algebraic._newton_root` for a single polynomial, with the same stopping rules."""
    eta, p = 0.0, a0
    for _ in range(NEWTON_MAX_ITER):
        dp = a1 + eta * (2 * a2 + eta * (3 * a3 + 4 * a4 * eta))
        if dp == 0.0:
            break
        eta_new = eta - p / dp
        if not math.isfinite(eta_new) or eta_new == eta:
            break
        p_new = a0 + eta_new * (a1 + eta_new * (a2 + eta_new * (a3 + a4 * eta_new)))
        if not abs(p_new) < abs(p):
            break
        eta, p = eta_new, p_new
    return eta
