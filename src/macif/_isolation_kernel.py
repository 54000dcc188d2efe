"""Compiled (numba) vote of the stem isolation's circle Hough transform
(:func:`macif.isolation._slab_peaks`).

Every voting point of a slab votes for the accumulator cells along its horizontal normal at
every radius, on both sides; in numpy that built three temporary arrays of points x radii x 2
per side, which took most of the isolation's time. Here one loop adds the votes, with the same
float32 arithmetic, so the accumulator is the same, vote for vote.

Imported on first use, so ``import macif`` does not load numba; ``cache=True`` keeps the machine
code between runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._jit import JIT


@njit(**JIT)
def vote_centres(at, normal_xy, steps_cells, nx, ny):  # pragma: no cover - compiled
    """Votes per cell (flat, ``nx * ny``) of the points at ``at`` (float32, cell units) along
    their normals ``normal_xy`` at the distances ``steps_cells`` (cell units) on both sides;
    votes outside the ``nx`` x ``ny`` lattice are dropped."""
    acc = np.zeros(nx * ny)
    for i in range(at.shape[0]):
        for j in range(steps_cells.shape[0]):
            along_x = np.float32(normal_xy[i, 0] * steps_cells[j])
            along_y = np.float32(normal_xy[i, 1] * steps_cells[j])
            for sign in (np.float32(1.0), np.float32(-1.0)):
                ix = math.floor(at[i, 0] + sign * along_x)
                iy = math.floor(at[i, 1] + sign * along_y)
                if 0 <= ix < nx and 0 <= iy < ny:
                    acc[ix * ny + iy] += 1.0
    return acc
