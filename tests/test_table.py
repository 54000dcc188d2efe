"""Table: the column container of tree lists and profiles; atomic writes."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from macif._atomic import atomic_path, atomic_write_text
from macif.errors import InvalidInputError
from macif.table import Table


def test_columns_are_copies_and_read_only():
    source = np.array([1.0, 2.0])
    table = Table({"a": source})
    source[0] = 99.0
    assert table["a"][0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        table["a"][0] = 5.0


def test_mismatched_lengths_rejected():
    with pytest.raises(InvalidInputError, match="has 3 values, expected 2"):
        Table({"a": [1, 2], "b": [1, 2, 3]})


def test_rows_turn_nan_into_none_and_numpy_into_python():
    rows = Table({"x": [1.5, math.nan], "n": np.array([3, 4], dtype=np.int32)}).rows()
    assert rows == [{"x": 1.5, "n": 3}, {"x": None, "n": 4}]
    assert type(rows[0]["n"]) is int


def test_from_rows_fills_missing_values():
    table = Table.from_rows([{"a": 1.0, "s": "x"}, {"a": 2.0}])
    assert table.columns == ("a", "s")
    assert list(table["s"]) == ["x", ""]


def test_concat_select_and_with_columns():
    t = Table.concat([Table({"a": [1, 2]}), Table({"a": [3]})])
    assert list(t["a"]) == [1, 2, 3]
    assert list(t.select(t["a"] > 1)["a"]) == [2, 3]
    assert t.with_columns(b=[0, 0, 0]).columns == ("a", "b")


def test_csv_round_trip(tmp_path):
    table = Table({"tree_id": [1, 2], "dbh_m": [0.25, math.nan], "status": np.array(["ok", "failed"], dtype=object)})
    path = tmp_path / "t.csv"
    table.to_csv(path)
    assert path.read_text(encoding="utf-8").splitlines() == [
        "tree_id,dbh_m,status",
        "1,0.25,ok",
        "2,,failed",
    ]


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("interrupted")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    atomic_write_text(target, "done")
    assert target.read_text() == "done"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def _csv_row_by_row(table, float_format="{:.12g}"):
    """The CSV of Table.to_csv as it was first written, a row of plain values at a time."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(table.columns)
    for row in table.rows():
        writer.writerow(
            ["" if v is None else float_format.format(v) if isinstance(v, float) else v for v in row.values()]
        )
    return buf.getvalue()


_TRICKY_FLOATS = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e300, -1e-300, 5e-324, 1.7976931348623157e308,
                  0.1, 1 / 3, 123456789012.5, 1e-5, 2.5e16, -7.0, 0.30000000000000004]  # fmt: skip
#: As many, within float16's range.
_HALF_FLOATS = [0.0, -0.0, math.nan, math.inf, -math.inf, 65504.0, -6e-8, 0.1, 1 / 3, 1e-5, 2.5, -7.0,
                1234.5, 0.3, 3e-3, 100.0]  # fmt: skip


_INTEGERS = {"i": np.arange(-3, 13), "u": np.arange(16, dtype=np.uint8), "b": np.arange(16) % 3 == 0,
             "big": np.full(16, 2**62, dtype=np.int64)}  # fmt: skip
_OBJECTS = np.array(["ok", None, math.nan, 1.5, np.float64(-0.0), np.int32(4), True, np.float32(0.1),
                     'q"', "a,b", math.inf, 7, "", np.bool_(False), b"raw", None], dtype=object)  # fmt: skip


@pytest.mark.parametrize(
    "columns",
    [
        {"x": _TRICKY_FLOATS},
        {"x32": np.array(_HALF_FLOATS, dtype=np.float32), "x16": np.array(_HALF_FLOATS, dtype=np.float16)},
        _INTEGERS,
        {"s": np.array(["a,b", 'say "hi"', "", "line\nbreak", "cr\r", " pad ", "ünï", "x"] * 2)},
        {"o": _OBJECTS, "x": _TRICKY_FLOATS},
        {"only": np.array(["", "x", ""], dtype=object)},  # a lone empty field is written ""
        {"only": [math.nan, 1.0]},
        {"a": np.zeros(0), "s": np.array([], dtype=object)},
        {},
    ],
)
@pytest.mark.parametrize("float_format", ["{:.12g}", "{:.3f}", "{:,.1f}"])
def test_csv_is_byte_identical_to_the_row_by_row_writing(columns, float_format):
    table = Table(columns)
    assert table.to_csv(float_format=float_format) == _csv_row_by_row(table, float_format)


def test_csv_of_tricky_values_by_hand():
    table = Table({"x": [-0.0, math.nan, math.inf, 1e300, 1 / 3], "n": [1, 2, 3, 4, 5],
                   "s": np.array(["a,b", 'q"', "", None, math.nan], dtype=object)})  # fmt: skip
    assert table.to_csv() == (
        "x,n,s\n-0,1,\"a,b\"\n,2,\"q\"\"\"\n,3,\n1e+300,4,\n0.333333333333,5,\n"
    )
