"""Delimited text (XYZ/TXT/CSV: space, tab, comma or semicolon) and NumPy ``.npy`` files."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_path
from ..cloud import PointCloud
from ..errors import InvalidInputError
from ._common import output_columns, split_columns

_INT_EXACT = 2.0**53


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
    xyz = np.column_stack([np.asarray(columns[i], dtype=np.float64) for i in picked])
    attributes: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        if i not in picked:
            attributes.update(split_columns(name, np.asarray(columns[i])))
    return xyz, attributes


def _first_line(path: Path) -> tuple[str, int]:
    """The first line that is data or a header, and its number (``("", 0)`` if none).

    A ``#`` line is a comment unless it names x, y and z (then it is the header).
    """
    with path.open(encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, start=1):
            text = line.strip()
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
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(path, delimiter=delimiter, comments="#", ndmin=2,
                               skiprows=n_skip if names else 0, encoding="utf-8")
    except ValueError as exc:
        raise InvalidInputError(
            f"{path}: unreadable text point data ({exc}); use one header line and numbers"
        ) from None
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


def read_npy(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates and attributes of an ``(n, >=3)`` array or a structured array."""
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InvalidInputError(f"{path}: corrupt or unreadable .npy ({exc}); re-save it") from None
    if array.dtype.names:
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
