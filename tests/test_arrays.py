"""Column-wise bounds (macif._arrays): numpy's axis-0 reductions, value for value."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from macif._arrays import column_max, column_min, stable_order


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64])
def test_column_bounds_are_numpys_axis_0_reductions(dtype):
    a = (np.random.default_rng(3).normal(0, 1e3, (1001, 3))).astype(dtype)
    for view in (a, a[:, :2], a[::3], a.T.copy().T):  # contiguous, strided, Fortran order
        assert_array_equal(column_min(view), view.min(axis=0))
        assert_array_equal(column_max(view), view.max(axis=0))
        assert column_min(view).dtype == view.dtype


def test_column_bounds_keep_nan_and_refuse_empty():
    a = np.array([[1.0, 2.0], [np.nan, 0.0]])
    assert_array_equal(column_min(a), a.min(axis=0))  # NaN propagates, as in numpy
    with pytest.raises(ValueError):
        column_min(np.empty((0, 3)))


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8])
@pytest.mark.parametrize("high", [30, 2**15 + 5])
def test_stable_order_is_numpys_stable_argsort(dtype, high):
    if np.iinfo(dtype).max < high:
        pytest.skip("keys beyond the dtype")
    keys = np.random.default_rng(1).integers(0 if dtype == np.uint8 else -1, high, 5000).astype(dtype)
    assert_array_equal(stable_order(keys), np.argsort(keys, kind="stable"))
    assert stable_order(keys[:0]).size == 0
