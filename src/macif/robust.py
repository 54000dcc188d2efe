"""Robust statistics: median absolute deviation and the robust z-score.

References
----------
Nurunnabi, A., West, G., Belton, D. (2015). Outlier detection and robust normal-curvature
estimation in mobile laser scanning 3D point cloud data. Pattern Recognition 48(4), 1404-1419.
https://doi.org/10.1016/j.patcog.2014.10.014
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray

#: 1 / Phi^-1(0.75): makes the MAD a consistent estimator of a Gaussian sigma.
MAD_NORMAL_SCALE = 1.4826


def mad(values: npt.ArrayLike, *, scale: Literal["normal"] | float = "normal") -> float:
    """Median absolute deviation of ``values``.

    ``scale="normal"`` multiplies by 1.4826 (consistent with a Gaussian sigma); pass ``scale=1``
    for the raw MAD. No values: NaN.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return math.nan
    factor = MAD_NORMAL_SCALE if scale == "normal" else float(scale)
    return float(factor * np.median(np.abs(v - np.median(v))))


def robust_z(values: npt.ArrayLike) -> FloatArray:
    """Robust z-score ``|v - median(v)| / MAD(v)`` with the 1.4826 normal scale.

    When the MAD is zero (half or more of the values identical) the score is 0 for values equal
    to the median and +inf for every other value, so those are flagged by any cutoff. No values:
    an empty array.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.empty(v.shape)
    deviation = np.abs(v - np.median(v))
    spread = MAD_NORMAL_SCALE * np.median(deviation)
    if spread > 0:
        return deviation / spread
    return np.where(deviation > 0, np.inf, 0.0)


def robust_line(
    z: FloatArray, v: FloatArray, *, cutoff: float = 2.5, n_rounds: int = 3
) -> tuple[float, float, np.ndarray]:
    """Line ``v = c0 + c1 z`` refitted without robust-z outliers of its residuals.

    Up to ``n_rounds`` refits, each on the values whose residual's robust z-score is at most
    ``cutoff``; returns ``c0, c1`` and the mask of the values kept.
    """
    keep = np.ones(len(z), dtype=bool)
    c1, c0 = np.polyfit(z, v, 1)
    for _ in range(n_rounds):
        new = robust_z(v - (c0 + c1 * z)) <= cutoff
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        c1, c0 = np.polyfit(z[keep], v[keep], 1)
    return float(c0), float(c1), keep
