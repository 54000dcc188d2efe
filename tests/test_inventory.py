"""The inventory: plot area and in_plot, the stand table and DBH classes, by hand and on a run."""

from __future__ import annotations

import csv
import json
import math
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from macif.cli import cli
from macif.errors import InvalidInputError
from macif.inventory import (
    MIN_TOP_POINTS,
    dbh_classes,
    fit_naslund,
    ground_cells,
    height_status,
    model_heights,
    naslund_height,
    plot_area,
    polygon_area_m2,
    read_plot_boundary,
    stand_diameters,
    stand_table,
)
from macif.pipeline import PlotConfig
from macif.table import Table

EXTENT = (0.0, 0.0, 30.0, 20.0)


def _trees(**extra):
    """Four trees by hand: DBH 0.2, 0.4 m, one failed DBH, one outside the plot."""
    return Table(
        {
            "x_m": [1.0, 2.0, 3.0, 50.0],
            "y_m": [1.0, 2.0, 3.0, 50.0],
            "in_plot": [True, True, True, False],
            "dbh_m": [0.2, 0.4, np.nan, 0.3],
            "dbh_status": ["measured", "measured", "failed", "measured"],
            "height_m": [10.0, 20.0, 15.0, 30.0],
            "volume_m3": [0.2, 1.0, np.nan, 0.5],
            **extra,
        }
    )


def test_stand_table_by_hand():
    row = stand_table(_trees(), 0.01, area_source="circle", input_name="p.laz").rows()[0]
    qmd = math.sqrt((0.04 + 0.16) / 2)  # the failed DBH's imputed diameter: no sections, no curve
    g1, g2, g3 = (math.pi * d**2 / 4 for d in (0.2, 0.4, qmd))
    assert row["n_trees"] == 3 and row["n_trees_without_dbh"] == 1 and row["n_dbh_imputed"] == 1
    assert row["basal_area_method"] == "measured DBH of 2 trees; imputed for 1: plot qmd 1"
    assert row["stems_per_ha"] == pytest.approx(300.0)  # the failed DBH counts
    assert row["basal_area_m2_per_ha"] == pytest.approx((g1 + g2 + g3) * 100)
    assert row["qmd_m"] == pytest.approx(qmd)
    assert row["mean_dbh_m"] == pytest.approx((0.6 + qmd) / 3)
    assert row["mean_height_m"] == pytest.approx(15.0)
    assert row["lorey_height_m"] == pytest.approx((g1 * 10 + g2 * 20 + g3 * 15) / (g1 + g2 + g3))
    assert row["volume_m3_per_ha"] == pytest.approx(120.0)
    # the failed DBH has no volume: the stand's volume says it leaves that tree out
    assert row["volume_method"] == (
        "sum of section discs over the measured stem; 1 of 3 trees without a volume left out"
    )
    assert (row["input"], row["area_source"]) == ("p.laz", "circle")
    measured = _trees().select(np.array([True, True, False, True]))
    assert stand_table(measured, 0.01, area_source="circle").rows()[0]["volume_method"] == (
        "sum of section discs over the measured stem"
    )


def _sections(tree_id, z_m, diameter_m, status):
    n = len(z_m)
    return Table({"tree_id": [tree_id] * n, "z_m": z_m, "diameter_m": diameter_m, "status": status})


def test_a_failed_dbh_is_imputed_from_the_profile_then_the_height_curve():
    trees = _trees()
    # tree 3 failed: its good sections from 0.8 to 2.8 m give the profile's median ...
    trees = trees.with_columns(tree_id=[1, 2, 3, 4])
    sections = _sections(3, [0.3, 0.9, 1.3, 2.0, 2.5, 3.5], [0.9, 0.33, 0.31, 0.30, 0.2, 0.1],
                         ["reference", "corrected", "carried", "accepted", "reference", "reference"])
    d, source = stand_diameters(trees, sections=sections)
    assert d[2] == pytest.approx(0.30) and source.tolist()[2] == "stem profile"  # not 0.3 m, 3.5 m
    assert source.tolist() == ["measured", "measured", "stem profile", "measured"]
    # ... with fewer than PROFILE_MIN_SECTIONS good ones, the Näslund curve inverted at 15 m
    curve = {"a": 0.02, "b": 0.2}
    d, source = stand_diameters(trees, sections=sections.select(np.arange(6) < 3), height_curve=curve)
    assert source[2] == "height curve"
    assert float(naslund_height(d[2], 0.02, 0.2)[0]) == pytest.approx(15.0)
    # above the curve's asymptote (1.3 + 1 / b^2 = 26.3 m) the plot's qmd
    tall = trees.with_columns(height_m=[10.0, 20.0, 30.0, 30.0])
    d, source = stand_diameters(tall, height_curve=curve)
    assert source[2] == "plot qmd" and d[2] == pytest.approx(math.sqrt((0.04 + 0.16 + 0.09) / 3))
    # below the asymptote but beyond the measured DBHs (0.2-0.4 m): no extrapolation either
    beyond = trees.with_columns(height_m=[10.0, 20.0, 25.0, 30.0])
    assert float(stand_diameters(beyond, height_curve=curve)[0][2]) == pytest.approx(d[2])
    assert stand_diameters(beyond, height_curve=curve)[1][2] == "plot qmd"
    row = stand_table(trees, 0.01, area_source="circle", sections=sections).rows()[0]
    assert row["basal_area_method"] == "measured DBH of 2 trees; imputed for 1: stem profile 1"
    assert row["basal_area_m2_per_ha"] == pytest.approx(math.pi * (0.04 + 0.16 + 0.09) / 4 * 100)


def test_no_diameter_without_any_measured_dbh():
    trees = _trees(dbh_m=[np.nan] * 4, dbh_status=["failed"] * 4)
    row = stand_table(trees, 0.01, area_source="circle").rows()[0]
    assert row["n_trees"] == 3 and row["n_dbh_imputed"] == 0 and row["basal_area_m2_per_ha"] == 0
    assert row["basal_area_method"] == "measured DBH of 0 trees; no diameter for 3"


def test_stand_of_no_tree_and_zero_area():
    empty = _trees().select(np.zeros(4, bool))
    row = stand_table(empty, 0.01, area_source="circle").rows()[0]
    assert row["n_trees"] == 0 and row["stems_per_ha"] == 0 and row["qmd_m"] is None
    assert stand_table(_trees(), 0.0, area_source="x").rows()[0]["stems_per_ha"] is None
    assert len(dbh_classes(empty, 0.01)) == 0


def test_dbh_classes_from_zero_half_open():
    trees = _trees(dbh_m=[0.25, 0.049, np.nan, 0.3])  # 0.3 m is outside the plot
    classes = dbh_classes(trees, 0.01, class_width_m=0.05)
    assert classes["class_low_m"].tolist() == pytest.approx([0, 0.05, 0.1, 0.15, 0.2, 0.25])
    assert classes["n_trees"].tolist() == [1, 0, 0, 1, 0, 1]  # 0.25 m is in [0.25, 0.30)
    # the failed DBH is in the class of its imputed diameter (the plot's qmd, 0.18 m)
    assert classes["n_dbh_imputed"].tolist() == [0, 0, 0, 1, 0, 0]
    assert classes["stems_per_ha"].sum() == pytest.approx(300.0)
    assert classes["basal_area_m2_per_ha"][-1] == pytest.approx(math.pi * 0.25**2 / 4 * 100)


def test_circle_area_is_exact_centred_on_the_extent_by_default():
    plot = plot_area(extent_m=EXTENT, radius_m=8.0)
    assert plot.area_ha == math.pi * 64 / 10_000
    assert plot.center_m == (15.0, 10.0) and plot.area_source == "circle"
    assert plot.contains([15.0, 23.0, 23.01, np.nan], [10.0, 10.0, 10.0, 0.0]).tolist() == [
        True, True, False, False,
    ]  # fmt: skip
    assert not plot.warnings


def test_circle_partly_outside_the_cloud_warns(caplog):
    plot = plot_area(extent_m=EXTENT, radius_m=12.0)  # y reaches -2 .. 22
    assert len(plot.warnings) == 1 and "reaches past the cloud's extent" in plot.warnings[0]
    assert plot.area_ha == math.pi * 144 / 10_000  # the stated area all the same
    assert "reaches past" in caplog.text


def test_a_plot_wholly_outside_the_cloud_is_refused_before_any_work(small_plot, monkeypatch):
    """A centre in local coordinates for a cloud in UTM: refused with the fix, before the
    ground filter runs (not a stand of 0 trees after the whole run)."""
    import macif.pipeline

    with pytest.raises(InvalidInputError, match=r"lies outside the cloud's extent.*cloud's coordinates"):
        plot_area(extent_m=EXTENT, radius_m=5.0, center_m=(100.0, 100.0))
    ring = np.array([[40.0, 0.0], [50.0, 0.0], [50.0, 10.0]])
    with pytest.raises(InvalidInputError, match=r"the plot boundary b\.geojson lies outside"):
        plot_area(extent_m=EXTENT, boundary_m=ring, boundary_name="b.geojson")

    def no_ground(*args, **kwargs):
        raise AssertionError("the ground filter ran")

    monkeypatch.setattr(macif.pipeline, "height_above_ground", no_ground)
    config = PlotConfig(plot_radius_m=5.0, plot_center_m=(0.0, 0.0))
    with pytest.raises(InvalidInputError, match="lies outside the cloud's extent"):
        macif.pipeline.process_plot(small_plot, config=config)


def test_polygon_area_contains_and_ground_footprint():
    ring = [[0, 0], [10, 0], [10, 10], [5, 15], [0, 10]]
    assert polygon_area_m2(ring) == pytest.approx(125.0)
    plot = plot_area(extent_m=EXTENT, boundary_m=ring, boundary_name="b.geojson")
    assert plot.area_ha == pytest.approx(0.0125) and plot.area_source == "boundary b.geojson"
    assert plot.contains([5, 5, 9, 11], [5, 14, 14, 5]).tolist() == [True, True, False, False]
    xy = np.array([[0.5, 0.5], [0.7, 0.2], [1.5, 0.5], [3.5, 3.5], [2.5, 2.5]])
    cells = ground_cells(xy, [0.0, 0.1, -0.2, 0.0, 5.0])  # the last point is no ground
    assert cells.tolist() == [[0, 0], [1, 0], [3, 3]]
    # local coordinates and their offset give the file frame's cells
    shifted = ground_cells(xy - [500000.0, 40.0], [0.0, 0.1, -0.2, 0.0, 5.0], offset_m=[500000.0, 40.0])
    assert shifted.tolist() == cells.tolist()
    foot = plot_area(extent_m=EXTENT, cells=cells)
    assert foot.area_ha == pytest.approx(3e-4) and foot.area_source == "ground footprint"
    assert foot.contains([100.0], [100.0]).all()


def test_read_geojson_boundary(tmp_path):
    path = tmp_path / "plot.geojson"
    ring = [[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]]
    feature = {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    assert read_plot_boundary(path).tolist() == ring[:-1]
    path.write_text(json.dumps({"type": "Polygon", "coordinates": [ring, ring]}))
    with pytest.raises(InvalidInputError, match="hole"):
        read_plot_boundary(path)
    path.write_text(json.dumps({"type": "Point", "coordinates": [0, 0]}))
    with pytest.raises(InvalidInputError, match="expected one Polygon, got Point"):
        read_plot_boundary(path)
    with pytest.raises(InvalidInputError, match=r"give a \.geojson or \.gpkg"):
        read_plot_boundary(tmp_path / "plot.shp")


def test_read_geopackage_boundary(tmp_path):
    raw = pytest.importorskip("pyogrio.raw")
    import struct

    ring = [(0.0, 0.0), (6.0, 0.0), (6.0, 2.0), (0.0, 0.0)]
    wkb = struct.pack("<BIII", 1, 3, 1, len(ring)) + b"".join(struct.pack("<dd", *p) for p in ring)
    path = tmp_path / "plot.gpkg"
    raw.write(str(path), np.array([wkb], dtype=object), [], [], driver="GPKG",
              geometry_type="Polygon", layer="plot", crs="EPSG:25830")  # fmt: skip
    assert polygon_area_m2(read_plot_boundary(path)) == pytest.approx(6.0)


def test_geopackage_without_pyogrio_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyogrio.raw", None)
    with pytest.raises(InvalidInputError, match=r"needs pyogrio .*or give the boundary as GeoJSON"):
        read_plot_boundary(tmp_path / "plot.gpkg")


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"plot_radius_m": -1.0}, "plot_radius_m must be a positive number"),
        ({"plot_center_m": (1.0, 2.0)}, "plot_center_m needs plot_radius_m"),
        ({"plot_radius_m": 5.0, "plot_center_m": (1.0,)}, "two coordinates"),
        ({"plot_radius_m": 5.0, "plot_boundary": __file__}, "not both"),
        ({"plot_boundary": "missing.geojson"}, "is not a file"),
        ({"dbh_class_width_m": 0.0}, "dbh_class_width_m must be a positive number"),
    ],
)
def test_plot_settings_are_checked(settings, message):
    with pytest.raises(InvalidInputError, match=message):
        PlotConfig(**settings)


def _csv(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_run_on_a_circle_matches_the_truth(tmp_path):
    """A 12 m x 12 m synthetic plot (4 trees), a 5 m circle: stems and basal area per hectare
    against the truth's trees inside the circle."""
    from macif.io import write_cloud
    from macif.simulate import simulate_plot

    sim = simulate_plot(rng=1, size_m=(12, 12), n_trees=4)
    write_cloud(sim.cloud, tmp_path / "p.laz")
    cx, cy = (float(v) for v in sim.cloud.offset[:2] + np.array([7.0, 5.0]))
    out = tmp_path / "out"
    result = CliRunner().invoke(
        cli,
        ["run", str(tmp_path / "p.laz"), "-o", str(out), "--no-figures", "--plot-radius", "4",
         "--plot-center", str(cx), str(cy)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    truth = sim.truth
    inside = np.hypot(np.asarray(truth["x_m"]) - cx, np.asarray(truth["y_m"]) - cy) <= 4
    assert 0 < inside.sum() < len(truth)  # the circle leaves a tree out
    area_ha = math.pi * 16 / 10_000
    stand = _csv(out / "stand.csv")
    assert len(stand) == 1 and float(stand[0]["area_ha"]) == pytest.approx(area_ha, rel=1e-12)
    assert stand[0]["area_source"] == "circle" and stand[0]["input"] == "p.laz"
    assert float(stand[0]["stems_per_ha"]) == pytest.approx(inside.sum() / area_ha)
    basal_truth = np.sum(math.pi * np.asarray(truth["dbh_m"])[inside] ** 2 / 4) / area_ha
    assert float(stand[0]["basal_area_m2_per_ha"]) == pytest.approx(basal_truth, rel=0.05)
    trees = _csv(out / "trees.csv")
    assert sum(t["in_plot"] == "True" for t in trees) == inside.sum()
    assert len(trees) == len(truth)  # the trees outside are measured and listed too
    classes = _csv(out / "dbh_classes.csv")
    assert sum(int(c["n_trees"]) for c in classes) == inside.sum()
    record = json.loads((out / "run.json").read_text())
    assert record["plot"]["area_ha"] == pytest.approx(area_ha)
    assert record["stand"]["n_trees"] == inside.sum()
    assert {"stand_csv", "dbh_classes_csv"} <= set(record["outputs"])
    assert {t["height_status"] for t in trees} <= {"measured", "short", "modelled"}
    assert record["height_curve"]["model"] == "naslund"


def test_height_status_rules():
    extent = (0.0, 0.0, 20.0, 20.0)
    n = [MIN_TOP_POINTS, MIN_TOP_POINTS - 1, 50, 50, 50]
    xy = [[10, 10], [10, 10], [0.5, 10], [10, 19.5], [np.nan, np.nan]]
    assert height_status(n, xy, extent).tolist() == ["measured", "short", "short", "short", "short"]


def test_naslund_fit_recovers_the_curve_and_models_short_heights():
    a, b = 0.05, 0.25
    d = np.array([0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.3, 0.3, 0.3, 0.2])
    h_true = naslund_height(d, a, b)
    assert fit_naslund(d[:6], h_true[:6]) == pytest.approx((a, b))
    measured = h_true.copy()
    measured[6] = h_true[6] - 5  # probably short, and short: modelled
    measured[7] = h_true[7] + 3  # probably short, but above the curve: a lower bound, kept
    measured[8] = np.nan  # no height: modelled
    status = ["measured"] * 6 + ["short", "short", "measured", "short"]
    dbh_status = ["measured"] * 9 + ["failed"]  # no DBH: nothing to model it from
    trees = Table({"dbh_m": d, "dbh_status": dbh_status, "height_measured_m": measured,
                   "height_m": measured, "height_status": status, "volume_m3": np.ones(10)})  # fmt: skip
    modelled, curve = model_heights(trees)
    assert (curve["a"], curve["b"]) == pytest.approx((a, b)) and curve["n_trees"] == 6
    assert curve["rmse_m"] == pytest.approx(0, abs=1e-9) and curve["n_modelled"] == 2
    assert modelled["height_status"].tolist()[6:] == ["modelled", "short", "modelled", "short"]
    assert modelled["height_m"][[6, 8]] == pytest.approx(h_true[[6, 8]])
    assert modelled["height_m"][7] == measured[7]
    assert modelled["height_measured_m"][6] == measured[6]
    again, _ = model_heights(modelled)  # as on a tiled run's merged trees
    np.testing.assert_array_equal(again["height_m"], modelled["height_m"])
    assert again["height_status"].tolist() == modelled["height_status"].tolist()
    row = stand_table(modelled, 0.1, area_source="circle", height_curve=curve).rows()[0]
    assert row["n_heights_modelled"] == 2 and row["naslund_a"] == pytest.approx(a)
    assert fit_naslund(d[:4], h_true[:4]) is None  # too few trees


def test_a_boundary_plot_and_the_ground_footprint_of_a_run(tmp_path):
    """A polygon plot through the pipeline; the footprint of the same cloud is about its area."""
    from macif.pipeline import process_plot
    from macif.simulate import simulate_plot

    sim = simulate_plot(rng=1, size_m=(12, 12), n_trees=4)
    x0, y0 = (float(v) for v in sim.cloud.offset[:2])
    ring = [[x0, y0], [x0 + 6, y0], [x0 + 6, y0 + 12], [x0, y0 + 12]]  # the west half
    path = tmp_path / "half.geojson"
    path.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    result = process_plot(sim.cloud, config=PlotConfig(method="lsq", plot_boundary=str(path)))
    assert result.plot.area_ha == pytest.approx(0.0072)
    assert result.plot.area_source == "boundary half.geojson"
    west = np.asarray(result.trees["x_m"]) < x0 + 6
    np.testing.assert_array_equal(np.asarray(result.trees["in_plot"]), west)
    xy = result.cloud.xyz[:, :2] + result.cloud.offset[:2]
    footprint = plot_area(extent_m=(0, 0, 1, 1), cells=ground_cells(xy, result.height_above_ground_m))
    assert 0.0125 < footprint.area_ha <= 0.0169  # 144 m² of ground, up to 13 x 13 cells of 1 m
