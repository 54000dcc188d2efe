"""write_outputs: every file is written, listed in run.json, and complete; failures surface."""

from __future__ import annotations

import json
import os
import sys
import threading

import laspy
import numpy as np
import pytest

import macif.outputs
from macif.outputs import RING_POINTS, TreeCloudWriter, write_outputs
from macif.parallel import ProcessMap
from macif.pipeline import PlotConfig, process_plot


@pytest.fixture(scope="module")
def result(small_plot):
    return process_plot(small_plot, config=PlotConfig(method="lsq"))


def _files(folder):
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def test_every_file_is_listed_in_run_json_and_complete(result, tmp_path):
    written = write_outputs(result, tmp_path)
    record = json.loads((tmp_path / "run.json").read_text())
    assert list(record["outputs"]) == list(written)
    assert _files(tmp_path) == set(record["outputs"].values())  # nothing else, no temporary files
    assert list(written)[:2] == ["trees_csv", "sections_csv"] and list(written)[-1] == "run_json"
    name = result.cloud.name
    assert written["trees_laz"].name == f"{name}_trees.laz"
    trees_laz = laspy.read(written["trees_laz"])
    assert len(trees_laz.points) == len(result.cloud)
    np.testing.assert_array_equal(trees_laz["treeID"], result.tree_id)
    np.testing.assert_allclose(trees_laz["HeightAboveGround"], result.height_above_ground_m, atol=1e-4)
    circles = laspy.read(written["circles_laz"])
    radius = np.asarray(result.sections["radius_m"], dtype=float)
    assert len(circles.points) == RING_POINTS * int((np.isfinite(radius) & (radius > 0)).sum())
    figures = [k for k in written if k.startswith("fig_")]
    assert figures == ["fig_plot_map", "fig_dbh_histogram", "fig_height_curve", "fig_profiles_1"]
    for key in figures:  # the report's own checks: tests/test_report.py
        assert written[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figures_drawn_by_a_worker_give_the_same_files(result, tmp_path):
    here = write_outputs(result, tmp_path / "here")
    with ProcessMap(2) as pool:
        there = write_outputs(result, tmp_path / "pool", executor=pool)
    assert list(there) == list(here)
    for kind, path in here.items():
        if kind != "gpkg":  # a GeoPackage records when it was written
            assert there[kind].read_bytes() == path.read_bytes(), kind


def test_a_figure_failing_in_a_worker_is_raised_and_leaves_no_run_json(result, tmp_path):
    (tmp_path / "figures").write_text("a file where the folder should be")
    with ProcessMap(2) as pool, pytest.raises(OSError):
        write_outputs(result, tmp_path, executor=pool)
    assert not (tmp_path / "run.json").exists() and not (tmp_path / "report.html").exists()
    assert (tmp_path / "trees.csv").exists()  # written here meanwhile


def test_no_figures_means_no_figures_and_no_report(result, tmp_path):
    written = write_outputs(result, tmp_path, figures=False)
    assert not any(k.startswith("fig_") or k == "report" for k in written)
    assert not (tmp_path / "figures").exists() and not (tmp_path / "report.html").exists()
    assert (tmp_path / f"{result.cloud.name}_trees.laz").exists()


def test_a_failing_cloud_is_raised_and_leaves_no_run_json(result, tmp_path, monkeypatch):
    def disk_full(*args):
        raise OSError("no space left on device")

    monkeypatch.setattr(macif.outputs, "write_tree_cloud", disk_full)
    with pytest.raises(OSError, match="no space"):
        write_outputs(result, tmp_path)
    assert not (tmp_path / "run.json").exists()
    assert not list(tmp_path.rglob(".*part*"))


def test_the_tree_cloud_written_during_the_fits_is_the_same_file(small_plot, result, tmp_path):
    write_outputs(result, tmp_path / "after", figures=False)
    with TreeCloudWriter(tmp_path / "early") as early:
        again = process_plot(small_plot, config=PlotConfig(method="lsq"), segmented=early)
        write_outputs(again, tmp_path / "early", figures=False, tree_cloud=early)
    name = f"{result.cloud.name}_trees.laz"
    assert (tmp_path / "early" / name).read_bytes() == (tmp_path / "after" / name).read_bytes()
    assert _files(tmp_path / "early") == _files(tmp_path / "after")  # nothing staged is left


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads have a niceness on Linux")
def test_the_tree_cloud_is_written_on_a_niced_thread(result, tmp_path, monkeypatch):
    """The early tree cloud yields the cores to the stem fits (BACKGROUND_NICENESS)."""
    from macif.parallel import BACKGROUND_NICENESS

    seen = []

    def write(cloud, tree_id, hag, path):
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        macif.outputs.write_cloud(cloud, path)

    monkeypatch.setattr(macif.outputs, "_write_tree_cloud", write)
    with TreeCloudWriter(tmp_path) as early:
        early(result.cloud, result.tree_id, result.height_above_ground_m)
        assert early.finish(tmp_path / "trees.laz")
    assert seen == [min(os.getpriority(os.PRIO_PROCESS, 0) + BACKGROUND_NICENESS, 19)]
    assert os.getpriority(os.PRIO_PROCESS, 0) < seen[0]  # the calling thread is not niced

def test_a_run_that_fails_after_the_trees_are_found_leaves_no_staged_cloud(small_plot, tmp_path):
    with pytest.raises(RuntimeError, match="stopped"), TreeCloudWriter(tmp_path) as early:
        process_plot(small_plot, config=PlotConfig(method="lsq"), segmented=early)
        raise RuntimeError("stopped before the outputs")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "crs",
    [
        "EPSG:25830",
        "urn:ogc:def:crs:EPSG::25830",
        'PROJCS["ETRS89 / UTM zone 30N",GEOGCS["ETRS89",AUTHORITY["EPSG","4258"]],'
        'AUTHORITY["EPSG","25830"]]',
    ],
)
def test_geojson_names_the_epsg_code_of_a_code_or_a_wkt(tmp_path, crs):
    from macif.outputs import write_geojson
    from macif.table import Table

    trees = Table.from_rows([{"tree_id": 1, "x_m": 1.0, "y_m": 2.0, "dbh_m": 0.3}])
    write_geojson(trees, tmp_path / "t.geojson", crs_wkt=crs)
    doc = json.loads((tmp_path / "t.geojson").read_text())
    assert doc["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::25830"
