"""Synthetic stems, the paper's branches, plots, datasets and ``macif simulate``."""

from __future__ import annotations

import math

import laspy
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from macif import fit_circle
from macif.errors import InvalidInputError
from macif.io import read_cloud
from macif.simulate import (
    LABEL_BRANCH,
    LABEL_CLUTTER,
    LABEL_GROUND,
    LABEL_OUTLIER,
    LABEL_STEM,
    add_branches,
    paper_datasets,
    simulate_plot,
    simulate_stem,
    with_branches,
    with_conifer_crown,
    write_plot,
    write_plot_streamed,
)

SMALL = {"height_m": 3.0, "points_per_m2": 3000.0}


@pytest.fixture(scope="module")
def small_plot():
    return simulate_plot(rng=3, size_m=(12.0, 12.0), n_trees=5, preset="uav", min_spacing_m=2.0)


def test_stem_is_deterministic_and_seed_dependent():
    a = simulate_stem(rng=7, lean_deg=3, sweep_m=0.02, outlier_fraction=0.1, **SMALL)
    b = simulate_stem(rng=7, lean_deg=3, sweep_m=0.02, outlier_fraction=0.1, **SMALL)
    c = simulate_stem(rng=8, lean_deg=3, sweep_m=0.02, outlier_fraction=0.1, **SMALL)
    assert_array_equal(a.xyz, b.xyz)
    assert_array_equal(a.labels, b.labels)
    assert a.xyz.shape != c.xyz.shape or not np.array_equal(a.xyz, c.xyz)
    assert not a.xyz.flags.writeable


def test_truth_grid_and_dbh_include_butt_swell():
    stem = simulate_stem(rng=0, butt_swell=0.3, **SMALL)
    z = stem.truth["z_m"]
    assert_allclose(np.diff(z), 0.035, atol=1e-12)
    assert np.isclose(z, 1.3).sum() == 1
    assert stem.dbh_m == pytest.approx(0.30, rel=1e-9)
    assert stem.truth["diameter_m"][0] > stem.dbh_m  # swollen butt
    assert_allclose(stem.truth["radius_m"], stem.truth["diameter_m"] / 2)


def test_truth_circular_sections_are_twice_the_radius():
    # no swell, no taper: every section is the 0.3 m circle
    stem = simulate_stem(rng=0, butt_swell=0.0, taper_m_per_m=0.0, **SMALL)
    assert_allclose(stem.truth["diameter_m"], 0.30, rtol=1e-5)


def test_truth_ellipse_is_perimeter_over_pi():
    stem = simulate_stem(
        rng=0,
        butt_swell=0.0,
        taper_m_per_m=0.0,
        ellipticity=0.3,
        noise_m=0.0,
        height_m=1.4,
        z_min_m=1.2,
        points_per_m2=200_000.0,
    )
    d = stem.truth["diameter_m"]
    assert_allclose(d, 0.30, rtol=1e-5)  # scaled so the tape DBH is dbh_m
    # semi-axes measured on the (noise-free) points, then Ramanujan's perimeter
    r = np.hypot(*(stem.xyz[:, :2] - [stem.x_m, stem.y_m]).T)
    a, b = r.max(), r.min()
    assert b / a == pytest.approx(0.7, abs=1e-3)
    assert _ramanujan(a, b) / math.pi == pytest.approx(stem.dbh_m, rel=1e-3)
    assert stem.dbh_m < 2 * a  # a tape is shorter than the major-axis circle


def _ramanujan(a: float, b: float) -> float:
    h = ((a - b) / (a + b)) ** 2
    return math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))


def test_ridged_truth_is_the_convex_hull_tape():
    smooth = simulate_stem(rng=0, butt_swell=0.0, taper_m_per_m=0.0, **SMALL)
    ridged = simulate_stem(
        rng=0, butt_swell=0.0, taper_m_per_m=0.0, bark_ridges=16, ridge_depth_m=0.01, **SMALL
    )
    assert ridged.dbh_m == pytest.approx(0.30, rel=1e-9)
    # the tape spans the crests, so points (valleys included) lie mostly inside the tape circle
    r = np.hypot(*(ridged.xyz[:, :2] - [ridged.x_m, ridged.y_m]).T)
    assert np.median(r) < 0.15 - 0.003
    assert len(ridged.xyz) != len(smooth.xyz)


def test_clean_cylinder_fit_recovers_truth():
    stem = simulate_stem(
        rng=1,
        noise_m=0.002,
        butt_swell=0.0,
        lean_deg=4,
        lean_azimuth_deg=30,
        x_m=2.0,
        y_m=-1.0,
        **SMALL,
    )
    sec = np.abs(stem.xyz[:, 2] - 1.3) < 0.035
    fit = fit_circle(stem.xyz[sec, :2], "hyper")
    n = int(sec.sum())
    assert fit.diameter_m == pytest.approx(stem.dbh_m, abs=4 * 0.002 / math.sqrt(n) + 1e-4)
    assert math.hypot(fit.x_m - stem.x_m, fit.y_m - stem.y_m) < 1e-3
    # the lean moved the centre at 1.3 m by 1.3 tan(4 deg) towards 30 deg
    shift = 1.3 * math.tan(math.radians(4))
    assert_allclose(
        [stem.x_m, stem.y_m],
        [2 + shift * math.cos(math.radians(30)), -1 + shift * math.sin(math.radians(30))],
        atol=1e-9,
    )


def test_occlusion_views_outliers_clutter_fork():
    full = simulate_stem(rng=2, **SMALL)
    one = simulate_stem(rng=2, n_views=1, **SMALL)
    sector = simulate_stem(rng=2, occluded_sector_deg=180, **SMALL)
    assert 0.25 < len(one.xyz) / len(full.xyz) < 0.42  # a 120-degree view
    assert 0.4 < len(sector.xyz) / len(full.xyz) < 0.6
    noisy = simulate_stem(rng=2, outlier_fraction=0.2, clutter_points=500, **SMALL)
    n_stem = int((noisy.labels == 0).sum())
    assert (noisy.labels == LABEL_OUTLIER).sum() == round(0.2 * n_stem)
    assert (noisy.labels == 2).sum() == 500
    fork = simulate_stem(rng=2, height_m=4.0, fork_height_m=2.5, points_per_m2=2000.0)
    assert fork.truth["z_m"].max() <= 2.5
    top = fork.xyz[fork.xyz[:, 2] > 3.8, :2]
    assert np.ptp(top, axis=0).max() > 0.5  # two leaders apart


def test_invalid_stem_arguments():
    with pytest.raises(InvalidInputError):
        simulate_stem(n_views=3)
    with pytest.raises(InvalidInputError):
        simulate_stem(dbh_m=-0.1)


def _distance_to_segments(xyz, branches):
    out = np.empty(len(xyz))
    at = 0
    for row in branches.rows():
        az, el = math.radians(row["azimuth_deg"]), math.radians(row["elevation_deg"])
        u = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        p = xyz[at : at + row["n_points"]] - [row["x0_m"], row["y0_m"], row["z_m"]]
        t = p @ u
        assert (t >= 0).all()
        assert (t <= row["length_m"] + 1e-12).all()
        out[at : at + row["n_points"]] = np.linalg.norm(p - t[:, None] * u, axis=1)
        at += row["n_points"]
    return out


def test_add_branches_follows_the_paper():
    stem = simulate_stem(rng=4, **SMALL)
    original = stem.xyz.copy()
    for seed in range(4):
        b = add_branches(stem.xyz, rng=seed)
        assert_array_equal(stem.xyz, original)
        n = len(stem.xyz)
        assert 1 <= len(b.branches) <= 6
        assert b.branches["z_m"][0] == 1.3
        assert 1.9 - 1 / n <= b.size_ratio <= 5.5 + 1 / n
        assert len(b.xyz) == n + b.branches["n_points"].sum() == int(b.is_branch.sum()) + n
        assert_array_equal(b.xyz[:n], stem.xyz)
        lengths = b.branches["length_m"]
        assert ((lengths >= 0.15) & (lengths <= 1.0)).all()
        # points split in proportion to length
        assert_allclose(
            b.branches["n_points"] / b.branches["n_points"].sum(),
            lengths / lengths.sum(),
            atol=2 / b.is_branch.sum(),
        )
        d = _distance_to_segments(b.xyz[b.is_branch], b.branches)
        assert d.max() <= 0.02 + 1e-12
        # branches start on the stem surface at 1.3 m
        start = [b.branches["x0_m"][0], b.branches["y0_m"][0]]
        assert math.hypot(start[0] - stem.x_m, start[1] - stem.y_m) == pytest.approx(
            0.15, abs=0.003
        )
    same = add_branches(stem.xyz, rng=11)
    assert_array_equal(same.xyz, add_branches(stem.xyz, rng=11).xyz)


def test_branches_start_on_the_stem_even_where_its_sections_are_near_straight_arcs():
    """A sparse section seen from one side fits a near-straight arc; a branch started on that
    circle began hundreds of metres from its tree (the UAV plot of seed 2)."""
    for stem_seed in range(6):
        rng = np.random.default_rng(stem_seed)
        z = rng.uniform(0.0, 3.0, 600)
        angle = rng.uniform(-0.3, 0.3, 600)  # a sliver of bark, 2 cm of noise across it
        stem = np.c_[0.15 * np.cos(angle), 0.15 * np.sin(angle), z]
        stem[:, :2] += rng.normal(0, 0.02, (600, 2))
        b = add_branches(stem, rng=stem_seed, n_branches=3)
        assert np.abs(b.xyz[:, :2]).max() < 2.0  # branches of 1 m at most, near the stem


def test_with_branches_keeps_truth_and_labels():
    stem = simulate_stem(rng=5, **SMALL)
    branched = with_branches(stem, rng=0, n_branches=2, size_ratio=2.0)
    assert branched.truth is stem.truth
    assert (branched.labels == LABEL_BRANCH).sum() == len(branched.xyz) - len(stem.xyz)
    assert len(branched.xyz) == pytest.approx(2 * len(stem.xyz), abs=1)


def test_plot_truth_lies_on_stems(small_plot):
    plot = small_plot
    truth = plot.truth
    assert len(truth) == 5
    assert plot.cloud.offset[0] > 4.9e5 and plot.cloud.offset[1] > 4.49e6
    assert plot.cloud.offset[2] == 0
    assert "UTM zone 30N" in plot.cloud.crs_wkt and "25830" in plot.cloud.crs_wkt
    assert set(plot.cloud.attributes) == {"sim_label"}
    # from_xyz's local frame: the offset is the floor of the file minimum
    file_xy = plot.cloud.xyz[:, :2] + plot.cloud.offset[:2]
    assert_allclose(plot.cloud.offset[:2], np.floor(file_xy.min(axis=0)))
    xyz_file = plot.cloud.xyz + plot.cloud.offset
    stem_pts = xyz_file[plot.cloud.attributes["sim_label"] == 0]
    hag = stem_pts[:, 2] - plot.ground_height(stem_pts[:, 0], stem_pts[:, 1])
    band = stem_pts[np.abs(hag - 1.3) < 0.05]
    for row in truth.rows():
        d = np.hypot(band[:, 0] - row["x_m"], band[:, 1] - row["y_m"])
        near = d[d < row["dbh_m"]]
        assert len(near) > 20
        assert np.median(near) == pytest.approx(row["dbh_m"] / 2, abs=0.03)
    assert (truth["lean_deg"] <= 5).all() and (truth["height_m"] > 1.3).all()
    positions = np.c_[truth["x_m"], truth["y_m"]]
    gaps = np.hypot(*(positions[:, None] - positions[None]).transpose(2, 0, 1))
    assert (
        gaps[~np.eye(5, dtype=bool)].min() > 2.0 - 0.2
    )  # min spacing (at the base; lean <= 5 deg)


def test_plot_ground_points_follow_ground_height(small_plot):
    xyz_file = small_plot.cloud.xyz + small_plot.cloud.offset
    ground = xyz_file[small_plot.cloud.attributes["sim_label"] == 4]
    residual = ground[:, 2] - small_plot.ground_height(ground[:, 0], ground[:, 1])
    assert abs(np.median(residual)) < 0.01
    assert residual.std() == pytest.approx(0.03, rel=0.2)


def test_plot_is_deterministic():
    kwargs = {"size_m": (8.0, 8.0), "n_trees": 2, "preset": "uav", "crowns": False}
    a, b = simulate_plot(rng=1, **kwargs), simulate_plot(rng=1, **kwargs)
    assert_array_equal(a.cloud.xyz, b.cloud.xyz)
    assert a.truth.rows() == b.truth.rows()
    with pytest.raises(InvalidInputError):
        simulate_plot(rng=1, size_m=(4.0, 4.0), n_trees=30)


def test_write_plot_round_trip(small_plot, tmp_path):
    cloud_path, truth_path = write_plot(small_plot, tmp_path / "plot.laz")
    assert truth_path.name == "plot_truth.csv"
    las = laspy.read(cloud_path)
    assert len(las.points) == len(small_plot.cloud)
    assert las.header.version.minor == 4 and las.header.point_format.id == 6
    assert_allclose(las.header.scales, 0.001)
    wkts = [
        v.string for v in las.header.vlrs if isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr)
    ]
    assert wkts == [small_plot.cloud.crs_wkt]
    xyz = np.c_[las.x, las.y, las.z]
    assert_allclose(xyz, small_plot.cloud.xyz + small_plot.cloud.offset, atol=0.0006)
    lines = truth_path.read_text().splitlines()
    assert lines[0].startswith("tree_id,x_m,y_m,dbh_m,height_m")
    assert len(lines) == 6
    assert float(lines[1].split(",")[1]) == pytest.approx(small_plot.truth["x_m"][0], abs=1e-5)


def test_paper_datasets_share_truth():
    data = paper_datasets(n_stems=2, seed=1)
    assert set(data) == {
        "original",
        "branches",
        "noise",
        "occlusion",
        "outliers",
        "uav",
        "conifer",
    }
    for items in data.values():
        assert [s.name.split("_")[1] for s in items] == ["1", "2"]
    for i in range(2):
        dbh = data["original"][i].dbh_m
        assert 0.2 <= dbh <= 0.45
        for kind, items in data.items():
            assert items[i].dbh_m == pytest.approx(dbh, rel=1e-12), kind
            assert items[i].name == f"{kind}_{i + 1}"
    orig, branched = data["original"][0], data["branches"][0]
    assert 1.9 <= len(branched.xyz) / len(orig.xyz) <= 5.5
    assert len(data["occlusion"][0].xyz) < len(orig.xyz)
    assert (data["outliers"][0].labels == LABEL_OUTLIER).mean() > 0.08
    again = paper_datasets(n_stems=2, seed=1, kinds=("uav",))
    assert_array_equal(again["uav"][1].xyz, data["uav"][1].xyz)


def test_cli_simulate(tmp_path):
    from click.testing import CliRunner

    from macif.cli import cli

    runner = CliRunner()
    out = tmp_path / "stem.laz"
    result = runner.invoke(
        cli,
        [
            "simulate",
            "stem",
            "-o",
            str(out),
            "--seed",
            "3",
            "--branches",
            "--height",
            "3",
            "--dbh",
            "0.25",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "stem.laz" in result.output and "stem_truth.csv" in result.output
    las = laspy.read(out)
    assert (np.asarray(las["sim_label"]) == LABEL_BRANCH).any()
    rows = [line.split(",") for line in (tmp_path / "stem_truth.csv").read_text().splitlines()]
    assert rows[0] == ["z_m", "x_m", "y_m", "diameter_m", "radius_m"]
    assert [float(r[3]) for r in rows[1:] if float(r[0]) == 1.3] == [pytest.approx(0.25)]
    result = runner.invoke(
        cli,
        [
            "simulate",
            "plot",
            "-o",
            str(tmp_path / "p.laz"),
            "--preset",
            "uav",
            "--size",
            "10",
            "--trees",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "p_truth.csv").read_text().count("\n") == 4
    bad = runner.invoke(
        cli, ["simulate", "plot", "-o", str(tmp_path / "q.laz"), "--size", "4", "--trees", "40"]
    )
    assert bad.exit_code == 2 and "could place only" in bad.output


@pytest.fixture(scope="module")
def conifer_stem():
    return simulate_stem(rng=12, height_m=5.0, dbh_m=0.25, points_per_m2=3000.0, lean_deg=3.0)


def _breast_height_slice(xyz):
    return np.abs(xyz[:, 2] - 1.3) <= 0.035


def _stem_span_deg(tree):
    """Azimuth range (degrees) covered by the stem points at 1.3 m, around the true centre."""
    sel = (tree.labels == LABEL_STEM) & _breast_height_slice(tree.xyz)
    rel = tree.xyz[sel, :2] - [tree.x_m, tree.y_m]
    theta = np.sort(np.degrees(np.arctan2(rel[:, 1], rel[:, 0])))
    return 360.0 - np.diff(np.r_[theta, theta[0] + 360.0]).max()


@pytest.mark.parametrize("one_sided", [True, False])
def test_conifer_crown_keeps_the_stem_and_hides_it(conifer_stem, one_sided):
    stem = conifer_stem
    original = stem.xyz.copy(), stem.labels.copy()
    for seed in range(3):
        tree = with_conifer_crown(stem, rng=seed, one_sided=one_sided)
        assert tree.truth is stem.truth and tree.name == stem.name
        assert tree.dbh_m == stem.dbh_m
        assert not tree.xyz.flags.writeable and not tree.labels.flags.writeable
        # the visible stem points come first, unchanged: a subset of the original ones
        n = int((tree.labels == LABEL_STEM).sum())
        assert (tree.labels[:n] == LABEL_STEM).all()
        assert set(map(tuple, tree.xyz[:n])) <= set(map(tuple, stem.xyz))
        assert n < len(stem.xyz)
        assert {LABEL_BRANCH, LABEL_CLUTTER} <= set(np.unique(tree.labels).tolist())
        # no branch or needle inside the stem
        other = tree.xyz[n:]
        z, r = stem.truth["z_m"], stem.truth["radius_m"]
        low = other[other[:, 2] < z[-1]]
        centre = np.c_[
            np.interp(low[:, 2], z, stem.truth["x_m"]), np.interp(low[:, 2], z, stem.truth["y_m"])
        ]
        assert (np.hypot(*(low[:, :2] - centre).T) >= np.interp(low[:, 2], z, r) - 1e-9).all()
        # the stem holds 7-30 % of the breast-height slice, as recorded
        in_slice = _breast_height_slice(tree.xyz)
        share = (tree.labels[in_slice] == LABEL_STEM).mean()
        assert 0.07 <= share <= 0.30
        assert tree.params["stem_share_breast_height"] == pytest.approx(share)
        assert tree.params["one_sided"] is one_sided
        span = _stem_span_deg(tree)
        if one_sided:
            assert 150.0 <= span <= 200.0
        else:
            assert span > 250.0
    assert_array_equal(stem.xyz, original[0])
    assert_array_equal(stem.labels, original[1])


def test_conifer_crown_geometry_and_determinism(conifer_stem):
    a = with_conifer_crown(conifer_stem, rng=5)
    b = with_conifer_crown(conifer_stem, rng=5)
    assert_array_equal(a.xyz, b.xyz)
    assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(a.xyz[-100:], with_conifer_crown(conifer_stem, rng=6).xyz[-100:])
    p = a.params
    assert 0.3 <= p["first_whorl_height_m"] <= 1.0
    assert 4 * p["n_whorls"] <= p["n_branches"] <= 10 * p["n_whorls"]
    assert p["n_stubs"] >= 3 and p["crown_seed"] == 5
    assert p["dbh_m"] == conifer_stem.params["dbh_m"]  # the stem's own parameters are kept
    branches = a.xyz[a.labels == LABEL_BRANCH]
    reach = np.hypot(*(branches[:, :2] - [a.x_m, a.y_m]).T)
    assert 0.5 < reach.max() < 1.6  # up to 1.5 m long
    assert branches[:, 2].min() < p["first_whorl_height_m"]  # dead stubs below the crown
    drawn = {with_conifer_crown(conifer_stem, rng=s).params["one_sided"] for s in range(8)}
    assert drawn == {True, False}
    with pytest.raises(InvalidInputError):
        with_conifer_crown(conifer_stem, rng=0, first_whorl_m=(4.0, 6.0))


def test_paper_datasets_conifer_half_one_sided():
    data = paper_datasets(n_stems=4, seed=2, kinds=("original", "conifer"))
    flags = [s.params["one_sided"] for s in data["conifer"]]
    assert sum(flags) == 2
    assert flags == [
        s.params["one_sided"]
        for s in paper_datasets(n_stems=4, seed=2, kinds=("conifer",))["conifer"]
    ]
    for orig, tree in zip(data["original"], data["conifer"]):
        assert tree.truth is orig.truth and tree.params["kind"] == "conifer"
        assert 0.07 <= tree.params["stem_share_breast_height"] <= 0.30


def test_plot_preset_conifer():
    plot = simulate_plot(rng=4, size_m=(8.0, 8.0), n_trees=2, preset="conifer")
    labels = plot.cloud.attributes["sim_label"]
    assert {LABEL_STEM, LABEL_BRANCH, LABEL_CLUTTER, LABEL_GROUND} <= set(
        np.unique(labels).tolist()
    )
    assert not (labels == 5).any()  # no ellipsoid crown
    truth = plot.truth
    assert len(truth) == 2 and truth["has_branches"].all()
    assert int(np.sum(truth["occluded"])) == 1  # half the trees seen by a single scan
    assert ((truth["crown_base_m"] >= 0.3) & (truth["crown_base_m"] <= 1.0)).all()
    # the stems reach the tree tops
    xyz_file = plot.cloud.xyz + plot.cloud.offset
    stem = xyz_file[labels == LABEL_STEM]
    hag = stem[:, 2] - plot.ground_height(stem[:, 0], stem[:, 1])
    assert hag.max() > 0.9 * truth["height_m"].min()


def test_streamed_plot_is_the_written_plot(tmp_path):
    # the same points, labels, order and truth as write_plot(simulate_plot(...)), chunk by chunk
    kwargs = {"rng": 5, "size_m": (10.0, 8.0), "n_trees": 3, "crowns": False}
    whole = write_plot(simulate_plot(**kwargs), tmp_path / "whole.laz")
    streamed = write_plot_streamed(tmp_path / "streamed.laz", chunk_points=5000, **kwargs)
    a, b = read_cloud(whole[0]), read_cloud(streamed[0])
    assert len(a) == len(b) > 5000
    assert_allclose(b.xyz, a.xyz, rtol=0, atol=1e-9)  # other LAS offsets, the same millimetres
    assert_array_equal(b.attributes["sim_label"], a.attributes["sim_label"])
    assert b.crs_wkt == a.crs_wkt
    assert streamed[1].read_text() == whole[1].read_text()
    with pytest.raises(InvalidInputError):
        write_plot_streamed(tmp_path / "plot.ply", **kwargs)
    with pytest.raises(TypeError):
        write_plot_streamed(tmp_path / "plot.laz", n_tree=3)
