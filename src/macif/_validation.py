"""One place for input checks (shapes, finiteness, parameter ranges).

Each check returns a *new* float64 array, so no function of macif ever mutates a caller's array.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._typing import FloatArray
from .errors import InvalidInputError


def check_points(points: Any, *, n_columns: int, name: str = "points") -> FloatArray:
    """Return ``points`` as a new C-contiguous float64 array of shape ``(n, n_columns)``.

    Raises :class:`~macif.errors.InvalidInputError` on a wrong shape or non-finite values.
    """
    try:
        array = np.array(points, dtype=np.float64, copy=True, order="C")
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be a numeric array of shape (n_points, {n_columns}); "
            f"could not convert it ({exc})"
        ) from None
    if array.ndim != 2 or array.shape[1] != n_columns:
        raise InvalidInputError(
            f"{name} must have shape (n_points, {n_columns}), got {array.shape}"
        )
    if not np.isfinite(array).all():
        n_bad = int((~np.isfinite(array)).any(axis=1).sum())
        raise InvalidInputError(
            f"{name} holds {n_bad} point(s) with NaN or infinite coordinates; "
            "remove them before fitting"
        )
    return array


def check_xy(xy: Any, *, name: str = "xy") -> FloatArray:
    """Planar points, shape ``(n, 2)``, metres: a float64 copy."""
    return check_points(xy, n_columns=2, name=name)


def check_xyz(xyz: Any, *, name: str = "xyz") -> FloatArray:
    """3-D points, shape ``(n, 3)``, metres: a float64 copy."""
    return check_points(xyz, n_columns=3, name=name)


def check_positive(value: float, name: str) -> float:
    """A strictly positive finite number."""
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}")
    return value


def check_choice(value: str, choices: tuple[str, ...] | list[str], name: str) -> str:
    """One of ``choices`` (case-sensitive)."""
    if value not in choices:
        raise InvalidInputError(
            f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}"
        )
    return value
