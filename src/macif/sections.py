"""The section grid: thin horizontal slices of a stem, one centred exactly on breast height.

The MACiF paper (section 3.3) cuts stems into 7 cm thick sections every 3.5 cm (50 % overlap) and
measures DBH on the 7 cm section centred at 1.30 m. Section ``k`` is centred at
``breast_height + k * step`` and holds the points with ``center - thickness/2 <= z <
center + thickness/2`` (half-open, so a point on a shared boundary is counted once per section).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray, IntArray
from ._validation import check_positive

#: Paper defaults (MACiF section 3.3), metres.
SECTION_THICKNESS_M = 0.07
SECTION_STEP_M = 0.035
BREAST_HEIGHT_M = 1.3


@dataclass(frozen=True)
class SectionGrid:
    """Centres of the sections that cover ``[z_min, z_max]`` on the breast-height-anchored grid.

    Attributes
    ----------
    centers_m : ndarray of shape (n_sections,)
        Section centre heights, metres, ascending.
    thickness_m, step_m, breast_height_m : float
        The grid's parameters, metres.
    """

    centers_m: FloatArray
    thickness_m: float
    step_m: float
    breast_height_m: float

    @property
    def breast_height_index(self) -> int | None:
        """Index of the section centred on breast height, or None if the grid does not reach it."""
        k = np.flatnonzero(np.isclose(self.centers_m, self.breast_height_m, atol=1e-9))
        return int(k[0]) if k.size else None

    def members(self, z: npt.ArrayLike) -> list[IntArray]:
        """Indices of the points of ``z`` that fall in each section (half-open intervals)."""
        z = np.asarray(z, dtype=np.float64)
        order = np.argsort(z, kind="stable")
        zs = z[order]
        half = self.thickness_m / 2
        # Edges rounded to 1 nm, so 1.3 - 0.035 is 1.265 and not 1.2650000000000001.
        lo = np.searchsorted(zs, np.round(self.centers_m - half, 9), side="left")
        hi = np.searchsorted(zs, np.round(self.centers_m + half, 9), side="left")
        return [order[a:b] for a, b in zip(lo, hi)]


def section_grid(
    z_min_m: float,
    z_max_m: float,
    *,
    thickness_m: float = SECTION_THICKNESS_M,
    step_m: float = SECTION_STEP_M,
    breast_height_m: float = BREAST_HEIGHT_M,
) -> SectionGrid:
    """Grid of section centres ``breast_height + k * step`` whose sections lie within the range.

    A section is kept when its centre lies in ``[z_min_m, z_max_m]``.

    Examples
    --------
    >>> g = section_grid(1.2, 1.4)
    >>> [round(float(c), 3) for c in g.centers_m]
    [1.23, 1.265, 1.3, 1.335, 1.37]
    >>> g.breast_height_index
    2
    """
    thickness_m = check_positive(thickness_m, "thickness_m")
    step_m = check_positive(step_m, "step_m")
    if not z_max_m >= z_min_m:
        return SectionGrid(np.empty(0), thickness_m, step_m, float(breast_height_m))
    k_lo = int(np.ceil((z_min_m - breast_height_m) / step_m - 1e-9))
    k_hi = int(np.floor((z_max_m - breast_height_m) / step_m + 1e-9))
    k = np.arange(k_lo, k_hi + 1)
    centers = breast_height_m + k * step_m
    return SectionGrid(centers.astype(np.float64), thickness_m, step_m, float(breast_height_m))
