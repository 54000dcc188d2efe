"""Table: the column container of tree lists and profiles; atomic writes."""

from __future__ import annotations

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
