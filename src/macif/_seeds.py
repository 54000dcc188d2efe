"""Seeding by position: the random numbers of a tree follow where it stands, not its id.

Tree ids depend on what else a cloud holds (a whole plot and one tile of it number their trees
differently); a tree's position does not. The plot pipeline (:func:`macif.pipeline.position_key`)
and the stem detection (the circle fit of each candidate) both seed from the grid cell of a
position, :func:`position_cell`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: Cell size of the position grid that seeds trees and stem candidates, metres.
POSITION_CELL_M = 0.5


def position_cell(xy_m: npt.ArrayLike) -> tuple[int, ...]:
    """Indices of the :data:`POSITION_CELL_M` grid cell holding each coordinate of ``xy_m``.

    >>> position_cell([0.2, -0.7])
    (0, -2)
    """
    cells = np.floor(np.asarray(xy_m, dtype=np.float64) / POSITION_CELL_M).astype(np.int64)
    return tuple(int(c) for c in cells)
