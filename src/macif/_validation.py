"""One place for input checks (shapes, finiteness, parameter ranges).

Each check returns a *new* float64 array, so no function of macif ever mutates a caller's array.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

from ._typing import FloatArray, RNGLike
from .errors import InvalidInputError

#: Largest coordinate magnitude the fits accept, metres: a million times the Earth's radius. The
#: fits raise coordinates to the 4th power and multiply such moments together; below this bound
#: that stays far inside float64 (1e12**16 = 1e192 < 1.8e308), above it a fit can overflow.
MAX_COORDINATE_M = 1e12


def check_points(points: Any, *, n_columns: int, name: str = "points") -> FloatArray:
    """Return ``points`` as a new C-contiguous float64 array of shape ``(n, n_columns)``, or
    as is when it is :func:`immutable` already (a :class:`~macif.PointCloud`'s coordinates).

    Raises :class:`~macif.errors.InvalidInputError` on a wrong shape or non-finite values.
    """
    array = _converted(points, n_columns, name)
    if not np.isfinite(array).all():
        _refuse_non_finite(array, name)
    return array


def immutable(array: Any, dtype: Any = np.float64) -> bool:
    """Whether ``array`` is a read-only, C-contiguous ``dtype`` ndarray that owns its data: no
    other array can write to it, so it is used as is where a copy would otherwise be taken
    (copying a plot's coordinates costs tenths of a second). Only its owner could make it
    writable again, which is the caller's own doing."""
    if not isinstance(array, np.ndarray):
        return False
    flags = array.flags  # a new object at each access
    return not flags.writeable and flags.owndata and flags.c_contiguous and array.dtype == dtype


def _converted(points: Any, n_columns: int, name: str) -> FloatArray:
    """``points`` as a new C-contiguous float64 array of shape ``(n, n_columns)``, or itself
    when :func:`immutable` (not yet checked for finiteness)."""
    try:
        array = (
            points if immutable(points) else np.array(points, dtype=np.float64, copy=True, order="C")
        )
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be a numeric array of shape (n_points, {n_columns}); "
            f"could not convert it ({exc})"
        ) from None
    if array.ndim != 2 or array.shape[1] != n_columns:
        raise InvalidInputError(
            f"{name} must have shape (n_points, {n_columns}), got {array.shape}"
        )
    return array


def _refuse_non_finite(array: FloatArray, name: str) -> None:
    n_bad = int((~np.isfinite(array)).any(axis=1).sum())
    raise InvalidInputError(
        f"{name} holds {n_bad} point(s) with NaN or infinite coordinates; "
        "remove them before fitting"
    )


def check_bounded(points: FloatArray, *, name: str = "points",
                  limit_m: float = MAX_COORDINATE_M) -> FloatArray:
    """Refuse finite coordinates whose magnitude exceeds ``limit_m`` (the arithmetic of a fit
    overflows there); ``points`` is returned as is.

    Parameters
    ----------
    points : ndarray
        Finite coordinates, metres (e.g. from :func:`check_points`).
    name : str, default="points"
        What the message calls them.
    limit_m : float, default=MAX_COORDINATE_M
        Largest accepted absolute coordinate, metres. Since every coordinate is within it, the
        extent (max - min) is within ``2 * limit_m``.

    Returns
    -------
    ndarray
        ``points`` itself.

    Raises
    ------
    InvalidInputError
        A coordinate's magnitude exceeds ``limit_m``.

    Examples
    --------
    >>> check_bounded(np.array([[1e200, 0.0]]), name="xy")
    Traceback (most recent call last):
    ...
    macif.errors.InvalidInputError: xy holds coordinates up to 1e+200 m, beyond the 1e+12 m \
the fits handle without overflow; subtract a local origin (e.g. the minimum) first
    """
    peak = float(np.abs(points).max()) if points.size else 0.0
    if peak > limit_m:
        raise InvalidInputError(
            f"{name} holds coordinates up to {peak:.3g} m, beyond the {limit_m:.3g} m the fits "
            "handle without overflow; subtract a local origin (e.g. the minimum) first"
        )
    return points


def check_xy(xy: Any, *, name: str = "xy") -> FloatArray:
    """Planar points, shape ``(n, 2)``, metres, finite and within :data:`MAX_COORDINATE_M`: a
    float64 copy (``xy`` itself when :func:`immutable`).

    One pass over the points when they are fine: their largest magnitude is NaN or infinite
    exactly when some coordinate is, and the finiteness check (and its message) comes first.
    """
    array = _converted(xy, 2, name)
    if not (float(np.abs(array).max()) if array.size else 0.0) <= MAX_COORDINATE_M:
        if not np.isfinite(array).all():
            _refuse_non_finite(array, name)
        check_bounded(array, name=name)
    return array


def check_xyz(xyz: Any, *, name: str = "xyz") -> FloatArray:
    """3-D points, shape ``(n, 3)``, metres: a float64 copy (``xyz`` itself when
    :func:`immutable`)."""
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


def check_rng(seed: RNGLike, *, name: str = "seed") -> np.random.Generator:
    """A :class:`numpy.random.Generator` from a generator, a non-negative integer seed or None.

    Parameters
    ----------
    seed : {numpy.random.Generator, int, None}
        A generator is returned as is; an int (>= 0) seeds a new one; None draws fresh entropy.
    name : str, default="seed"
        What the message calls it.

    Returns
    -------
    numpy.random.Generator

    Raises
    ------
    InvalidInputError
        A negative integer, a bool or any other type.

    Examples
    --------
    >>> check_rng(-1)
    Traceback (most recent call last):
    ...
    macif.errors.InvalidInputError: seed must be an integer >= 0, a numpy Generator or None, got -1
    """
    if seed is None or isinstance(seed, np.random.Generator):
        return np.random.default_rng(seed)
    if _is_seed(seed):
        return np.random.default_rng(int(seed))
    raise InvalidInputError(
        f"{name} must be an integer >= 0, a numpy Generator or None, got {seed!r}"
    )


def check_seed(seed: Any, *, name: str = "seed", allow_none: bool = True) -> int | None:
    """A seed for :class:`numpy.random.SeedSequence`: a non-negative integer, or None.

    Parameters
    ----------
    seed : int or None
        numpy integers are accepted; bools, negative numbers and other types are not.
    name : str, default="seed"
        What the message calls it.
    allow_none : bool, default=True
        Whether None (fresh entropy) is accepted.

    Returns
    -------
    int or None

    Raises
    ------
    InvalidInputError
        Anything else (numpy would raise its own ValueError or TypeError deep inside).

    Examples
    --------
    >>> check_seed(np.int64(7))
    7
    """
    if (seed is None and allow_none) or _is_seed(seed):
        return None if seed is None else int(seed)
    extra = " or None" if allow_none else ""
    raise InvalidInputError(f"{name} must be an integer >= 0{extra}, got {seed!r}")


def _is_seed(value: Any) -> bool:
    return (isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
            and value >= 0)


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
