"""macif compare: matching a run's trees to a reference list, by hand and against bench_plot."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from macif.cli import cli
from macif.comparison import compare_trees, read_tree_list

DETECTED = """tree_id,x_m,y_m,dbh_m,dbh_status,height_m,in_plot
1,0,0,0.31,measured,20,True
2,10,0,0.22,corrected,15,True
3,20,0,,failed,18,True
4,50,50,0.30,measured,12,False
"""
# upper-case names, DBH in cm, an empty height, a tree not detected
REFERENCE = """ID,X,Y,DBH_cm,Height
a,0.1,0,30,21
b,10,0.2,20,14
c,20,0.3,25,
d,30,30,40,25
"""


@pytest.fixture
def lists(tmp_path):
    (tmp_path / "trees.csv").write_text(DETECTED)
    (tmp_path / "ref.csv").write_text(REFERENCE)
    return tmp_path / "trees.csv", tmp_path / "ref.csv"


def test_figures_by_hand(lists, tmp_path):
    out = tmp_path / "cmp"
    result = CliRunner().invoke(cli, ["compare", *map(str, lists), "--json", "-o", str(out)])
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    assert (s["n_reference"], s["n_detected"], s["matched"], s["commission"]) == (4, 4, 3, 1)
    assert s["detection_rate"] == 0.75 and s["commission_rate"] == 0.25
    assert (s["n_dbh_compared"], s["n_dbh_failed"]) == (2, 1)  # tree 3 has no DBH
    assert s["dbh_bias_m"] == pytest.approx(0.015)  # +1 cm and +2 cm
    assert s["dbh_rmse_m"] == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    assert s["dbh_mae_m"] == pytest.approx(0.015)
    assert s["position_median_m"] == pytest.approx(0.2) and s["position_max_m"] == pytest.approx(0.3)
    assert s["n_height_compared"] == 2  # c has no height
    assert s["height_bias_m"] == pytest.approx(0.0) and s["height_rmse_m"] == pytest.approx(1.0)
    assert json.loads((out / "compare.json").read_text())["matched"] == 3
    with open(out / "matches.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["matched"] * 3 + ["omitted", "commission"]
    assert [(r["reference_id"], r["detected_id"]) for r in rows[:3]] == [("a", "1"), ("b", "2"), ("c", "3")]
    assert float(rows[1]["dbh_error_m"]) == pytest.approx(0.02) and rows[2]["dbh_error_m"] == ""


def test_only_the_trees_in_the_plot(lists):
    # no run.json beside trees.csv: the trees marked in_plot, the whole reference
    result = CliRunner().invoke(cli, ["compare", *map(str, lists), "--json", "--in-plot"])
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    assert (s["n_detected"], s["matched"], s["commission"], s["n_reference"]) == (3, 3, 0, 4)
    assert s["plot"] == "in_plot of TREES.csv" and s["n_detected_outside_plot"] == 1


def test_the_reference_is_cut_to_the_runs_plot(lists):
    # a run with a 25 m circle at (0, 0): reference tree d (30, 30) and detected 4 are outside
    lists[0].with_name("run.json").write_text(json.dumps(
        {"plot": {"area_ha": 0.196, "area_source": "circle", "center_m": [0, 0], "radius_m": 25}}))
    result = CliRunner().invoke(cli, ["compare", *map(str, lists), "--json", "--in-plot"])
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    assert (s["n_reference"], s["n_detected"], s["matched"], s["commission"]) == (3, 3, 3, 0)
    assert s["detection_rate"] == 1.0 and s["plot"] == "circle"
    assert (s["n_reference_outside_plot"], s["n_detected_outside_plot"]) == (1, 1)
    text = CliRunner().invoke(cli, ["compare", *map(str, lists), "--in-plot"]).output
    assert "in the plot (circle): left out 1 reference and 1 detected trees outside it" in text


def test_a_plot_given_on_the_command_line(lists, tmp_path):
    # a 15 m circle at (10, 0) holds a, b, c and trees 1, 2, 3; d and tree 4 are outside
    args = ["compare", *map(str, lists), "--json"]
    s = json.loads(CliRunner().invoke(cli, [*args, "--plot-radius", "15", "--plot-center", "10", "0"]).output)
    assert (s["n_reference"], s["n_detected"], s["matched"]) == (3, 3, 3)
    assert s["plot_area_ha"] == pytest.approx(math.pi * 225 / 10_000)
    # a square 5 x 5 m around (10, 0): b and tree 2 only
    square = tmp_path / "plot.geojson"
    square.write_text(json.dumps({"type": "Polygon", "coordinates": [[[7.5, -2.5], [12.5, -2.5],
                                  [12.5, 2.5], [7.5, 2.5], [7.5, -2.5]]]}))  # fmt: skip
    s = json.loads(CliRunner().invoke(cli, [*args, "--plot-boundary", str(square)]).output)
    assert (s["n_reference"], s["n_detected"], s["matched"], s["plot"]) == (1, 1, 1, "boundary plot.geojson")
    bad = CliRunner().invoke(cli, [*args, "--plot-radius", "15"])
    assert bad.exit_code == 2 and "--plot-radius and --plot-center go together" in bad.output


def test_printout_in_cm(lists):
    result = CliRunner().invoke(cli, ["compare", *map(str, lists)])
    assert result.exit_code == 0, result.output
    assert "detection rate 75.0 %, commission 1 (25.0 %)" in result.output
    assert "bias +1.50 cm, RMSE 1.58 cm, MAE 1.50 cm" in result.output
    assert "position error: median 20.00 cm, max 30.00 cm" in result.output


def test_columns_named_and_units(lists, tmp_path):
    ref = tmp_path / "field.csv"
    ref.write_text("nr;e;n;d\n".replace(";", ",") + "a,0.1,0,30\n")
    args = ["compare", str(lists[0]), str(ref), "--json"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 2
    assert "no x column (looked for x_m, x); the columns are nr, e, n, d" in result.output
    result = CliRunner().invoke(cli, [*args, "--ref-x", "E", "--ref-y", "n", "--ref-dbh", "d",
                                      "--ref-dbh-unit", "cm", "--ref-id", "nr"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["dbh_bias_m"] == pytest.approx(0.01)
    result = CliRunner().invoke(cli, [*args, "--ref-x", "nope"])
    assert result.exit_code == 2 and "no column 'nope'; the columns are nr, e, n, d" in result.output
    ref.write_text("x,y,dbh\n0.1,0,30\n")  # a plain dbh of 30: centimetres, not metres
    result = CliRunner().invoke(cli, ["compare", str(lists[0]), str(ref)])
    assert result.exit_code == 2 and "--ref-dbh-unit cm" in result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("delimiter", [";", "\t"])
def test_a_spreadsheet_list_with_semicolons_or_tabs_and_decimal_commas(tmp_path, delimiter):
    """A field list as a spreadsheet saves it where the decimal mark is a comma (semicolons, or
    tabs) reads as the same list with commas and points."""
    rows = [["tree_id", "x", "y", "dbh_cm", "height_m"], ["7", "1,25", "-3,5", "25,3", "18,0"],
            ["8", "4", "2,75", "", "20,5"]]  # fmt: skip
    local = tmp_path / "field_local.csv"
    local.write_text("\n".join(delimiter.join(r) for r in rows) + "\n", encoding="utf-8")
    plain = tmp_path / "field.csv"
    plain.write_text("\n".join(",".join(c.replace(",", ".") for c in r) for r in rows) + "\n")
    got, expected = read_tree_list(local), read_tree_list(plain)
    assert got.columns == expected.columns
    for name in ("x_m", "y_m", "dbh_m", "height_m"):
        np.testing.assert_array_equal(got[name], expected[name])
    assert list(got["tree_id"]) == ["7", "8"]
    np.testing.assert_allclose(got["dbh_m"][:1], [0.253])


def _bench_plot():
    here = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(here))  # bench_plot imports its sibling _peers
    try:
        spec = importlib.util.spec_from_file_location("bench_plot", here / "bench_plot.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(here))
    return module


def test_compare_gives_bench_plot_figures(tmp_path):
    """macif compare on a run's trees.csv and a simulated truth = bench_plot's scoring."""
    from macif.io import write_cloud
    from macif.simulate import simulate_plot

    sim = simulate_plot(rng=1, size_m=(12, 12), n_trees=4)
    write_cloud(sim.cloud, tmp_path / "p.laz")
    sim.truth.to_csv(tmp_path / "p_truth.csv")
    out = tmp_path / "out"
    run = CliRunner().invoke(cli, ["run", str(tmp_path / "p.laz"), "-o", str(out), "--no-figures"])
    assert run.exit_code == 0, run.output
    result = CliRunner().invoke(
        cli, ["compare", str(out / "trees.csv"), str(tmp_path / "p_truth.csv"), "--json"]
    )
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    bench = _bench_plot()
    truth = bench.read_csv(tmp_path / "p_truth.csv")
    scored = bench.score_macif(out, truth, 0.02)
    assert (s["n_reference"], s["n_detected"], s["matched"]) == (
        scored["n_truth"], scored["n_detected"], scored["found"]
    )  # fmt: skip
    assert s["n_dbh_compared"] == scored["dbh_reliable"]
    assert 100 * s["dbh_bias_m"] == pytest.approx(scored["dbh_bias_cm"])
    assert 100 * s["position_max_m"] == pytest.approx(scored["pos_max_cm"])
    assert s["matched"] == 4 and abs(s["dbh_bias_m"]) < 0.01  # the run finds the 4 trees
    assert s["n_height_compared"] == 4 and np.isfinite(s["height_rmse_m"])


def test_library_matches_one_to_one(lists):
    from macif.table import Table

    ref = read_tree_list(lists[1])
    assert ref["dbh_m"].tolist() == pytest.approx([0.3, 0.2, 0.25, 0.4])  # cm converted
    assert ref["tree_id"].tolist() == ["a", "b", "c", "d"]
    # two detections near one reference tree: one match, one commission
    d = Table({"x_m": [0.0, 0.3], "y_m": [0.0, 0.0], "dbh_m": [0.3, 0.3]})
    r = Table({"x_m": [0.1], "y_m": [0.0], "dbh_m": [0.3]})
    s = compare_trees(d, r).summary
    assert (s["matched"], s["commission"], s["position_max_m"]) == (1, 1, pytest.approx(0.1))


def test_in_plot_on_a_run_with_a_circle_cuts_the_truth_to_it(tmp_path):
    from macif.io import write_cloud
    from macif.simulate import simulate_plot

    sim = simulate_plot(rng=1, size_m=(12, 12), n_trees=4)
    write_cloud(sim.cloud, tmp_path / "p.laz")
    sim.truth.to_csv(tmp_path / "p_truth.csv")
    out = tmp_path / "out"
    run = CliRunner().invoke(cli, ["run", str(tmp_path / "p.laz"), "-o", str(out), "--no-figures",
                                   "--plot-radius", "4"])  # fmt: skip
    assert run.exit_code == 0, run.output
    center = json.loads((out / "run.json").read_text())["plot"]["center_m"]
    truth = read_tree_list(tmp_path / "p_truth.csv")
    inside = np.hypot(truth["x_m"] - center[0], truth["y_m"] - center[1]) <= 4
    assert 0 < inside.sum() < len(inside)  # the circle leaves true trees out
    args = ["compare", str(out / "trees.csv"), str(tmp_path / "p_truth.csv"), "--json"]
    whole = json.loads(CliRunner().invoke(cli, args).output)
    s = json.loads(CliRunner().invoke(cli, [*args, "--in-plot"]).output)
    assert (s["n_reference"], s["n_reference_outside_plot"]) == (int(inside.sum()), int((~inside).sum()))
    assert s["matched"] == s["n_reference"] and s["commission"] == 0  # none counted as missed
    assert s["n_detected"] + s["n_detected_outside_plot"] == whole["n_detected"]
