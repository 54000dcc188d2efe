"""The main job end to end: process_plot, its outputs, and the `macif run` / `macif demo` CLI."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from click.testing import CliRunner

import macif
from conftest import shared_data
from macif.cli import cli
from macif.errors import InvalidInputError
from macif.evaluate import match_trees
from macif.outputs import write_outputs
from macif.pipeline import PlotConfig, process_plot
from macif.simulate import simulate_plot


@pytest.fixture(scope="module")
def sim_plot():
    return simulate_plot(rng=3, size_m=(16.0, 8.0), n_trees=4, preset="tls", understory=True)


@pytest.fixture(scope="module")
def sim_result(sim_plot):
    return process_plot(sim_plot.cloud, seed=0)


def test_trees_found_with_dbh_and_position(sim_plot, sim_result):
    trees, truth = sim_result.trees, sim_plot.truth
    det = np.c_[trees["x_m"], trees["y_m"]].astype(float)
    i_det, i_ref = match_trees(det, np.c_[truth["x_m"], truth["y_m"]])
    assert len(i_ref) == len(truth) == 4
    dbh_err = np.asarray(trees["dbh_m"], float)[i_det] - np.asarray(truth["dbh_m"], float)[i_ref]
    pos_err = np.hypot(*(det[i_det] - np.c_[truth["x_m"], truth["y_m"]][i_ref]).T)
    assert np.all(np.abs(dbh_err) < 0.02)
    assert np.all(pos_err < 0.05)


def test_result_records_config_seed_and_timings(sim_result):
    record = sim_result.run_record()
    assert record["seed"] == 0
    assert record["macif_version"] == macif.__version__
    assert {"ground", "stem_detection", "stem_fitting", "total"} <= set(record["timings_s"])
    assert record["config"]["method"] == "macif"
    assert len(sim_result.tree_id) == len(sim_result.cloud)


def test_same_seed_same_trees(sim_plot, sim_result):
    again = process_plot(sim_plot.cloud, seed=0)
    np.testing.assert_array_equal(again.trees["dbh_m"], sim_result.trees["dbh_m"])


def test_outputs_are_complete_and_in_the_input_frame(tmp_path, sim_plot, sim_result):
    written = write_outputs(sim_result, tmp_path)
    for kind in ("trees_csv", "sections_csv", "geojson", "trees_laz", "circles_laz", "report", "run_json"):
        assert written[kind].exists(), kind
    header = (tmp_path / "trees.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["tree_id", "x_m", "y_m", "z_ground_m", "dbh_m", "dbh_status"]
    sections_header = (tmp_path / "sections.csv").read_text().splitlines()[0].split(",")
    assert {"tree_id", "z_m", "x_m", "y_m", "radius_m", "diameter_m", "n_points", "status"} <= set(sections_header)
    las = laspy.read(written["trees_laz"])
    assert len(las.points) == len(sim_plot.cloud)
    assert {"treeID", "HeightAboveGround"} <= set(las.point_format.extra_dimension_names)
    assert set(np.unique(las["treeID"])) >= set(np.asarray(sim_result.trees["tree_id"]).tolist())
    assert las.header.parse_crs is not None
    reread = macif.read_cloud(written["trees_laz"])
    assert reread.crs_wkt and "UTM" in reread.crs_wkt
    np.testing.assert_allclose(reread.xyz + reread.offset, sim_plot.cloud.xyz + sim_plot.cloud.offset, atol=1e-3)
    geo = json.loads(written["geojson"].read_text())
    assert len(geo["features"]) == len(sim_result.trees)
    x0, y0 = geo["features"][0]["geometry"]["coordinates"]
    assert x0 > 4e5 and y0 > 4e6  # UTM, not the local frame
    record = json.loads(written["run_json"].read_text())
    assert record["outputs"]["trees_csv"] == "trees.csv"
    assert not list(tmp_path.glob(".*part*")), "temporary files left behind"
    html = written["report"].read_text()
    assert "<table" in html and "plot_map.png" in html


def test_one_failing_tree_is_reported_and_the_plot_goes_on(sim_plot, monkeypatch):
    import macif.pipeline as pipeline

    real = pipeline.measure_tree

    def flaky(xyz, hag, tree_id, config, seed_key):
        if tree_id == 2:
            raise RuntimeError("simulated failure")
        return real(xyz, hag, tree_id, config, seed_key)

    monkeypatch.setattr(pipeline, "measure_tree", flaky)
    result = process_plot(sim_plot.cloud, seed=0)
    assert 2 not in np.asarray(result.trees["tree_id"]).tolist()
    assert len(result.trees) == 3
    assert [(f.tree_id, f.stage) for f in result.failures] == [(2, "stem_fitting")]
    assert "simulated failure" in result.failures[0].reason


def test_existing_tree_ids_and_heights_are_used(sim_plot, sim_result):
    cloud = sim_plot.cloud.with_attributes(
        treeID=sim_result.tree_id, Z0=sim_result.height_above_ground_m
    )
    result = process_plot(cloud, seed=0)
    assert "ground" not in result.timings_s and "stem_detection" not in result.timings_s
    np.testing.assert_allclose(
        np.sort(np.asarray(result.trees["dbh_m"], float)),
        np.sort(np.asarray(sim_result.trees["dbh_m"], float)),
        atol=0.005,
    )


def test_geographic_crs_is_refused(sim_plot):
    wkt = 'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.0174532925199433]]'
    cloud = macif.PointCloud(sim_plot.cloud.xyz, offset=sim_plot.cloud.offset, crs_wkt=wkt)
    with pytest.raises(InvalidInputError, match="geographic"):
        process_plot(cloud)


def test_config_rejects_unknown_keys():
    with pytest.raises(InvalidInputError, match="unknown configuration key"):
        PlotConfig.from_mapping({"seeed": 1})


def test_real_plot_runs(tmp_path):
    path = shared_data("treels", "pine_plot.laz")
    result = process_plot(path, seed=0)
    dbh = np.asarray(result.trees["dbh_m"], float)
    assert len(result.trees) >= 3
    assert np.all((dbh[np.isfinite(dbh)] > 0.05) & (dbh[np.isfinite(dbh)] < 1.0))


def _write_small_plot(sim_plot, path: Path) -> Path:
    from macif.simulate import write_plot

    write_plot(sim_plot, path)
    return path


def test_cli_run_batch_with_a_corrupt_file(tmp_path, sim_plot):
    good = _write_small_plot(sim_plot, tmp_path / "good.laz")
    bad = tmp_path / "bad.laz"
    bad.write_bytes(b"LASF" + b"\x00" * 50)
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["run", str(good), str(bad), "-o", str(out), "--no-figures"])
    assert res.exit_code == 2, res.output
    assert "bad.laz" in res.output and "Traceback" not in res.output
    assert (out / "good" / "trees.csv").exists()
    assert not (out / "bad" / "trees.csv").exists()
    merged = (out / "trees.csv").read_text().splitlines()
    assert merged[0].startswith("source,tree_id") and len(merged) == 1 + 4
    # run again: the finished input is skipped, not redone
    res2 = CliRunner().invoke(cli, ["run", str(good), str(bad), "-o", str(out), "--no-figures"])
    assert "already done" in res2.output


def test_cli_run_no_trees_says_what_was_measured(tmp_path):
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 10, 20000), rng.uniform(0, 10, 20000), rng.normal(0, 0.01, 20000)]
    cloud = macif.PointCloud(ground)
    path = tmp_path / "bare.laz"
    macif.write_cloud(cloud, path)
    res = CliRunner().invoke(cli, ["run", str(path), "-o", str(tmp_path / "o"), "--no-figures"])
    assert res.exit_code == 2
    assert "bare.laz" in res.output and "Traceback" not in res.output


def test_cli_run_no_ground_and_geographic_inputs_fail_clearly(tmp_path):
    rng = np.random.default_rng(0)
    t, z = rng.uniform(0, 2 * np.pi, 20000), rng.uniform(2, 6, 20000)
    stem_only = np.c_[5e5 + 0.15 * np.cos(t), 4.5e6 + 0.15 * np.sin(t), 600 + z]
    macif.write_cloud(macif.PointCloud.from_xyz(stem_only), tmp_path / "noground.laz")
    wkt = 'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.0174532925199433]]'
    degrees = np.c_[-3.5 + rng.uniform(0, 3e-4, 20000), 40.6 + rng.uniform(0, 3e-4, 20000), 600 + z]
    macif.write_cloud(macif.PointCloud.from_xyz(degrees, crs_wkt=wkt), tmp_path / "geo.laz")
    res = CliRunner().invoke(
        cli, ["run", str(tmp_path / "noground.laz"), str(tmp_path / "geo.laz"), "-o", str(tmp_path / "o"),
              "--no-figures", "--workers", "1"],
    )
    assert res.exit_code == 2
    assert "noground.laz: no ground found" in res.output and "height above ground" in res.output
    assert "geo.laz: coordinates are in a geographic CRS" in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize(
    "settings",
    [
        {"method": "foo"},
        {"method": 3},
        {"seed": -1},
        {"seed": 1.5},
        {"seed": True},
        {"breast_height_m": "abc"},
        {"breast_height_m": float("nan")},
        {"breast_height_m": 0.0},
        {"stripe_m": 2.0},
        {"stripe_m": "0.7,2.7"},
        {"stripe_m": (0.7, 2.7, 3.0)},
        {"stripe_m": (2.7, 0.7)},
        {"stripe_m": (0.7, float("inf"))},
        {"stripe_m": (1.5, 2.7)},  # without the breast height
        {"stem_radius_m": -1.0},
        {"cloth_resolution_m": "0.5"},
        {"class_threshold_m": 0},
        {"max_height_m": None},
        {"height_field": 3},
        {"tree_id_field": ""},
    ],
)
def test_plot_config_is_checked_with_one_line(settings):
    with pytest.raises(macif.MacifError) as raised:
        PlotConfig(**settings)
    assert isinstance(raised.value, InvalidInputError) and "\n" not in str(raised.value)
    with pytest.raises(InvalidInputError):
        PlotConfig.from_mapping(settings)


def test_plot_config_normalises_its_settings():
    config = PlotConfig(method="MACiF", seed=np.int64(4), breast_height_m=1, stripe_m=[1, 2])
    assert (config.method, config.seed, config.breast_height_m, config.stripe_m) == ("macif", 4, 1.0, (1.0, 2.0))
    assert type(config.seed) is int and PlotConfig(method="hyper-rlts").method == "hyper_rlts"
    assert PlotConfig.from_mapping(config.to_dict()) == config
    with pytest.raises(InvalidInputError, match="table of key = value"):
        PlotConfig.from_mapping(["method"])  # type: ignore[arg-type]
