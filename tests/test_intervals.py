"""The 95 % DBH interval: holds the DBH, NaN when failed, wider one-sided, in JSON and trees.csv."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

import macif
from macif import simulate
from macif.outputs import write_outputs
from macif.pipeline import TREE_COLUMNS
from macif.simulate import paper_datasets
from macif.stem import DBH_GOOD_MAX_HALF_WIDTH, dbh_interval, fit_stem, interval_grade


@pytest.fixture(scope="module")
def stem():
    return simulate.simulate_stem(rng=7, height_m=3.0, dbh_m=0.3, points_per_m2=3000)


def _width(res):
    return res.dbh_ci_high_m - res.dbh_ci_low_m


def test_interval_holds_the_dbh_and_the_truth(stem):
    res = fit_stem(stem.xyz, seed=0)
    assert res.dbh_ci_low_m < res.dbh_m < res.dbh_ci_high_m
    assert res.dbh_ci_low_m <= stem.dbh_m <= res.dbh_ci_high_m
    assert math.isclose(res.dbh_m - res.dbh_ci_low_m, res.dbh_ci_high_m - res.dbh_m)
    assert 0 < _width(res) < 0.03


def test_failed_dbh_has_nan_interval(stem):
    res = fit_stem(stem.xyz[stem.xyz[:, 2] > 2.0], seed=0)
    assert res.dbh_status == "failed"
    assert math.isnan(res.dbh_ci_low_m) and math.isnan(res.dbh_ci_high_m)
    assert all(math.isnan(v) for v in dbh_interval(res.sections, 1.3, 0.3, "failed"))


def test_one_sided_stem_is_less_certain(stem):
    angle = np.arctan2(stem.xyz[:, 1] - stem.y_m, stem.xyz[:, 0] - stem.x_m)
    one_sided = stem.xyz[np.abs(angle) < np.radians(60)]
    whole, half = fit_stem(stem.xyz, seed=0), fit_stem(one_sided, seed=0)
    assert half.dbh_status != "failed"
    assert _width(half) > 2 * _width(whole)
    assert half.dbh_ci_low_m <= stem.dbh_m <= half.dbh_ci_high_m


def test_interpolated_dbh_is_less_certain(stem):
    res = fit_stem(stem.xyz, seed=0)
    kw = {"model": 0.0, "side": 0.0, "rough": 0.0}
    measured = dbh_interval(res.sections, 1.3, res.dbh_m, "measured", **kw)
    interpolated = dbh_interval(res.sections, 1.3, res.dbh_m, "interpolated", interp=2.0, **kw)
    assert interpolated[1] - interpolated[0] == pytest.approx(2 * (measured[1] - measured[0]))


def test_json_has_the_interval(stem):
    out = json.loads(json.dumps(fit_stem(stem.xyz, seed=0).to_dict()))
    assert out["dbh_ci_low_m"] < out["dbh_m"] < out["dbh_ci_high_m"]
    failed = fit_stem(stem.xyz[stem.xyz[:, 2] > 2.0], seed=0).to_dict()
    assert failed["dbh_ci_low_m"] is None and failed["dbh_ci_high_m"] is None


def test_trees_csv_has_the_interval(tmp_path):
    sim = simulate.simulate_plot(rng=1, size_m=(12, 12), n_trees=4)
    result = macif.process_plot(sim.cloud, seed=0)
    i = TREE_COLUMNS.index("dbh_quality")
    assert TREE_COLUMNS[i + 1 : i + 3] == ("dbh_ci_low_m", "dbh_ci_high_m")
    write_outputs(result, tmp_path, figures=False)
    with open(tmp_path / "trees.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(k in rows[0] for k in ("dbh_ci_low_m", "dbh_ci_high_m"))
    measured = [r for r in rows if r["dbh_status"] != "failed"]
    assert measured
    for r in measured:
        assert float(r["dbh_ci_low_m"]) < float(r["dbh_m"]) < float(r["dbh_ci_high_m"])


def test_bounds_of_many_stems_at_once_are_each_stems_interval(stem):
    from macif.stem import interval_bounds, interval_evidence

    results = [fit_stem(stem.xyz, seed=0), fit_stem(stem.xyz[::3], seed=0)]
    evidence = [interval_evidence(r.sections, 1.3, r.dbh_status) for r in results]
    low, high = interval_bounds([r.dbh_m for r in results], [e.spread_m for e in evidence],
                                [e.coverage for e in evidence], [e.roughness_m for e in evidence],
                                [e.interpolated for e in evidence])  # fmt: skip
    for r, lo, hi in zip(results, low, high):
        assert (lo, hi) == pytest.approx(dbh_interval(r.sections, 1.3, r.dbh_m, r.dbh_status))
        assert (lo, hi) == pytest.approx((r.dbh_ci_low_m, r.dbh_ci_high_m))


def test_interval_grade_demotes_only_good_dbhs_with_a_wide_interval():
    assert interval_grade("good", 0.30, (0.28, 0.32)) == "good"
    assert interval_grade("good", 0.30, (0.30 - 0.031, 0.30 + 0.031)) == "wide_interval"
    assert interval_grade("one_sided", 0.30, (0.2, 0.4)) == "one_sided"
    assert interval_grade("none", math.nan, (math.nan, math.nan)) == "none"


def test_a_sparse_uav_stem_is_not_graded_good(stem):
    # paper_datasets seed 0, uav stem 17: sparse sections near breast height, interpolated DBH
    # 27.6 cm for a true 30.8 cm, interval about 15.7-39.4 cm; it was graded "good"
    sparse = paper_datasets(n_stems=17, seed=0, kinds=["uav"])["uav"][16]
    res = fit_stem(sparse.xyz, seed=0)
    reach = max(res.dbh_m - res.dbh_ci_low_m, res.dbh_ci_high_m - res.dbh_m)
    assert res.dbh_status != "failed" and reach > DBH_GOOD_MAX_HALF_WIDTH * res.dbh_m
    assert res.dbh_quality == "wide_interval"
    assert fit_stem(stem.xyz, seed=0).dbh_quality == "good"  # a tight interval stays good
