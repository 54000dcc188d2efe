"""Array helpers the stages share."""

from __future__ import annotations

import numpy as np


def column_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of a 2-D array, one column at a time: the same values, several times
    faster on a tall array, which numpy reduces across its rows in short strided steps (the
    1.37 M x 3 coordinates of a 30 m TLS plot: 2 ms against 23 ms)."""
    return np.array([a[:, k].min() for k in range(a.shape[1])])


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a 2-D array, one column at a time (see :func:`column_min`)."""
    return np.array([a[:, k].max() for k in range(a.shape[1])])
