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


def stable_order(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` of integer keys, sorted as int16 when they fit: numpy
    sorts 16-bit keys by radix (the tree ids of a plot's 1.1 M points, in scan order: 12 ms
    against 63 ms)."""
    keys = np.asarray(keys)
    if keys.size and keys.dtype.kind in "iu" and keys.min() >= -(2**15) and keys.max() < 2**15:
        keys = keys.astype(np.int16)
    return np.argsort(keys, kind="stable")
