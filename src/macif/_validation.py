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


def check_in_range(
    value: Any,
    name: str,
    low: float,
    high: float,
    *,
    include_low: bool = False,
    include_high: bool = True,
) -> float:
    """A number in the interval from ``low`` to ``high``, by default ``(low, high]``.

    The message names the interval in the usual notation, e.g. ``h_frac must be in (0, 1]``.
    """
    interval = (
        f"{'[' if include_low else '('}{low:g}, {high:g}{']' if include_high else ')'}"
    )
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be in {interval}, got {value!r}") from None
    above = number >= low if include_low else number > low
    below = number <= high if include_high else number < high
    if not (above and below):
        raise InvalidInputError(f"{name} must be in {interval}, got {value!r}")
    return number


def check_positive_int(value: Any, name: str) -> int:
    """An integer of at least 1 (an integral float such as ``10.0`` is accepted; a bool is not)."""
    integral = isinstance(value, int | np.integer) or (
        isinstance(value, float | np.floating) and float(value).is_integer()
    )
    if isinstance(value, bool) or not integral or int(value) < 1:
        raise InvalidInputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_nonnegative(value: Any, name: str) -> float:
    """A finite number of at least 0."""
    number = float(value)
    if not (np.isfinite(number) and number >= 0):
        raise InvalidInputError(f"{name} must be a number >= 0, got {number!r}")
    return number


def check_finite(value: Any, name: str, unit: str = "") -> float:
    """A finite number (``unit`` names it in the message, e.g. ``"metres"``)."""
    number = float(value)
    if not np.isfinite(number):
        what = f"a finite number of {unit}" if unit else "a finite number"
        raise InvalidInputError(f"{name} must be {what}, got {number!r}")
    return number


def check_seed(seed: Any, *, allow_none: bool = False) -> int | None:
    """A random seed: a non-negative integer (not a bool), or None where ``allow_none``."""
    if seed is None and allow_none:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        extra = " or None" if allow_none else ""
        raise InvalidInputError(f"seed must be a non-negative integer{extra}, got {seed!r}")
    return int(seed)


def check_per_point(values: Any, n_points: int, name: str, what: str = "value") -> FloatArray:
    """One finite number per point: a new float64 array of shape ``(n_points,)``."""
    array = np.array(values, dtype=np.float64, copy=True).reshape(-1)
    if array.shape != (n_points,):
        raise InvalidInputError(
            f"{name} must have one {what} per point, shape ({n_points},), got {np.shape(values)}"
        )
    if not np.isfinite(array).all():
        raise InvalidInputError(
            f"{name} holds {int((~np.isfinite(array)).sum())} NaN or infinite value(s)"
        )
    return array


def check_number(
    value: Any,
    name: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    above_minimum: bool = False,
    allow_inf: bool = False,
) -> float:
    """A real number (not a bool, not NaN; infinite only where ``allow_inf``) within bounds:
    ``>= minimum`` (``> minimum`` where ``above_minimum``) and ``<= maximum``."""
    conditions = []
    if minimum is not None:
        conditions.append(f"{'>' if above_minimum else '>='} {minimum:g}")
    if maximum is not None:
        conditions.append(f"<= {maximum:g}")
    wanted = f"{name} must be a number{' ' + ' and '.join(conditions) if conditions else ''}"
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidInputError(f"{wanted}, got {value!r}")
    number = float(value)
    ok = not np.isnan(number) and (allow_inf or bool(np.isfinite(number)))
    if ok and minimum is not None:
        ok = number > minimum if above_minimum else number >= minimum
    if ok and maximum is not None:
        ok = number <= maximum
    if not ok:
        raise InvalidInputError(f"{wanted}, got {value!r}")
    return number
