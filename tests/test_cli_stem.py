"""``macif stem`` through click's CliRunner."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from macif import io, simulate
from macif.cli import cli


@pytest.fixture(scope="module")
def stem_file(tmp_path_factory):
    st = simulate.simulate_stem(rng=5, height_m=2.5, dbh_m=0.28, points_per_m2=2500)
    path = tmp_path_factory.mktemp("data") / "stem.npy"
    np.save(path, st.xyz)
    return path, st


def test_json_has_contract_keys(stem_file):
    path, st = stem_file
    out = CliRunner().invoke(cli, ["stem", str(path), "--json", "--seed", "1"])
    assert out.exit_code == 0, out.output
    data = json.loads(out.output)
    for key in ("dbh_m", "dbh_status", "x_m", "y_m", "method", "seed", "version", "sections"):
        assert key in data
    assert data["seed"] == 1 and data["method"] == "macif"
    assert abs(data["dbh_m"] - st.dbh_m) < 0.01
    assert data["dbh_ci_low_m"] < data["dbh_m"] < data["dbh_ci_high_m"]
    assert {"z_m", "x_m", "y_m", "radius_m", "n_points", "status"} <= set(data["sections"][0])


def test_summary_and_outputs(stem_file, tmp_path):
    path, _ = stem_file
    out = CliRunner().invoke(cli, ["stem", str(path), "--method", "lsq", "-o", str(tmp_path / "o")])
    assert out.exit_code == 0, out.output
    assert "DBH" in out.output and "95 % interval" in out.output and "sections:" in out.output
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["sections.csv", "stem.json", "stem.png"]
    assert json.loads((tmp_path / "o" / "stem.json").read_text())["method"] == "lsq"
    assert (tmp_path / "o" / "sections.csv").read_text().startswith("z_m,x_m,y_m,radius_m")


@pytest.mark.parametrize("kind", ["missing", "corrupt"])
def test_bad_input_one_line_no_outputs(tmp_path, kind):
    path = tmp_path / "bad.laz"
    if kind == "corrupt":
        path.write_bytes(b"not a laz file at all")
    outdir = tmp_path / "out"
    out = CliRunner().invoke(cli, ["stem", str(path), "-o", str(outdir)])
    assert out.exit_code != 0
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("macif: error:")
    assert "Traceback" not in out.output
    assert not outdir.exists() or not any(outdir.iterdir())


def test_elevation_z_is_measured_from_the_lowest_points(stem_file, tmp_path):
    # a segmented tree from a plot: z is elevation; macif says how it took the heights
    path, st = stem_file
    high = tmp_path / "tree.npy"
    np.save(high, np.asarray(st.xyz) + np.array([0.0, 0.0, 612.0]))
    out = CliRunner().invoke(cli, ["stem", str(high), "--json"])
    assert out.exit_code == 0, out.output
    data = json.loads(out.output)
    assert data["heights_from"].startswith("lowest points")
    assert abs(data["dbh_m"] - st.dbh_m) < 0.01
    summary = CliRunner().invoke(cli, ["stem", str(high)])
    assert "heights from: lowest points" in summary.output
    # z already height above ground: used as it is
    plain = json.loads(CliRunner().invoke(cli, ["stem", str(path), "--json"]).output)
    assert plain["heights_from"] == "z"


def test_z0_field_names_the_height(tmp_path):
    st = simulate.simulate_stem(rng=6, height_m=2.5, dbh_m=0.3, points_per_m2=2500)
    cloud = io.PointCloud(
        np.asarray(st.xyz) + np.array([0.0, 0.0, 50.0]), attributes={"hgt": np.asarray(st.xyz)[:, 2]}
    )
    path = tmp_path / "tree.ply"
    io.write_cloud(cloud, path)
    out = CliRunner().invoke(cli, ["stem", str(path), "--json", "--z0-field", "hgt"])
    assert out.exit_code == 0, out.output
    data = json.loads(out.output)
    assert data["heights_from"] == "field hgt" and abs(data["dbh_m"] - st.dbh_m) < 0.01
    bad = CliRunner().invoke(cli, ["stem", str(path), "--z0-field", "nope"])
    assert bad.exit_code == 2 and "nope" in bad.output and len(bad.output.strip().splitlines()) == 1


def test_failed_stem_prints_no_profile_it_cannot_know(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "haze.npy"
    np.save(path, rng.uniform([-1, -1, 0], [1, 1, 3], size=(20000, 3)))
    out = CliRunner().invoke(cli, ["stem", str(path)])
    assert out.exit_code == 0, out.output
    assert "failed" in out.output and "taper, volume n/a" in out.output and "lean n/a" in out.output
    data = json.loads(CliRunner().invoke(cli, ["stem", str(path), "--json"]).output)
    assert data["dbh_m"] is None and data["dbh_quality"] == "none"
    assert data["taper_m_per_m"] is None and data["volume_m3"] is None


def test_first_run_says_it_compiles_the_kernels(stem_file, monkeypatch, tmp_path):
    # a package folder whose kernel module has no current numba cache index: the command says
    # it compiles; once an index is there it says nothing; a newer kernel source (an upgrade
    # over an old cache) makes it say so again
    import os
    import sys

    import macif

    fake = tmp_path / "macif"
    (fake / "__pycache__").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    kernel = fake / "_demo_kernel.py"
    kernel.write_text("from numba import njit\n\n\n@njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    monkeypatch.setattr(macif, "__file__", str(fake / "__init__.py"))
    calls = []
    monkeypatch.setattr("macif.batch.warm_up_plot", lambda config: calls.append(config))
    path, _ = stem_file
    out = CliRunner().invoke(cli, ["stem", str(path)])
    assert out.exit_code == 0, out.output
    assert "compiling its kernels once" in out.output and "kernels ready in" in out.output
    assert len(calls) == 1
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    index = fake / "__pycache__" / f"_demo_kernel.twice-4.{tag}.nbi"
    index.write_bytes(b"")
    again = CliRunner().invoke(cli, ["stem", str(path)])
    assert "compiling" not in again.output and len(calls) == 1
    stamp = index.stat().st_mtime
    os.utime(kernel, (stamp + 10, stamp + 10))
    upgraded = CliRunner().invoke(cli, ["stem", str(path)])
    assert "compiling its kernels once" in upgraded.output and len(calls) == 2


def test_the_warm_up_compiles_a_kernel_of_every_kernel_module(tmp_path):
    # from an empty cache (a copy of the package), the warm-up prepare_kernels runs must
    # leave the cache the check calls current, or every run would say it compiles
    import shutil
    import subprocess
    import sys

    import macif

    package = Path(macif.__file__).resolve().parent
    shutil.copytree(package, tmp_path / "macif", ignore=shutil.ignore_patterns("__pycache__"))
    script = (
        "from macif.batch import warm_up_plot; from macif.pipeline import PlotConfig; "
        "from macif.cli._common import kernel_cache_is_current as current; "
        "before = current(); warm_up_plot(PlotConfig()); print(before, current())"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    env.pop("NUMBA_CACHE_DIR", None)
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "True"]


def test_a_stem_in_a_geographic_crs_is_refused(tmp_path):
    """``macif stem`` and ``fit_stem`` refuse a cloud whose CRS says degrees, as ``macif run``
    does (they measured it: a 'DBH' of a cloud 1 km wide in metres)."""
    import macif

    rng = np.random.default_rng(0)
    t, z = rng.uniform(0, 2 * np.pi, 5000), rng.uniform(0.5, 2.5, 5000)
    wkt = 'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.0174532925199433]]'
    degrees = np.c_[-3.5 + 1.5e-6 * np.cos(t), 40.6 + 1.5e-6 * np.sin(t), z]
    cloud = macif.PointCloud.from_xyz(degrees, crs_wkt=wkt)
    with pytest.raises(macif.InvalidInputError, match="geographic CRS"):
        macif.fit_stem(cloud)
    macif.write_cloud(cloud, tmp_path / "geo.laz")
    res = CliRunner().invoke(cli, ["stem", str(tmp_path / "geo.laz")])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"macif: error: {tmp_path / 'geo.laz'}: coordinates are in a geographic CRS (degrees); "
        "reproject the cloud to a projected metric CRS (e.g. UTM) first"
    ]


def test_elevation_heights_come_from_the_ground_at_the_stem(tmp_path):
    """A tapered stem on a 30 % slope, z as elevation: breast height is measured above the
    cloud's ground at the stem (its DTM), not above the cloud's lowest corner 0.9 m below (38.4
    cm) nor the lowest points beside the stem, downhill (36.5 cm)."""
    import macif

    rng = np.random.default_rng(0)
    h = rng.uniform(0.0, 4.0, 40000)
    t = rng.uniform(0, 2 * np.pi, h.size)
    r = 0.20 - 0.02 * h  # 34.8 cm at 1.3 m above its ground, 38.4 cm at 0.4 m
    stem = np.c_[r * np.cos(t), r * np.sin(t), 600.0 + h]
    gx, gy = rng.uniform(-3, 3, (2, 30000))
    ground = np.c_[gx, gy, 600.0 + 0.3 * gx]  # the stem's ground at z 600, the corner at 599.1
    xyz = np.r_[stem, ground] + [5e5, 4.5e6, 0.0]
    macif.write_cloud(macif.PointCloud.from_xyz(xyz), tmp_path / "slope.laz")
    res = CliRunner().invoke(cli, ["stem", str(tmp_path / "slope.laz"), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["dbh_m"] == pytest.approx(0.348, abs=0.005)
    assert out["heights_from"].startswith("the cloud's ground (cloth filter and DTM")
    assert "note" not in out  # one tree: nothing to say about plots
