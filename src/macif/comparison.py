"""A run's tree list against a reference list (a field inventory, or a simulated plot's truth).

:func:`read_tree_list` reads either list from CSV, finding its columns by name;
:func:`compare_trees` matches the trees one to one within a distance (the Hungarian matching of
:func:`macif.evaluate.match_trees`) and measures detection, commission, DBH, position and height
errors. ``macif compare`` is this on two files; ``benchmarks/bench_plot.py`` scores with it.

Errors are detected minus reference, metres.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .evaluate import match_trees
from .inventory import M2_PER_HA, PlotArea, read_plot_boundary
from .table import Table

#: Column names looked for (case-insensitively), in order, for each quantity of a tree list.
COLUMN_ALIASES: dict[str, tuple[str, ...]] = {
    "x": ("x_m", "x"),
    "y": ("y_m", "y"),
    "dbh": ("dbh_m", "dbh_cm", "dbh"),
    "height": ("height_m", "height"),
    "tree_id": ("tree_id", "id"),
}
#: Units of a DBH column named without one (``dbh``) are metres unless told; a median above
#: this (metres) means centimetres were meant, and is an error asking for the unit.
PLAIN_DBH_MAX_M = 3.0
#: Columns of the matches table (:attr:`TreeComparison.matches`).
MATCH_COLUMNS: tuple[str, ...] = (
    "status",
    "reference_id",
    "detected_id",
    "distance_m",
    "reference_x_m",
    "reference_y_m",
    "detected_x_m",
    "detected_y_m",
    "reference_dbh_m",
    "detected_dbh_m",
    "dbh_error_m",
    "reference_height_m",
    "detected_height_m",
    "height_error_m",
)


def _find_column(header: list[str], wanted: str, given: str | None, path: Path) -> str | None:
    """The header's column for a quantity: ``given`` (required to exist) or its first alias."""
    lower = {name.strip().lower(): name for name in header}
    if given is not None:
        if given.strip().lower() not in lower:
            raise InvalidInputError(
                f"{path}: no column {given!r}; the columns are {', '.join(header)}"
            )
        return lower[given.strip().lower()]
    return next((lower[a] for a in COLUMN_ALIASES[wanted] if a in lower), None)


#: Field delimiters a tree list may use: a spreadsheet in a locale with decimal commas saves its
#: CSV with semicolons (R's ``read.csv2``), some exports with tabs.
CSV_DELIMITERS = (",", ";", "\t")


def _delimiter(header_line: str) -> str:
    """The delimiter of a CSV from its header row: the most frequent of :data:`CSV_DELIMITERS`
    (a comma when none occurs)."""
    counts = [header_line.count(d) for d in CSV_DELIMITERS]
    return CSV_DELIMITERS[counts.index(max(counts))] if max(counts) else ","


def _numbers(
    rows: list[dict[str, str]], column: str | None, path: Path, *, decimal_comma: bool = False
) -> np.ndarray:
    """A column as floats (empty cells NaN; ``decimal_comma``: ``25,3`` is 25.3); a cell that is
    not a number is an error."""
    if column is None:
        return np.full(len(rows), np.nan)
    out = np.empty(len(rows))
    for i, row in enumerate(rows):
        text = (row.get(column) or "").strip()
        if decimal_comma:
            text = text.replace(",", ".")
        try:
            out[i] = float(text) if text else np.nan
        except ValueError:
            raise InvalidInputError(
                f"{path}, line {i + 2}: {column} = {text!r} is not a number"
            ) from None
    return out


def _dbh_scale(column: str, unit: str | None, dbh: np.ndarray, path: Path) -> float:
    """Metres per unit of the DBH column: ``unit`` if given, else from its name (``_cm``,
    ``_m``), else metres when the values look like metres."""
    if unit is not None:
        if unit not in ("m", "cm"):
            raise InvalidInputError(f"DBH unit must be 'm' or 'cm', got {unit!r}")
        return 0.01 if unit == "cm" else 1.0
    name = column.strip().lower()
    if name.endswith("_cm"):
        return 0.01
    plain = not name.endswith("_m") and np.isfinite(dbh).any()
    if plain and np.nanmedian(dbh) > PLAIN_DBH_MAX_M:
        raise InvalidInputError(
            f"{path}: column {column!r} has a median of {np.nanmedian(dbh):g}: centimetres? "
            "give the unit (--ref-dbh-unit cm, or m)"
        )
    return 1.0


def read_tree_list(
    path: str | Path,
    *,
    x: str | None = None,
    y: str | None = None,
    dbh: str | None = None,
    dbh_unit: str | None = None,
    height: str | None = None,
    tree_id: str | None = None,
) -> Table:
    """A tree list from CSV: positions, DBH and height, in metres.

    Columns are found by name, case-insensitively (:data:`COLUMN_ALIASES`: ``x``/``x_m``,
    ``y``/``y_m``, ``dbh``/``dbh_m``/``dbh_cm``, ``height``/``height_m``, ``tree_id``/``id``),
    or named by the arguments. ``x`` and ``y`` are required; DBH, height and id are optional.
    A ``dbh_status`` column (``trees.csv`` of ``macif run``) marks the trees without a DBH
    (``failed``), an ``in_plot`` column the trees in the run's plot.

    Parameters
    ----------
    path : str or Path
        The CSV file (UTF-8, one header row), its fields separated by commas, or by semicolons
        or tabs (found from the header row); with semicolons or tabs, numbers may use decimal
        commas (``25,3``), as spreadsheets save them in many locales.
    x, y, dbh, height, tree_id : str, optional
        Column names overriding the aliases.
    dbh_unit : {"m", "cm"}, optional
        Unit of the DBH column; default from its name (``dbh_cm``: cm), else metres.

    Returns
    -------
    Table
        ``tree_id`` (text; the row number when there is no id column), ``x_m``, ``y_m``,
        ``dbh_m``, ``height_m``, ``has_dbh`` (a finite positive DBH, status not ``failed``),
        ``in_plot`` (``True`` where the column is missing).
    """
    path = Path(path)
    try:
        with path.open(encoding="utf-8-sig", newline="") as fh:
            delimiter = _delimiter(fh.readline())
            fh.seek(0)
            reader = csv.DictReader(fh, delimiter=delimiter)
            header = list(reader.fieldnames or [])
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InvalidInputError(f"{path}: {exc}") from None
    number = partial(_numbers, path=path, decimal_comma=delimiter != ",")
    columns = {
        key: _find_column(header, key, given, path)
        for key, given in (("x", x), ("y", y), ("dbh", dbh), ("height", height), ("tree_id", tree_id))
    }
    for key in ("x", "y"):
        if columns[key] is None:
            raise InvalidInputError(
                f"{path}: no {key} column (looked for {', '.join(COLUMN_ALIASES[key])}); the "
                f"columns are {', '.join(header) or 'none'}; name it with --ref-{key}"
            )
    d = number(rows, columns["dbh"])
    if columns["dbh"] is not None:
        d = d * _dbh_scale(columns["dbh"], dbh_unit, d, path)
    lower = {c.strip().lower(): c for c in header}
    failed = _flags(rows, lower.get("dbh_status"), "failed", default=False)
    in_plot = _flags(rows, lower.get("in_plot"), "true", default=True)
    ids = [r.get(columns["tree_id"]) or "" for r in rows] if columns["tree_id"] else [str(i + 1) for i in range(len(rows))]
    return Table(
        {
            "tree_id": np.array(ids, dtype=object),
            "x_m": number(rows, columns["x"]),
            "y_m": number(rows, columns["y"]),
            "dbh_m": d,
            "height_m": number(rows, columns["height"]),
            "has_dbh": np.isfinite(d) & (np.nan_to_num(d) > 0) & ~failed,
            "in_plot": in_plot,
        }
    )


def _flags(rows: list[dict[str, str]], column: str | None, value: str, *, default: bool) -> np.ndarray:
    """Rows whose ``column`` reads ``value`` (any case); ``default`` for all without the column."""
    if column is None:
        return np.full(len(rows), default)
    return np.array([(r.get(column) or "").strip().lower() == value for r in rows], dtype=bool)


def run_plot(trees_csv: str | Path) -> PlotArea | None:
    """The plot of the run that wrote ``trees_csv``, from the ``run.json`` beside it.

    A circle is rebuilt from its centre and radius, a polygon read again from the run's
    ``plot_boundary`` file; a run without ``run.json``, or whose plot was the ground's
    footprint (the whole cloud), gives ``None``.
    """
    path = Path(trees_csv).with_name("run.json")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{path}: {exc}") from None
    plot = record.get("plot") or {}
    if plot.get("radius_m") is not None and plot.get("center_m") is not None:
        return circle_plot(plot["center_m"], plot["radius_m"])
    boundary = (record.get("config") or {}).get("plot_boundary")
    if boundary:
        if not Path(boundary).exists():
            raise InvalidInputError(
                f"{path}: the run's plot boundary {boundary} is not found from here; give it "
                "with --plot-boundary"
            )
        return PlotArea(float(plot.get("area_ha", math.nan)), str(plot.get("area_source", "boundary")),
                        boundary_m=read_plot_boundary(boundary))  # fmt: skip
    return None


def circle_plot(center_m: Sequence[float], radius_m: float) -> PlotArea:
    """A circular plot (:class:`macif.inventory.PlotArea`), centre in the file frame, metres."""
    cx, cy = (float(v) for v in center_m)
    return PlotArea(math.pi * radius_m**2 / M2_PER_HA, "circle", (cx, cy), float(radius_m))


def restrict_to_plot(trees: Table, plot: PlotArea) -> tuple[Table, int]:
    """The trees of a tree list standing in ``plot`` (by ``x_m, y_m``) and the number left out.

    Both lists of a comparison are restricted by the same rule, the stem position against the
    plot, as ``in_plot`` of ``trees.csv``; a tree within its position error of the boundary
    may so be in one list and not in the other.
    """
    inside = plot.contains(trees["x_m"], trees["y_m"]) if len(trees) else np.zeros(0, dtype=bool)
    return trees.select(inside), int(len(trees) - inside.sum())


@dataclass(frozen=True)
class TreeComparison:
    """The result of :func:`compare_trees`.

    Attributes
    ----------
    summary : dict
        ``n_reference, n_detected, matched, detection_rate`` (matched / reference),
        ``commission`` (detected trees not matched) and ``commission_rate`` (of the detected),
        ``n_dbh_compared`` and ``n_dbh_failed`` (matched trees without a detected DBH, left out
        of the DBH errors), ``dbh_bias_m, dbh_rmse_m, dbh_mae_m``, ``position_median_m,
        position_max_m``, ``n_height_compared, height_bias_m, height_rmse_m`` (pairs with both
        heights), ``max_distance_m``. Errors are detected minus reference, metres; NaN when
        there is nothing to compare.
    matches : Table
        :data:`MATCH_COLUMNS`: one row per matched pair (``status = "matched"``, in the order of
        the reference), per reference tree not found (``"omitted"``) and per detected tree not
        matched (``"commission"``).
    detected_index, reference_index : ndarray of int
        Row numbers of the matched pairs in the detected and the reference list (the first
        rows of ``matches``).
    """

    summary: dict[str, Any]
    matches: Table
    detected_index: np.ndarray
    reference_index: np.ndarray


def _stats(errors: np.ndarray) -> tuple[float, float, float]:
    """Bias, RMSE and MAE of errors, NaN when there are none."""
    if not len(errors):
        return math.nan, math.nan, math.nan
    return float(np.mean(errors)), float(np.sqrt(np.mean(errors**2))), float(np.mean(np.abs(errors)))


def compare_trees(
    detected: Mapping[str, Any], reference: Mapping[str, Any], *, max_distance_m: float = 0.5
) -> TreeComparison:
    """Match detected trees to reference trees one to one and measure the errors.

    Parameters
    ----------
    detected, reference : Table
        Tree lists of :func:`read_tree_list` (``x_m, y_m, dbh_m, height_m``, optional
        ``tree_id`` and ``has_dbh``), in one frame, metres.
    max_distance_m : float, default=0.5
        Largest distance between the positions of a matched pair, metres
        (:func:`macif.evaluate.match_trees`, the Hungarian assignment).

    Returns
    -------
    TreeComparison

    Examples
    --------
    >>> det = Table({"x_m": [0.0, 9.0], "y_m": [0.0, 9.0], "dbh_m": [0.31, 0.2]})
    >>> ref = Table({"x_m": [0.1, 5.0], "y_m": [0.0, 5.0], "dbh_m": [0.30, 0.25]})
    >>> s = compare_trees(det, ref).summary
    >>> s["matched"], s["commission"], round(s["dbh_bias_m"], 3), round(s["position_max_m"], 3)
    (1, 1, 0.01, 0.1)
    """
    det, ref = (_tree_arrays(t) for t in (detected, reference))
    i_det, i_ref = match_trees(np.c_[det["x_m"], det["y_m"]], np.c_[ref["x_m"], ref["y_m"]],
                               max_distance_m=max_distance_m)  # fmt: skip
    distance = np.hypot(det["x_m"][i_det] - ref["x_m"][i_ref], det["y_m"][i_det] - ref["y_m"][i_ref])
    dbh_err = det["dbh_m"][i_det] - ref["dbh_m"][i_ref]
    with_dbh = det["has_dbh"][i_det] & np.isfinite(dbh_err)
    height_err = det["height_m"][i_det] - ref["height_m"][i_ref]
    tall = np.isfinite(height_err)
    n_ref, n_det, n = len(ref["x_m"]), len(det["x_m"]), len(i_det)
    bias, rmse, mae = _stats(dbh_err[with_dbh])
    h_bias, h_rmse, _ = _stats(height_err[tall])
    summary = {
        "n_reference": n_ref,
        "n_detected": n_det,
        "matched": n,
        "detection_rate": n / n_ref if n_ref else math.nan,
        "commission": n_det - n,
        "commission_rate": (n_det - n) / n_det if n_det else math.nan,
        "n_dbh_compared": int(with_dbh.sum()),
        "n_dbh_failed": int((~det["has_dbh"][i_det]).sum()),
        "dbh_bias_m": bias,
        "dbh_rmse_m": rmse,
        "dbh_mae_m": mae,
        "position_median_m": float(np.median(distance)) if n else math.nan,
        "position_max_m": float(np.max(distance)) if n else math.nan,
        "n_height_compared": int(tall.sum()),
        "height_bias_m": h_bias,
        "height_rmse_m": h_rmse,
        "max_distance_m": float(max_distance_m),
    }
    matches = _matches(det, ref, i_det, i_ref, distance, with_dbh)
    return TreeComparison(summary, matches, i_det, i_ref)


def _tree_arrays(trees: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The columns :func:`compare_trees` uses, as arrays (missing ones NaN, ids row numbers)."""
    x = np.asarray(trees["x_m"], dtype=np.float64)
    out = {k: np.asarray(trees[k], dtype=np.float64) if k in trees else np.full(len(x), np.nan)
           for k in ("dbh_m", "height_m")}  # fmt: skip
    out["x_m"], out["y_m"] = x, np.asarray(trees["y_m"], dtype=np.float64)
    has = np.isfinite(out["dbh_m"]) & (np.nan_to_num(out["dbh_m"]) > 0)
    out["has_dbh"] = has & np.asarray(trees["has_dbh"], dtype=bool) if "has_dbh" in trees else has
    ids = trees["tree_id"] if "tree_id" in trees else np.arange(1, len(x) + 1)
    out["tree_id"] = np.array([str(v) for v in ids], dtype=object)
    return out


def _matches(
    det: dict[str, np.ndarray],
    ref: dict[str, np.ndarray],
    i_det: np.ndarray,
    i_ref: np.ndarray,
    distance: np.ndarray,
    with_dbh: np.ndarray,
) -> Table:
    """The matches table: matched pairs, then omitted reference trees, then commissions."""
    rows = []
    for k, (d, r) in enumerate(zip(i_det, i_ref)):
        rows.append({"status": "matched", **_side(ref, r, "reference"), **_side(det, d, "detected"),
                     "distance_m": distance[k]})  # fmt: skip
        rows[-1]["dbh_error_m"] = det["dbh_m"][d] - ref["dbh_m"][r] if with_dbh[k] else math.nan
        rows[-1]["height_error_m"] = det["height_m"][d] - ref["height_m"][r]
    for r in sorted(set(range(len(ref["x_m"]))) - set(i_ref.tolist())):
        rows.append({"status": "omitted", **_side(ref, r, "reference")})
    for d in sorted(set(range(len(det["x_m"]))) - set(i_det.tolist())):
        rows.append({"status": "commission", **_side(det, d, "detected")})
    return Table.from_rows(rows, columns=MATCH_COLUMNS)


def _side(trees: dict[str, np.ndarray], i: int, prefix: str) -> dict[str, Any]:
    """One tree's id, position, DBH (NaN without one) and height, keys prefixed."""
    return {
        f"{prefix}_id": str(trees["tree_id"][i]),
        f"{prefix}_x_m": float(trees["x_m"][i]),
        f"{prefix}_y_m": float(trees["y_m"][i]),
        f"{prefix}_dbh_m": float(trees["dbh_m"][i]) if trees["has_dbh"][i] else math.nan,
        f"{prefix}_height_m": float(trees["height_m"][i]),
    }
