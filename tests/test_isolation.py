"""Stem isolation and the evidence behind a DBH (branchy conifers, slices, plot frames)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from macif import fit_stem
from macif.isolation import isolate_stem, voxel_centroids
from macif.simulate import simulate_stem, with_conifer_crown
from macif.stem import breast_height_estimate


@pytest.fixture(scope="module")
def clean():
    return simulate_stem(rng=3, dbh_m=0.25, height_m=4.0, points_per_m2=3000)


@pytest.fixture(scope="module", params=[True, False], ids=["one_sided", "multi_scan"])
def conifer(request, clean):
    return with_conifer_crown(clean, rng=4, one_sided=request.param)


def test_isolation_finds_the_stem_inside_the_crown(conifer):
    # the stem holds 7-30 % of the 1.3 m slice; the isolated circle is still the stem's
    assert 0.07 <= conifer.params["stem_share_breast_height"] <= 0.3
    iso = isolate_stem(np.asarray(conifer.xyz))
    assert iso.found, iso.message
    x, y, r = (float(v[0]) for v in iso.circle_at(np.array([1.3])))
    assert math.hypot(x - conifer.x_m, y - conifer.y_m) < 0.01
    assert abs(2 * r - conifer.dbh_m) < 0.1 * conifer.dbh_m
    kept = iso.keep(np.asarray(conifer.xyz))
    stem = conifer.labels == 0
    assert kept[stem].mean() > 0.95  # the stem's own points survive
    assert kept[~stem].mean() < 0.2  # most of the crown does not


def test_fit_stem_measures_a_conifer_and_records_the_isolation(conifer):
    xyz = np.array(conifer.xyz)
    before = xyz.copy()
    res = fit_stem(xyz, seed=0)
    np.testing.assert_array_equal(xyz, before)  # never mutates the caller's array
    assert abs(res.dbh_m - conifer.dbh_m) < 0.01
    assert res.dbh_status == "measured"
    assert res.dbh_quality in ("good", "one_sided")
    summary = res.to_dict()["isolation"]
    assert summary["used"] and summary["found"]
    assert abs(2 * summary["radius_m"] - conifer.dbh_m) < 0.1 * conifer.dbh_m
    assert res.params["isolate"] == "auto"


def test_isolation_is_frame_independent(conifer):
    # a cloud in a plot's frame (UTM-sized x/y) isolates the same stem, shifted
    shift = np.array([500000.0, 4500000.0, 0.0])
    local = isolate_stem(np.asarray(conifer.xyz))
    utm = isolate_stem(np.asarray(conifer.xyz) + shift)
    assert utm.found
    a = np.array([v[0] for v in local.circle_at(np.array([1.3]))])
    b = np.array([v[0] for v in utm.circle_at(np.array([1.3]))]) - shift
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_isolation_of_a_slice_and_of_a_stem_without_crown(clean):
    xyz = np.asarray(clean.xyz)
    piece = xyz[np.abs(xyz[:, 2] - 1.3) <= 0.2]
    for cloud in (xyz, piece):
        iso = isolate_stem(cloud)
        assert iso.found
        r = float(iso.circle_at(np.array([1.3]))[2][0])
        assert abs(2 * r - clean.dbh_m) < 0.02
    assert fit_stem(piece, seed=0).dbh_status == "measured"


def test_no_stem_is_not_invented():
    rng = np.random.default_rng(0)
    haze = rng.uniform([-1, -1, 0], [1, 1, 3], size=(20000, 3))  # needles without a stem
    iso = isolate_stem(haze)
    assert not iso.found and iso.message
    assert iso.keep(haze).all()
    res = fit_stem(haze, seed=0)
    assert res.dbh_status == "failed" and math.isnan(res.dbh_m)
    # a failed stem reports no profile it cannot know
    assert math.isnan(res.taper_m_per_m) and math.isnan(res.volume_m3) and math.isnan(res.lean_deg)
    assert res.dbh_quality == "none" and res.message


def test_too_few_points_to_isolate():
    iso = isolate_stem(np.random.default_rng(0).normal(size=(20, 3)))
    assert not iso.found and "too few" in iso.message


def test_voxel_centroids():
    pts = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.5, 0.5, 0.5]])
    cen = voxel_centroids(pts, 0.015)
    assert len(cen) == 2
    np.testing.assert_allclose(sorted(cen[:, 0]), [0.002, 0.5])


# ------------------------------------------------------------------ the DBH rule


def _profile(radii, coverage=0.9):
    z = 1.3 + 0.035 * np.arange(-10, 11)
    circles = np.c_[np.zeros_like(z), np.zeros_like(z), np.asarray(radii, dtype=float)]
    good = np.isfinite(circles[:, 2])
    status = np.where(good, "accepted", "failed")
    return z, circles, status, good, np.full(len(z), coverage), 10


def test_dbh_rule_measures_a_consistent_profile():
    dbh = breast_height_estimate(*_profile(np.full(21, 0.15)))
    assert dbh.status == "measured" and dbh.quality == "good"
    assert dbh.dbh_m == pytest.approx(0.30) and dbh.unchecked_dbh_m == pytest.approx(0.30)


def test_dbh_rule_grades_one_sided_and_low_support():
    assert breast_height_estimate(*_profile(np.full(21, 0.15), coverage=0.5)).quality == "one_sided"
    assert breast_height_estimate(*_profile(np.full(21, 0.15), coverage=0.2)).quality == "low_support"
    rejected = breast_height_estimate(*_profile(np.full(21, 0.15), coverage=0.05))
    assert rejected.status == "failed" and "rim" in rejected.message


def test_dbh_rule_rejects_a_circle_its_neighbours_do_not_support():
    radii = np.full(21, np.nan)
    radii[10] = 0.6  # a lone crown-sized circle at breast height
    radii[[2, 3, 17, 18]] = 0.15
    dbh = breast_height_estimate(*_profile(radii))
    assert dbh.status == "failed" and math.isnan(dbh.dbh_m)
    assert dbh.unchecked_dbh_m == pytest.approx(1.2)  # kept for comparisons of every prediction
    assert "agree" in dbh.message
    # the reason says what a DBH would have needed, both conditions in words
    assert dbh.message.endswith("(a DBH needs at least 2 of them, and at least 50%)")


def test_dbh_rule_rejects_disagreement_with_the_isolated_stem(clean):
    iso = isolate_stem(np.asarray(clean.xyz))
    z, circles, status, good, cov, bh = _profile(np.full(21, 0.3))  # twice the isolated radius
    dbh = breast_height_estimate(z, circles, status, good, cov, bh, isolation=iso)
    assert dbh.status == "failed" and "isolated stem" in dbh.message
    z, circles, status, good, cov, bh = _profile(np.full(21, clean.dbh_m / 2))
    circles[:, 0], circles[:, 1] = clean.x_m, clean.y_m
    assert breast_height_estimate(z, circles, status, good, cov, bh, isolation=iso).status == "measured"


def test_dbh_rule_interpolates_over_a_gap():
    radii = np.full(21, 0.15)
    radii[9:12] = np.nan
    dbh = breast_height_estimate(*_profile(radii))
    assert dbh.status == "interpolated" and dbh.dbh_m == pytest.approx(0.30)


def test_local_peaks_are_scipy_maximum_filter_peaks():
    """The compiled 7 x 7 peaks of the Hough accumulator are the cells scipy's maximum filter
    (zero beyond the lattice) finds: random smoothed vote lattices, thin ones, negative ones."""
    from scipy.ndimage import maximum_filter, uniform_filter

    from macif._isolation_kernel import local_peaks

    rng = np.random.default_rng(0)
    for trial in range(200):
        nx, ny = rng.integers(1, 60, 2)
        votes = rng.poisson(0.5, (nx, ny)) * (rng.random((nx, ny)) < 0.5)
        acc = uniform_filter(votes.astype(float), size=3, mode="constant") * 9
        acc = 1 - acc if trial % 3 == 0 else acc
        expected = (acc == maximum_filter(acc, size=7, mode="constant")) & (acc > 0)
        np.testing.assert_array_equal(local_peaks(acc, 3), expected)


def test_box_sums_are_scipy_uniform_filter_sums():
    """The compiled 3 x 3 vote sums are ``uniform_filter(..., 3, mode="constant") * 9`` without
    its rounding: the same counts, exactly, on random lattices down to one cell."""
    from scipy.ndimage import uniform_filter

    from macif._isolation_kernel import box_sums

    rng = np.random.default_rng(1)
    for _ in range(100):
        nx, ny = rng.integers(1, 50, 2)
        votes = rng.poisson(2.0, (nx, ny)).astype(float)
        expected = np.round(uniform_filter(votes, size=3, mode="constant") * 9)
        np.testing.assert_array_equal(box_sums(votes), expected)


@pytest.mark.parametrize("cloud", ["stem", "gaussian", "quantised", "tiny", "line"])
def test_nearest_neighbours_are_a_kd_tree_query(cloud):
    """The lattice search finds the k nearest points a KD-tree finds, nearest first, whatever
    its cell side: a stem's voxel centroids, a blob at another scale, points on a 1 cm grid
    (many equal distances), fewer points than k, a line."""
    from scipy.spatial import cKDTree

    from macif._isolation_kernel import nearest_neighbours

    rng = np.random.default_rng(2)
    points = {
        "stem": voxel_centroids(simulate_stem(rng=rng).xyz[:, :3], 0.02),
        "gaussian": rng.normal(0.0, 5.0, (2000, 3)),
        "quantised": np.round(rng.uniform(0.0, 0.3, (1500, 3)), 2),
        "tiny": rng.normal(0.0, 1.0, (7, 3)),
        "line": np.c_[np.linspace(0, 1, 300), np.zeros(300), np.zeros(300)],
    }[cloud]
    k = min(16, len(points))
    query = np.arange(0, len(points), 3)
    expected, _ = cKDTree(points).query(points[query], k=k)
    for cell_m in (0.01, 0.06, 1.0):
        found = nearest_neighbours(points, query, k, cell_m)
        distance = np.linalg.norm(points[found] - points[query][:, None, :], axis=2)
        np.testing.assert_allclose(distance, expected.reshape(len(query), k), rtol=0, atol=1e-12)
        assert all(len(set(row)) == k for row in found)  # k distinct points


def test_surface_normals_are_numpy_eigh_normals():
    """The compiled normals and surface variations are those of numpy's ``eigh`` on the same
    neighbourhood covariances (normals up to sign), on a noisy cylinder and a noisy plane."""
    from scipy.spatial import cKDTree

    from macif.isolation import surface_normals

    rng = np.random.default_rng(3)
    angle = rng.uniform(0, 2 * np.pi, 3000)
    cylinder = np.c_[0.2 * np.cos(angle), 0.2 * np.sin(angle), rng.uniform(0, 1, 3000)]
    plane = np.c_[rng.uniform(0, 1, (3000, 2)), rng.normal(0, 0.001, 3000)]
    for points in (cylinder + rng.normal(0, 0.002, cylinder.shape), plane):
        normals, variation = surface_normals(points, 16)
        _, idx = cKDTree(points).query(points, k=16)
        near = points[idx]
        centred = near - near.mean(axis=1, keepdims=True)
        values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / 16)
        np.testing.assert_allclose(np.abs(np.sum(normals * vectors[:, :, 0], axis=1)), 1, atol=1e-9)
        np.testing.assert_allclose(variation, values[:, 0] / values.sum(axis=1), atol=1e-12)


def test_surface_normals_refuse_what_the_search_cannot_take():
    """Non-finite points, query indices outside the points and a cell side that is not a
    positive number get a one-line error, not a search that never ends or reads past the
    array."""
    from macif.errors import InvalidInputError
    from macif.isolation import surface_normals

    points = np.random.default_rng(4).normal(size=(50, 3))
    with pytest.raises(InvalidInputError, match="finite"):
        surface_normals(np.r_[points, [[np.inf, 0.0, 0.0]]])
    with pytest.raises(InvalidInputError, match="query indexes points 0-49"):
        surface_normals(points, query=np.array([0, 50]))
    with pytest.raises(InvalidInputError, match="cell_m"):
        surface_normals(points, cell_m=0.0)
    normals, variation = surface_normals(points, query=np.array([], dtype=int))
    assert normals.shape == (0, 3) and variation.shape == (0,)
