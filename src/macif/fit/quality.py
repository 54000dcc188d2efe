"""Quality values of a fitted section circle: 3DFin's sector occupancy and inner points, FSCT's CCI.

One implementation, used by the 3DFin-style fit (:mod:`macif.fit.threedfin`) and by the stem fit for
every section of every method.

References
----------
Laino, D., Cabo, C., Prendes, C., et al. (2024). 3DFin: a software for automated 3D forest
inventories from terrestrial point clouds. Forestry 97(4), 479-496.
https://doi.org/10.1093/forestry/cpae020
Krisanski, S., Taskhiri, M. S., Gonzalez Aracil, S., Herries, D., Muneri, A., Gurung, M. B.,
Montgomery, J., Turner, P. (2021). Forest Structural Complexity Tool: an open source, fully
automated tool for measuring forest point clouds. Remote Sensing 13(22), 4677.
https://doi.org/10.3390/rs13224677
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from .._typing import FloatArray
from .._validation import check_xy

#: 3DFin 0.6.0's occupancy check: ``number_sectors``, ``circle_width`` (m), ``diameter_proportion``.
OCCUPANCY_SECTORS = 16
RING_HALF_WIDTH_M = 0.02
INNER_FRACTION = 0.5
#: FSCT's circumferential completeness index: 80 sectors of 4.5 degrees ...
CCI_SECTORS = 80
#: Sparse sections use fewer, wider sectors: one per this many band points, at least 8.
CCI_POINTS_PER_SECTOR = 3
CCI_MIN_SECTORS = 8
#: ... counting points with 0.8 R <= d <= 1.2 R.
CCI_BAND = (0.8, 1.2)


def section_quality(
    xy: npt.ArrayLike,
    x_m: float,
    y_m: float,
    radius_m: float,
    *,
    n_sectors: int = OCCUPANCY_SECTORS,
    width_m: float = RING_HALF_WIDTH_M,
    times_r: float = INNER_FRACTION,
) -> dict[str, float]:
    """Coverage and inner-point values of the circle ``(x_m, y_m, radius_m)`` over points ``xy``.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        The section's planar points, metres.
    x_m, y_m, radius_m : float
        The fitted circle, metres.
    n_sectors : int, default=16
        Angular sectors of 3DFin's occupancy check (3DFin 0.6.0 ``number_sectors``).
    width_m : float, default=0.02
        Half-width of the ring ``R - w < d < R + w`` whose points occupy sectors, metres
        (3DFin ``circle_width``).
    times_r : float, default=0.5
        Points with ``d < times_r * R`` count as inner points (3DFin ``diameter_proportion``).

    Returns
    -------
    dict
        ``sector_occupancy_pct``: percentage of the ``n_sectors`` sectors with a ring point
        (3DFin's ``sector_perct``); ``inner_points``: number of inner points (3DFin's ``n_in``);
        ``arc_coverage``: fraction of angular sectors with a point at ``0.8 R <= d <= 1.2 R``
        (FSCT's CCI, 0-1): 80 sectors of 4.5 degrees when the band holds at least 240 points;
        sparser sections use one sector per 3 band points (at least 8), so a fully covered
        circle scores about 0.95 at any density and a half circle about 0.5 (with a fixed 80
        sectors a 15-point section could never pass 0.19). All NaN when the circle is not a
        positive finite one (a failed fit).

    Notes
    -----
    Angles are 3DFin's ``arctan2(dx, dy)`` (x and y swapped); sector indices are taken modulo the
    sector count, so an angle of exactly pi does not open a 17th sector.

    Examples
    --------
    >>> t = np.linspace(0, np.pi, 90)
    >>> q = section_quality(np.c_[0.2 * np.cos(t), 0.2 * np.sin(t)], 0.0, 0.0, 0.2)
    >>> q["sector_occupancy_pct"], q["inner_points"], round(q["arc_coverage"], 3)
    (56.25, 0.0, 0.533)
    """
    return checked_section_quality(
        check_xy(xy), x_m, y_m, radius_m, n_sectors=n_sectors, width_m=width_m, times_r=times_r
    )


def quality_settings() -> tuple[float, ...]:
    """The settings of :func:`section_quality`'s defaults in the order of the compiled
    :func:`macif.fit._quality_kernel.quality_values` after the circle (for a kernel that calls
    it)."""
    return (OCCUPANCY_SECTORS, RING_HALF_WIDTH_M, INNER_FRACTION, *CCI_BAND, CCI_POINTS_PER_SECTOR,
            CCI_MIN_SECTORS, CCI_SECTORS)  # fmt: skip


def checked_section_quality(
    pts: FloatArray,
    x_m: float,
    y_m: float,
    radius_m: float,
    *,
    n_sectors: int = OCCUPANCY_SECTORS,
    width_m: float = RING_HALF_WIDTH_M,
    times_r: float = INNER_FRACTION,
) -> dict[str, float]:
    """:func:`section_quality` of points macif already checked: a float64 array of shape
    ``(n_points, 2)``, finite, metres (e.g. a section's points inside a stem fit), not
    validated again; the other parameters and the result are :func:`section_quality`'s."""
    from ._quality_kernel import quality_values

    if not (math.isfinite(radius_m) and radius_m > 0 and math.isfinite(x_m) and math.isfinite(y_m)):
        nan = math.nan
        return {"sector_occupancy_pct": nan, "inner_points": nan, "arc_coverage": nan}
    occupancy, inner, coverage = quality_values(
        np.ascontiguousarray(pts[:, 0]),
        np.ascontiguousarray(pts[:, 1]),
        float(x_m),
        float(y_m),
        float(radius_m),
        int(n_sectors),
        float(width_m),
        float(times_r),
        CCI_BAND[0],
        CCI_BAND[1],
        CCI_POINTS_PER_SECTOR,
        CCI_MIN_SECTORS,
        CCI_SECTORS,
    )
    return {"sector_occupancy_pct": occupancy, "inner_points": inner, "arc_coverage": coverage}


__all__ = ["CCI_BAND", "CCI_SECTORS", "checked_section_quality", "section_quality"]
