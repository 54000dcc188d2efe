"""Ground, height above ground, stem detection and tree individualisation."""

from __future__ import annotations

import numpy as np
import pytest

import macif
from conftest import shared_data
from macif.errors import InvalidInputError, NoTreesFoundError
from macif.segmentation import (
    Dtm,
    build_dtm,
    classify_ground,
    detect_stems,
    estimate_density,
    height_above_ground,
    individualize_trees,
)
from macif.simulate import LABEL_GROUND, LABEL_STEM, simulate_plot, simulate_stem


def _local_truth(plot):
    """True stem positions in the cloud's local frame, (n, 2)."""
    return np.c_[plot.truth["x_m"], plot.truth["y_m"]] - plot.cloud.offset[:2]


@pytest.fixture(scope="module", params=["tls", "uav"])
def segmented(request):
    """A 12 x 12 m sloped plot (6 trees, understory, crowns), normalised and segmented."""
    plot = simulate_plot(rng=7, size_m=(12, 12), n_trees=6, preset=request.param, slope_deg=10.0)
    xyz = plot.cloud.xyz
    hag, dtm = height_above_ground(xyz)
    stems = detect_stems(xyz, hag, rng=0)
    return request.param, plot, hag, dtm, stems


def _matches(stems, truth_xy):
    """Distance from every true stem to the nearest detected axis, metres."""
    found = np.array([[s.x_m, s.y_m] for s in stems])
    return np.min(np.linalg.norm(truth_xy[:, None] - found[None], axis=-1), axis=1)


def test_height_above_ground_on_sloped_relief(segmented):
    preset, plot, hag, dtm, _ = segmented
    # UAV-like ground: 20 points per m² with 3 cm noise, so a 0.5 m node is worth about 1.5 cm
    tolerance_m = 0.05 if preset == "tls" else 0.07
    xyz, offset = plot.cloud.xyz, plot.cloud.offset
    labels = np.asarray(plot.cloud.attributes["sim_label"])
    true_ground = plot.ground_height(xyz[:, 0] + offset[0], xyz[:, 1] + offset[1])
    ground_xy = xyz[labels == LABEL_GROUND, :2]
    low, high = ground_xy.min(axis=0), ground_xy.max(axis=0)
    interior = np.all((xyz[:, :2] > low + 1.0) & (xyz[:, :2] < high - 1.0), axis=1)
    error = np.abs(hag - (xyz[:, 2] - true_ground))
    assert np.percentile(error[labels == LABEL_STEM], 99) < tolerance_m  # stems are cut by it
    assert np.percentile(error[(labels == LABEL_GROUND) & interior], 95) < tolerance_m
    assert isinstance(dtm, Dtm) and np.isfinite(dtm.z).all()


def test_stems_found_at_their_positions(segmented):
    preset, plot, _, _, stems = segmented
    distance = _matches(stems, _local_truth(plot))
    assert len(stems) == len(plot.truth["x_m"])  # no false stems on the understory
    assert distance.max() < (0.05 if preset == "tls" else 0.10)
    assert [s.stem_id for s in stems] == list(range(1, len(stems) + 1))
    for s in stems:
        assert 0.05 < s.radius_hint_m < 0.35
        assert np.isclose(np.linalg.norm(s.direction), 1.0) and s.direction[2] > 0
        assert s.tilt_deg <= 25.0 and s.z_min_m < 1.3 < s.z_max_m


def test_individualisation_assigns_crowns_and_stems(segmented):
    _, plot, hag, _, stems = segmented
    xyz = plot.cloud.xyz
    seg = individualize_trees(xyz, hag, stems)
    assert seg.tree_id.dtype == np.int32 and seg.tree_id.shape == (len(xyz),)
    assert np.all(seg.tree_id[hag <= 0.1] == 0)
    assert np.all(seg.tree_id[hag > 0.1] > 0)  # no distance limit: every point above ground
    truth_xy = _local_truth(plot)
    for s, height in zip(stems, seg.height_m):
        idx = seg.stem_points(s.stem_id)
        assert len(idx) > s.n_points / 2
        assert np.all(seg.tree_id[idx] == s.stem_id)
        horizontal = np.linalg.norm(xyz[idx, :2] - s.xy_at(xyz[idx, 2]), axis=1)
        assert horizontal.max() <= 1.0
        j = np.argmin(np.linalg.norm(truth_xy - [s.x_m, s.y_m], axis=1))
        assert abs(height - plot.truth["height_m"][j]) < 0.15 * plot.truth["height_m"][j]
    near_only = individualize_trees(xyz, hag, stems, max_distance_m=0.5)
    assert 0 < (near_only.tree_id > 0).sum() < (seg.tree_id > 0).sum()


def test_estimate_density_reports_measured_facts(segmented):
    preset, plot, hag, _, _ = segmented
    facts = estimate_density(plot.cloud.xyz, hag)
    assert facts["n_points"] == len(hag)
    assert facts["ground_points_per_m2"] > 10
    assert facts["n_stripe_points"] == int(((hag >= 0.7) & (hag < 2.7)).sum())
    spacing = facts["stripe_spacing_m"]
    assert (0.002 < spacing < 0.015) if preset == "tls" else (0.01 < spacing < 0.04)


def test_no_trees_raises_with_measured_numbers():
    plot = simulate_plot(rng=3, size_m=(10, 10), n_trees=3, preset="tls")
    labels = np.asarray(plot.cloud.attributes["sim_label"])
    xyz = plot.cloud.xyz[np.isin(labels, [LABEL_GROUND, 2])]  # ground and understory only
    hag, _ = height_above_ground(xyz)
    with pytest.raises(NoTreesFoundError) as info:
        detect_stems(xyz, hag)
    message = str(info.value)
    assert "\n" not in message
    for fact in ("points 0.7-2.7 m above ground", "spacing", "voxel", "rejected", "min_points"):
        assert fact in message


def test_no_stripe_points_raise():
    xyz = np.random.default_rng(0).uniform(0, 5, (500, 3))
    with pytest.raises(NoTreesFoundError, match=r"0 points lie 0\.7-2\.7 m above ground"):
        detect_stems(xyz, np.zeros(500))


def test_stem_without_ground_raises_a_clear_error(capfd):
    stem = simulate_stem(rng=1, dbh_m=0.3, height_m=4.0, z_min_m=1.0)
    with pytest.raises(NoTreesFoundError, match=r"no ground found.*m².*height above ground"):
        classify_ground(stem.xyz)
    assert capfd.readouterr().out == ""  # CSF's C++ progress lines are silenced


def test_build_dtm_fills_gaps_and_drops_spikes():
    x, y = np.meshgrid(np.arange(0, 10, 0.1), np.arange(0, 10, 0.1))
    x, y = x.ravel(), y.ravel()
    plane = 0.2 * x - 0.1 * y + 3.0
    keep = np.hypot(x - 5, y - 5) > 1.5  # a 3 m wide hole
    ground = np.c_[x, y, plane][keep]
    spike = np.hypot(x[keep] - 2, y[keep] - 8) < 0.2
    ground[spike, 2] += 2.0  # a stump classified as ground
    dtm = build_dtm(ground, resolution_m=0.5)
    probe = np.array([[5.0, 5.0], [4.2, 5.7], [2.0, 8.0], [7.3, 1.1]])
    expected = 0.2 * probe[:, 0] - 0.1 * probe[:, 1] + 3.0
    np.testing.assert_allclose(dtm.height_at(probe), expected, atol=0.05)
    edge = dtm.height_at([[-50.0, 0.0], [100.0, 100.0]])
    np.testing.assert_allclose(edge, [dtm.z[0, 0], dtm.z[-1, -1]])


def test_dtm_rejects_bad_rasters():
    with pytest.raises(InvalidInputError):
        Dtm(0.0, 0.0, 0.5, np.array([[np.nan]]))
    with pytest.raises(InvalidInputError):
        build_dtm(np.empty((0, 3)))


def test_inputs_are_not_mutated():
    plot = simulate_plot(rng=5, size_m=(8, 8), n_trees=2, preset="uav")
    xyz = np.array(plot.cloud.xyz)
    xyz.setflags(write=False)  # any in-place write would raise
    mask = classify_ground(xyz)
    hag, dtm = height_above_ground(xyz, ground_mask=mask)
    hag.setflags(write=False)
    stems = detect_stems(xyz, hag, rng=0)
    individualize_trees(xyz, hag, stems)
    np.testing.assert_array_equal(xyz, plot.cloud.xyz)
    again, _ = height_above_ground(xyz, dtm=dtm)
    np.testing.assert_array_equal(again, hag)


def test_same_seed_same_stems():
    plot = simulate_plot(rng=5, size_m=(8, 8), n_trees=2, preset="uav")
    hag, _ = height_above_ground(plot.cloud.xyz)
    first = detect_stems(plot.cloud.xyz, hag, rng=11)
    second = detect_stems(plot.cloud.xyz, hag, rng=11)
    assert [(s.x_m, s.y_m, s.radius_hint_m) for s in first] == [
        (s.x_m, s.y_m, s.radius_hint_m) for s in second
    ]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stripe_m": (1.5, 3.0)}, "axis height"),
        ({"verticality_min": 1.5}, "verticality_min"),
        ({"voxel_m": -0.01}, "voxel_m"),
    ],
)
def test_detect_stems_rejects_bad_options(kwargs, match):
    xyz = np.random.default_rng(0).uniform(0, 3, (200, 3))
    with pytest.raises(InvalidInputError, match=match):
        detect_stems(xyz, xyz[:, 2], **kwargs)


def test_hag_must_match_points():
    xyz = np.zeros((10, 3))
    with pytest.raises(InvalidInputError, match="one height per point"):
        detect_stems(xyz, np.zeros(9))


def test_real_pine_plot_gives_plausible_stems():
    cloud = macif.read_cloud(shared_data("treels", "pine_plot.laz"))
    hag, _ = height_above_ground(cloud.xyz)
    assert np.median(hag) < 10  # normalised (the file's z is 49-69 m)
    stems = detect_stems(cloud.xyz, hag, rng=0)
    assert len(stems) >= 3
    for s in stems:
        assert 0.025 <= s.radius_hint_m <= 0.5
        assert s.tilt_deg <= 25.0
    seg = individualize_trees(cloud.xyz, hag, stems)
    assert np.all((seg.height_m > 5) & (seg.height_m < 25))


def test_verticality_is_numpy_eigh_verticality():
    """The compiled verticality equals ``1 - |n_z|`` of numpy's ``eigh`` on the same
    neighbourhood covariances (to 1e-12), 0 where fewer than 5 neighbours are within the radius:
    a vertical cylinder (about 1), a horizontal plane (about 0) and sparse points."""
    from scipy.spatial import cKDTree

    from macif.segmentation.stems import PCA_NEIGHBOURS, _verticality

    rng = np.random.default_rng(5)
    angle = rng.uniform(0, 2 * np.pi, 2000)
    cylinder = np.c_[0.15 * np.cos(angle), 0.15 * np.sin(angle), rng.uniform(0, 1, 2000)]
    plane = np.c_[rng.uniform(2, 3, (2000, 2)), rng.normal(0, 0.002, 2000)]
    sparse = rng.uniform(5, 15, (50, 3))
    points = np.r_[cylinder, plane, sparse] + rng.normal(0, 0.001, (4050, 3))
    radius = 0.1
    got = _verticality(points, radius)
    distance, index = cKDTree(points).query(points, k=PCA_NEIGHBOURS, distance_upper_bound=radius)
    expected = np.zeros(len(points))
    for q in range(len(points)):
        near = points[index[q][np.isfinite(distance[q])]] - points[q]
        if len(near) >= 5:
            centred = near - near.mean(axis=0)
            _, vectors = np.linalg.eigh(centred.T @ centred / len(near))
            expected[q] = 1 - abs(vectors[2, 0])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert got[:2000].mean() > 0.9 and got[2000:4000].mean() < 0.1 and not got[4000:].any()
