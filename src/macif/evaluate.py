"""Evaluation against reference values: matching detected trees to reference trees, error tables."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from ._typing import IntArray


def match_trees(
    detected_xy: npt.ArrayLike, reference_xy: npt.ArrayLike, *, max_distance_m: float = 0.5
) -> tuple[IntArray, IntArray]:
    """One-to-one matching of detected to reference positions (Hungarian, within a radius), metres.

    Returns index arrays ``(i_detected, i_reference)`` of the matched pairs, sorted by reference.
    Detected positions that are NaN never match.

    Examples
    --------
    >>> match_trees([[0, 0], [5, 5]], [[5.1, 5], [0.2, 0], [9, 9]])
    (array([1, 0]), array([0, 1]))
    """
    det = np.asarray(detected_xy, dtype=np.float64).reshape(-1, 2)
    ref = np.asarray(reference_xy, dtype=np.float64).reshape(-1, 2)
    if not len(det) or not len(ref):
        return np.empty(0, np.int64), np.empty(0, np.int64)
    dist = cdist(np.nan_to_num(det, nan=1e12), ref)
    far = 1e9
    cost = np.where(dist <= max_distance_m, dist, far)
    rows, cols = linear_sum_assignment(cost)
    keep = cost[rows, cols] < far
    rows, cols = rows[keep], cols[keep]
    order = np.argsort(cols)
    return rows[order].astype(np.int64), cols[order].astype(np.int64)
