"""Delimited text (XYZ/TXT/CSV: space, tab, comma or semicolon) and NumPy ``.npy`` files."""

from __future__ import annotations

import math
import tokenize
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_path
from ..cloud import PointCloud
from ..errors import InvalidInputError, UnsupportedFormatError
from ._common import (
    MAX_LINE_BYTES,
    line_too_long,
    load_text_table,
    one_line,
    output_columns,
    split_columns,
    stack_xyz,
)

_INT_EXACT = 2.0**53
#: What ``numpy.lib.format`` raises on a garbled .npy header.
_NPY_HEADER_ERRORS = (ValueError, SyntaxError, tokenize.TokenError, TypeError, OverflowError,
                      RecursionError)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _xyz_and_rest(
    path: Path, names: list[str], columns: list[np.ndarray]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Pick x, y, z by name (case-insensitive); every other column is an attribute."""
    lower = {name.lower(): i for i, name in reversed(list(enumerate(names)))}
    if not all(c in lower for c in "xyz"):
        raise InvalidInputError(
            f"{path}: no x, y, z columns among {names}; name them x, y, z (or drop the header)"
        )
    picked = [lower[c] for c in "xyz"]
    xyz = stack_xyz([columns[i] for i in picked], path)
    attributes: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        if i not in picked:
            attributes.update(split_columns(name, np.asarray(columns[i])))
    return xyz, attributes


def _first_line(path: Path) -> tuple[str, int]:
    """The first line that is data or a header, and its number (``("", 0)`` if none).

    A ``#`` line is a comment unless it names x, y and z (then it is the header).
    """
    with path.open("rb") as f:
        for number, raw in enumerate(iter(lambda: f.readline(MAX_LINE_BYTES + 1), b""), 1):
            if len(raw) > MAX_LINE_BYTES:
                raise line_too_long(path)
            text = raw.decode("utf-8", errors="replace").strip()
            words = {t.lower() for t in text.lstrip("/#").replace(",", " ").replace(";", " ").split()}
            if text and (not text.startswith("#") or {"x", "y", "z"} <= words):
                return text, number
    return "", 0


def _too_few(path: Path, n_columns: int) -> InvalidInputError:
    return InvalidInputError(
        f"{path}: {n_columns} column(s); a point cloud needs at least 3 (x y z)"
    )


def read_text(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates ``(n, 3)`` and the other columns of a delimited text file.

    The first line is a header when it holds a non-number (a leading ``//`` or ``#`` is
    dropped, as CloudCompare writes); then x, y, z are found by name. Without a header the
    first three columns are x, y, z and the others are ``column_3``, ``column_4``, ...
    Integral columns become int64; lines starting with ``#`` are skipped.
    """
    first, n_skip = _first_line(path)
    delimiter = next((d for d in (",", ";", "\t") if d in first), None)
    tokens = [t.strip() for t in first.lstrip("/#").split(delimiter)] if first else []
    names = None if all(_is_number(t) for t in tokens) else tokens
    with path.open("rb") as f:
        table = load_text_table(
            f, path, lambda problem: InvalidInputError(
                f"{path}: unreadable text point data ({problem}); use one header line and "
                "numbers"),
            delimiter=delimiter, skip=n_skip if names else 0)
    if table.size == 0:
        return np.empty((0, 3)), {}
    if names is not None and len(names) != table.shape[1]:
        raise InvalidInputError(
            f"{path}: header names {len(names)} columns, rows have {table.shape[1]}; fix the header"
        )
    if table.shape[1] < 3:
        raise _too_few(path, table.shape[1])
    if names is None:
        names = ["x", "y", "z", *(f"column_{i}" for i in range(3, table.shape[1]))]
    columns = []
    for col in table.T:
        integral = np.isfinite(col).all() and (np.abs(col) < _INT_EXACT).all()
        columns.append(col.astype(np.int64) if integral and (col == np.round(col)).all() else col)
    return _xyz_and_rest(path, names, columns)


def write_text(cloud: PointCloud, path: Path, attributes: Mapping[str, Any] | None) -> None:
    """Text with one header line: comma separated for .csv, space separated otherwise."""
    xyz_file, columns = output_columns(cloud, attributes, path)
    delimiter = "," if path.suffix.lower() == ".csv" else " "
    names = ["x", "y", "z", *columns]
    fmt = ["%.6f"] * 3 + [
        "%d" if v.dtype.kind in "iu" else ("%.9g" if v.dtype.itemsize <= 4 else "%.17g")
        for v in columns.values()
    ]
    table = np.empty((len(cloud), len(names)), dtype=object)
    table[:, :3] = xyz_file
    for i, values in enumerate(columns.values(), start=3):
        table[:, i] = values
    with atomic_path(path) as tmp:
        np.savetxt(tmp, table, fmt=fmt, delimiter=delimiter, header=delimiter.join(names),
                   comments="", encoding="utf-8")


def _npy_array(path: Path) -> np.ndarray:
    """The array of a .npy file, its header checked against the file's size before reading."""
    file_size = path.stat().st_size
    with path.open("rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0), (3, 0)):
                raise ValueError(f"unknown format version {version}")
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            with warnings.catch_warnings():  # numpy's notice on a Python 2 header
                warnings.simplefilter("ignore", UserWarning)
                shape, fortran_order, dtype = read_header(f)
        except _NPY_HEADER_ERRORS as exc:
            raise InvalidInputError(
                f"{path}: corrupt or unreadable .npy header ({one_line(exc)}); re-save it"
            ) from None
        if dtype.subdtype is not None:  # a sub-array dtype adds axes to the array
            dtype, sub_shape = dtype.subdtype
            shape = (*shape, *sub_shape)
        count = math.prod(shape)
        if (dtype.hasobject or not dtype.itemsize or min(shape, default=0) < 0
                or count * dtype.itemsize > file_size - f.tell()):
            raise InvalidInputError(
                f"{path}: .npy header declares shape {shape} of {dtype} "
                f"({count * dtype.itemsize} bytes, {file_size - f.tell()} present; objects and "
                "empty records are refused); re-save it with numbers"
            )
        data = np.fromfile(f, dtype=dtype, count=count)
    return data.reshape(shape, order="F" if fortran_order else "C")


def _check_npy_fields(path: Path, dtype: np.dtype) -> None:
    """Structured fields must be numbers; x, y and z single numbers."""
    for name in dtype.names:
        field = dtype[name]
        scalar = field.kind in "biuf" and not field.names and not field.shape
        if not (scalar or (field.subdtype is not None and field.base.kind in "biuf"
                           and not field.base.names)) or (
            name.lower() in ("x", "y", "z") and not scalar
        ):
            raise UnsupportedFormatError(
                f"{path}: field {name!r} of dtype {field} is not a number (x, y, z: one number "
                "per point, others numbers or arrays of numbers); re-save it without it"
            )


def read_npy(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates and attributes of an ``(n, >=3)`` array or a 1-D structured array."""
    array = _npy_array(path)
    if array.dtype.names:
        if array.ndim != 1:
            raise InvalidInputError(
                f"{path}: structured array of shape {array.shape}; expected one record per point"
            )
        _check_npy_fields(path, array.dtype)
        names = list(array.dtype.names)
        return _xyz_and_rest(path, names, [array[n] for n in names])
    if array.ndim != 2 or array.shape[1] < 3:
        if array.ndim == 2:
            raise _too_few(path, array.shape[1])
        raise InvalidInputError(
            f"{path}: array of shape {array.shape}; expected (n_points, >=3) or x, y, z fields"
        )
    if array.dtype.kind not in "iuf":
        raise InvalidInputError(f"{path}: array of dtype {array.dtype}; expected numbers")
    names = ["x", "y", "z", *(f"column_{i}" for i in range(3, array.shape[1]))]
    return _xyz_and_rest(path, names, list(array.T))


def write_npy(cloud: PointCloud, path: Path, attributes: Mapping[str, Any] | None) -> None:
    """A structured array with float64 fields x, y, z (file frame) and the attributes."""
    xyz_file, columns = output_columns(cloud, attributes, path)
    data = np.empty(len(cloud), dtype=[*((c, "<f8") for c in "xyz"),
                                       *((n, v.dtype) for n, v in columns.items())])
    for i, c in enumerate("xyz"):
        data[c] = xyz_file[:, i]
    for name, values in columns.items():
        data[name] = values
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.save(f, data, allow_pickle=False)
