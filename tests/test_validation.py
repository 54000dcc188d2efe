"""The generic input checks of macif._validation and the objects that validate where made."""

from __future__ import annotations

import math

import numpy as np
import pytest

from macif import InvalidInputError, MacifParams, PlotConfig
from macif._seeds import position_cell
from macif._validation import (
    check_finite,
    check_in_range,
    check_nonnegative,
    check_number,
    check_per_point,
    check_positive_int,
    check_seed,
)


def test_range_and_number_checks():
    assert check_in_range(1, "h", 0, 1) == 1.0
    with pytest.raises(InvalidInputError, match=r"h must be in \(0, 1\], got 0"):
        check_in_range(0, "h", 0, 1)
    with pytest.raises(InvalidInputError, match=r"v must be in \(0, 1\)"):
        check_in_range(1, "v", 0, 1, include_high=False)
    with pytest.raises(InvalidInputError, match="must be in"):
        check_in_range("x", "v", 0, 1)
    assert check_number(math.inf, "s", minimum=0, allow_inf=True) == math.inf
    for bad in (math.nan, math.inf, -1, True, "1"):
        with pytest.raises(InvalidInputError, match="s must be a number >= 0"):
            check_number(bad, "s", minimum=0)
    assert check_nonnegative(0, "b") == 0.0
    with pytest.raises(InvalidInputError, match="b must be a number >= 0"):
        check_nonnegative(-0.1, "b")
    with pytest.raises(InvalidInputError, match="z must be a finite number of metres"):
        check_finite(math.nan, "z", "metres")


def test_integer_and_seed_checks():
    assert check_positive_int(10.0, "n") == 10
    for bad in (0, 2.5, True):
        with pytest.raises(InvalidInputError, match="n must be a positive integer"):
            check_positive_int(bad, "n")
    assert check_seed(np.int64(3)) == 3 and check_seed(None, allow_none=True) is None
    with pytest.raises(InvalidInputError, match="integer >= 0 or None"):
        check_seed(-1, allow_none=True)
    with pytest.raises(InvalidInputError, match=r"seed must be an integer >= 0, got"):
        check_seed(None, allow_none=False)
    with pytest.raises(InvalidInputError, match="seed must be an integer >= 0"):
        check_seed(True)


def test_per_point_values():
    assert check_per_point([1, 2], 2, "hag", "height").dtype == np.float64
    with pytest.raises(InvalidInputError, match=r"one height per point, shape \(3,\)"):
        check_per_point([1, 2], 3, "hag", "height")
    with pytest.raises(InvalidInputError, match="1 NaN or infinite"):
        check_per_point([1, np.nan], 2, "hag")


def test_params_are_checked_where_made():
    MacifParams()
    MacifParams.paper()
    for bad in ({"h_frac": 0}, {"refine": "yes"}, {"max_fit_points": 2}, {"window": 2.5},
                {"rz_cutoff": math.nan}, {"min_arc_coverage": 2}, {"n_iter": 0}):  # fmt: skip
        with pytest.raises(InvalidInputError):
            MacifParams(**bad)
    with pytest.raises(InvalidInputError, match="seed must be an integer >= 0"):
        PlotConfig(seed=-1)


def test_position_cell_is_the_grid_of_both_seedings():
    from macif.pipeline import position_key

    assert position_cell([0.2, -0.7]) == (0, -2)
    assert position_key(0.2, 0.7) == 0 * 2**31 + 1
