"""A small column table: what macif returns for tree lists and section profiles.

Columns are 1-D numpy arrays of one length. It converts to pandas (``to_pandas``), to rows of
plain Python values (``rows``, for JSON) and to CSV (``to_csv``), without making pandas a
dependency of the core.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from ._atomic import atomic_write_text
from .errors import InvalidInputError


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python value JSON and CSV understand (NaN -> None)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _csv_fields(column: np.ndarray, float_format: str) -> list[Any]:
    """A column's CSV fields, one column at a time (:meth:`Table.to_csv`)."""
    if column.dtype.kind == "f" and column.dtype.itemsize <= 8:  # as Python floats
        finite = np.isfinite(column)
        fields = np.full(len(column), "", dtype=object)
        fields[finite] = list(map(float_format.format, column[finite].tolist()))
        return fields.tolist()
    if column.dtype.kind in "biuU":  # Python ints, bools and strings, written as they are
        return column.tolist()
    values = (_plain(v) for v in column)  # objects: numpy scalars inside, None, NaN
    return ["" if v is None else float_format.format(v) if isinstance(v, float) else v for v in values]


class Table(Mapping[str, np.ndarray]):
    """Immutable mapping of column name to a 1-D array, all of one length.

    Examples
    --------
    >>> t = Table({"tree_id": [1, 2], "dbh_m": [0.25, 0.31]})
    >>> len(t), t.columns
    (2, ('tree_id', 'dbh_m'))
    >>> t.rows()[1]
    {'tree_id': 2, 'dbh_m': 0.31}
    """

    __slots__ = ("_columns", "_n")

    def __init__(self, columns: Mapping[str, Any] | None = None) -> None:
        cols: dict[str, np.ndarray] = {}
        n: int | None = None
        for name, values in (columns or {}).items():
            arr = np.asarray(values)
            if arr.ndim != 1:
                raise InvalidInputError(f"column {name!r} must be 1-D, got shape {arr.shape}")
            if n is None:
                n = len(arr)
            elif len(arr) != n:
                raise InvalidInputError(f"column {name!r} has {len(arr)} values, expected {n}")
            arr = arr.copy()
            arr.setflags(write=False)
            cols[name] = arr
        self._columns = MappingProxyType(cols)
        self._n = n or 0

    @classmethod
    def from_rows(
        cls, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None
    ) -> Table:
        """Build from a list of dicts; missing values become NaN (numbers) or empty strings."""
        names: list[str] = list(columns) if columns is not None else []
        if columns is None:
            for row in rows:
                names.extend(k for k in row if k not in names)
        out: dict[str, Any] = {}
        for name in names:
            values = [row.get(name) for row in rows]
            if all(isinstance(v, str) or v is None for v in values) and any(
                isinstance(v, str) for v in values
            ):
                out[name] = np.array(["" if v is None else v for v in values], dtype=object)
            else:
                out[name] = np.array([np.nan if v is None else v for v in values])
        return cls(out)

    @classmethod
    def concat(cls, tables: Iterable[Table]) -> Table:
        """Stack tables with the same columns (the first table's order)."""
        tables = [t for t in tables if len(t.columns)]
        if not tables:
            return cls({})
        names = tables[0].columns
        return cls({n: np.concatenate([t[n] for t in tables]) for n in names})

    def __reduce__(self) -> tuple[type[Table], tuple[dict[str, np.ndarray]]]:
        # pickling (process pools, Dask): the read-only mapping proxy itself cannot be pickled
        return (Table, (dict(self._columns),))

    def __getitem__(self, name: str) -> np.ndarray:
        return self._columns[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def __len__(self) -> int:
        """Number of rows (use ``len(table.columns)`` for the number of columns)."""
        return self._n

    def __repr__(self) -> str:
        return f"Table({self._n} rows: {', '.join(self.columns)})"

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names, in order."""
        return tuple(self._columns)

    def rows(self) -> list[dict[str, Any]]:
        """One dict of plain Python values per row (NaN becomes None)."""
        return [
            {name: _plain(col[i]) for name, col in self._columns.items()} for i in range(self._n)
        ]

    def with_columns(self, **columns: Any) -> Table:
        """A new table with columns added or replaced."""
        merged: dict[str, Any] = dict(self._columns)
        merged.update(columns)
        return Table(merged)

    def select(self, index: Any) -> Table:
        """A new table with the rows selected by a boolean mask or an integer index."""
        return Table({n: c[index] for n, c in self._columns.items()})

    def to_pandas(self) -> Any:
        """A ``pandas.DataFrame`` (needs pandas)."""
        import pandas as pd

        return pd.DataFrame(dict(self._columns))

    def to_csv(self, path: str | Path | None = None, *, float_format: str = "{:.12g}") -> str | None:
        """Write CSV (UTF-8, one header row); with no path, return the text.

        A float is written with ``float_format``, a NaN, an infinity or a None as an empty field,
        anything else as its ``str`` (quoted by :mod:`csv` when it has a comma, a quote or a
        line break).
        """
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.columns)
        writer.writerows(zip(*(_csv_fields(c, float_format) for c in self._columns.values())))
        text = buf.getvalue()
        if path is None:
            return text

        atomic_write_text(path, text)
        return None
