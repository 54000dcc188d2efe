"""Type aliases shared by the package."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
RNGLike = np.random.Generator | int | None

__all__ = ["FloatArray", "IntArray", "RNGLike"]
