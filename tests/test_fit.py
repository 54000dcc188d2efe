"""One contract for every circle-fitting method, plus method-specific and real-data checks."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import macif
from conftest import circle_points, shared_data
from macif.errors import InvalidInputError
from macif.fit import METHODS, fit_circle
from macif.fit.hyper_rlts import SpawnedSeed, fit_circle_hyper_rlts
from macif.fit.lsq import fit_circle_lsq
from macif.fit.quality import section_quality
from macif.fit.rht import fit_circle_rht
from macif.fit.threedfin import fit_circle_3dfin, largest_cluster

UTM = np.array([5e5, 4.5e6])
# 3DFin's fit needs more than 80 points; every synthetic section here has more.
N_POINTS = 120


def fit(xy, method, **options):
    return fit_circle(xy, method, seed=0, **options)


def radius_tolerance(method: str) -> tuple[float, float]:
    """(below, above) slack of an exact radius: 3D Forest truncates to whole millimetres."""
    return (1e-3 + 1e-9, 1e-9) if method == "rht" else (1e-9, 1e-9)


# --- exact recovery, integer input, failures, bad input: every method ---------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("offset", [np.zeros(2), UTM])
def test_exact_recovery_of_noise_free_circles(method, offset):
    centre = offset + np.array([0.31, -0.27])
    xy = circle_points(N_POINTS, x_m=centre[0], y_m=centre[1], radius_m=0.15)
    f = fit(xy, method)
    assert f.success, f.message
    below, above = radius_tolerance(method)
    assert -below <= f.radius_m - 0.15 <= above
    # float64 spacing at 4.5e6 m is 9.3e-10 m: centres are exact to a few ulps of the offset
    np.testing.assert_allclose([f.x_m, f.y_m], centre, rtol=0, atol=1e-8)
    assert f.n_points == N_POINTS and f.method == method
    assert f.rmse_m < (1e-3 if method == "rht" else 1e-8)


@pytest.mark.parametrize("method", METHODS)
def test_integer_input_equals_float_input(method):
    # 108 lattice points lie exactly on the circle x^2 + y^2 = 1105^2
    k = np.arange(-1105, 1106)
    rest = 1105**2 - k**2
    root = np.rint(np.sqrt(rest)).astype(np.int64)
    on = root**2 == rest
    lattice = np.unique(np.r_[np.c_[k[on], root[on]], np.c_[k[on], -root[on]]], axis=0)
    assert len(lattice) == 108
    xy_int = (lattice + np.array([100_000, 200_000])).astype(np.int32)
    f_int = fit(xy_int, method)
    f_float = fit(xy_int.astype(np.float64), method)
    assert f_int.success, f_int.message
    assert (f_int.x_m, f_int.y_m, f_int.radius_m) == (f_float.x_m, f_float.y_m, f_float.radius_m)
    below, above = radius_tolerance(method)
    assert -below <= f_int.radius_m - 1105 <= above * 1105
    np.testing.assert_allclose([f_int.x_m, f_int.y_m], [100_000, 200_000], rtol=0, atol=1e-8)


def _line(n):
    t = np.arange(n) * 0.01
    return np.c_[1.0 + t, 2.0 - 0.5 * t]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    "xy",
    [np.ones((6, 2)), np.ones((100, 2)), _line(6), _line(100), np.array([[0.0, 0.0], [1.0, 1.0]])],
    ids=["6-coincident", "100-coincident", "6-collinear", "100-collinear", "2-points"],
)
def test_numerical_failure_is_a_result(method, xy):
    f = fit(xy, method)
    assert not f.success and not f
    assert math.isnan(f.radius_m) and math.isnan(f.x_m) and math.isnan(f.y_m)
    assert f.message and f.n_points == len(xy)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    "bad",
    [np.zeros((10, 3)), np.zeros(10), np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 0.0]]), "abc"],
    ids=["3-columns", "1-d", "nan", "text"],
)
def test_bad_input_raises(method, bad):
    with pytest.raises(InvalidInputError):
        fit(bad, method)


@pytest.mark.parametrize("method", METHODS)
def test_caller_array_is_not_mutated(method):
    xy = circle_points(N_POINTS, radius_m=0.2, sigma_m=0.003) + UTM
    before = xy.copy()
    fit(xy, method)
    np.testing.assert_array_equal(xy, before)


# --- equivariance (hypothesis) --------------------------------------------------------------------

# 3D Forest's RHT votes on |x|, |y| and bins in mm: translation invariant only (centred frame);
# 3DFin's checks use absolute thresholds (metres): not scale equivariant.
TRANSFORMS = {m: ("translate", "rotate", "scale") for m in METHODS}
TRANSFORMS["rht"] = ("translate",)
TRANSFORMS["3dfin"] = ("translate", "rotate")
BASE = circle_points(150, x_m=0.4, y_m=-0.3, radius_m=0.15, sigma_m=0.004,
                     rng=np.random.default_rng(7))


#: Centre and radius slack of the equivariance, metres per unit scale. MINPACK's Levenberg-Marquardt
#: of the LS fit (and of 3DFin's, which uses it) differentiates the reduced residuals by forward
#: differences, as dendromatics does; on rare inputs it stops short of the minimum, at a higher
#: sum of squares: 1.5e-5 m at shift (0, 2), angle 1.4288, scale 2 (found by hypothesis; in 3000
#: random transforms at most 1.5e-7 m). The other fits are exact to rounding (<= 3e-11 m).
EQUIVARIANCE_TOL_M = {m: 1e-7 for m in METHODS} | {"lsq": 1e-4, "3dfin": 1e-4}


@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=12, deadline=None)
@given(
    shift=st.tuples(*[st.floats(-1e5, 1e5, allow_nan=False)] * 2),
    angle=st.floats(0, 2 * np.pi),
    scale=st.floats(0.5, 2.0),
)
@example(shift=(0.0, 2.0), angle=1.4288016363878333, scale=2.0)
def test_equivariance(method, shift, angle, scale):
    allowed = TRANSFORMS[method]
    angle = angle if "rotate" in allowed else 0.0
    scale = scale if "scale" in allowed else 1.0
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    ref = fit(BASE, method)
    moved = fit(scale * BASE @ rot.T + shift, method)
    expected_centre = scale * rot @ ref.center + shift
    tol = EQUIVARIANCE_TOL_M[method] * scale
    np.testing.assert_allclose(moved.center, expected_centre, rtol=0, atol=tol)
    assert abs(moved.radius_m - scale * ref.radius_m) <= tol


# --- statistics on noisy circles ------------------------------------------------------------------

SIGMA = 0.005
N_NOISY = 400
N_REPEATS = 8
# Standard error of the radius relative to sigma / sqrt(n): 1 for the full-data fits, about 2 for
# HyperRLTS (it fits a selected half of the points).
EFFICIENCY = {m: 1.0 for m in METHODS} | {"hyper_rlts": 2.0}


def _radius_errors(method, *, arc_rad=2 * np.pi, r=0.15):
    errors = []
    for k in range(N_REPEATS):
        xy = circle_points(N_NOISY, x_m=1.0, y_m=2.0, radius_m=r, sigma_m=SIGMA, arc_rad=arc_rad,
                           rng=np.random.default_rng(100 + k))
        f = fit(xy, method)
        assert f.success, f.message
        errors.append([f.radius_m - r, f.x_m - 1.0, f.y_m - 2.0])
    return np.array(errors)


@pytest.mark.parametrize("method", [m for m in METHODS if m != "rht"])
def test_noisy_full_circle_is_unbiased(method):
    err = _radius_errors(method)
    se = EFFICIENCY[method] * SIGMA / math.sqrt(N_NOISY)
    # the mean over repeats has standard error se / sqrt(repeats); 4 of those bounds the bias
    # (Pratt's known +sigma^2/R bias, 0.17 mm here, is inside it)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * se / math.sqrt(N_REPEATS) + SIGMA**2 / 0.15)
    assert np.sqrt((err**2).mean(axis=0)).max() < 3 * se * math.sqrt(2)


def test_rht_noisy_full_circle_within_its_windows():
    # radii are whole millimetres voted in a 5 mm window; the centre's x and y winners are
    # single candidates (|x| folds candidates about the centroid), each within about 2 windows
    err = _radius_errors("rht")
    assert np.abs(err[:, 0]).max() < 0.005 + 0.001
    assert np.abs(err[:, 1:]).max() < 2 * 0.005 + 3 * SIGMA


@pytest.mark.parametrize("method", ["lsq", "pratt", "taubin", "hyper", "hyper_rlts", "3dfin"])
def test_noisy_120_degree_arc(method):
    err = _radius_errors(method, arc_rad=2 * np.pi / 3)
    # on a 120-degree arc the radius' standard error grows about 8-fold (the curvature is
    # poorly determined); 4 of those bound the mean error
    se = 8 * EFFICIENCY[method] * SIGMA / math.sqrt(N_NOISY)
    assert abs(err[:, 0].mean()) < 4 * se / math.sqrt(N_REPEATS) + 2 * SIGMA**2 / 0.15


def test_kasa_shrinks_short_arcs():
    # Kasa's known bias towards small circles on partial arcs (docs/algorithms.md §2.2)
    err = _radius_errors("kasa", arc_rad=2 * np.pi / 3)
    assert err[:, 0].mean() < 0


def test_hyper_rlts_ignores_45_percent_clutter():
    rng = np.random.default_rng(3)
    n_stem, n_clutter = 550, 450
    stem = circle_points(n_stem, x_m=0.2, y_m=0.1, radius_m=0.15, sigma_m=SIGMA, rng=rng)
    clutter = rng.uniform(-0.5, 0.5, size=(n_clutter, 2)) + np.array([0.2, 0.1])
    xy = rng.permutation(np.r_[stem, clutter]) + UTM
    f = fit_circle_hyper_rlts(xy, rng=1)
    tol = 4 * EFFICIENCY["hyper_rlts"] * SIGMA / math.sqrt(n_stem)
    assert abs(f.radius_m - 0.15) < tol
    np.testing.assert_allclose(f.center, UTM + np.array([0.2, 0.1]), rtol=0,
                               atol=tol * math.sqrt(2))
    # plain least squares is pulled far off by the same clutter
    assert abs(fit_circle_lsq(xy).radius_m - 0.15) > 10 * tol


# --- method-specific behaviour ----------------------------------------------------------------------


def _rank_scores(sample, seeds, h):
    """The shortlist's rank score of every candidate, written out: the h-th smallest algebraic
    residual | |p - c|^2 - r^2 | / (2 r) over every (m / 256)-th point (the h-subset's share)."""
    m = len(sample)
    s = min(m, 256)
    ranked = sample[(np.arange(s) * m) // s]
    hs = max(3, math.ceil(h * s / m))
    d2 = (ranked[:, 0, None] - seeds[:, 0]) ** 2 + (ranked[:, 1, None] - seeds[:, 1]) ** 2
    return np.sort(np.abs(d2 - seeds[:, 2] ** 2), axis=0)[hs - 1] / (2 * seeds[:, 2])


def _hyper_rlts_reference(xy, seed, *, n_iter=69, n_runs=1, reweight=True, mse_on="hsubset",
                          max_points=None, shortlist=None):
    """HyperRLTS written out plainly: the same draws, argsort h-subsets, the algebraic Hyper fit;
    with ``shortlist``, only that many best-ranked candidates of each run are refitted."""
    from macif.fit.algebraic import algebraic_circles
    from macif.fit.hyper_rlts import _draw_triples
    from macif.robust import robust_z

    local = xy - xy.mean(axis=0)
    rng = np.random.default_rng(seed)
    sample = local
    if max_points is not None and len(local) > max_points:
        sample = local[np.sort(rng.choice(len(local), max_points, replace=False))]
    seeds = _draw_triples(sample[:, 0].copy(), sample[:, 1].copy(), n_iter * n_runs, rng)
    h = max(3, math.ceil(0.5 * len(sample)))
    out = []
    for block in np.array_split(np.arange(len(seeds)), n_runs):
        if shortlist is not None:
            score = _rank_scores(sample, seeds[block], h)
            block = np.sort(block[np.argsort(score, kind="stable")[:shortlist]])
        best = (np.inf, None)
        for a0, b0, r0 in seeds[block]:
            res = np.abs(np.hypot(sample[:, 0] - a0, sample[:, 1] - b0) - r0)
            sub = sample[np.sort(np.argsort(res, kind="stable")[:h])]  # ties: lower index
            a, b, r = (v[0] for v in algebraic_circles(sub[None, :, 0], sub[None, :, 1]))
            e2 = (np.hypot(sample[:, 0] - a, sample[:, 1] - b) - r) ** 2
            if mse_on == "hsubset":
                mse = np.mean((np.hypot(sub[:, 0] - a, sub[:, 1] - b) - r) ** 2)
            else:
                mse = np.sort(e2)[:h].mean()
            if np.isfinite(r) and mse < best[0]:
                best = (mse, (a, b, r))
        a, b, r = best[1]
        if reweight:
            inl = local[robust_z(np.hypot(local[:, 0] - a, local[:, 1] - b) - r) <= 2.5]
            a, b, r = (v[0] for v in algebraic_circles(inl[None, :, 0], inl[None, :, 1]))
        x0, y0 = xy.mean(axis=0)
        out.append([a + x0, b + y0, r])
    return out


def _reference_section(seed):
    rng = np.random.default_rng(100 + seed)
    n_stem, n_clutter = 800, 200
    stem = circle_points(n_stem, x_m=0.3, y_m=-0.2, radius_m=0.17, sigma_m=SIGMA, rng=rng)
    clutter = rng.uniform(-0.4, 0.4, size=(n_clutter, 2))
    return rng.permutation(np.r_[stem, clutter]) + np.array([12.0, -7.0])


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize(
    "options",
    [{}, {"reweight": False}, {"mse_on": "trimmed"}, {"n_runs": 3}, {"max_points": 400},
     {"max_points": 600}],
)
@pytest.mark.parametrize("shortlist", [None, 1, 3])
def test_hyper_rlts_matches_a_plain_reference(seed, options, shortlist):
    """The compiled search equals the plain computation to rounding (1e-9 m): exhaustive
    (``shortlist=None``) or refitting only the best-ranked candidates (``shortlist`` of them
    above 512 points, 16 on the 400 points of ``max_points=400``)."""
    from macif.fit.hyper_rlts import hyper_rlts_runs, refitted_candidates

    xy = _reference_section(seed)
    n_runs = options.pop("n_runs", 1)
    fits = hyper_rlts_runs(xy, n_runs, rng=seed, shortlist=shortlist, **options)
    m = min(len(xy), options.get("max_points") or len(xy))
    ref_shortlist = refitted_candidates(m, shortlist) or None
    for f, ref in zip(fits, _hyper_rlts_reference(xy, seed, n_runs=n_runs,
                                                  shortlist=ref_shortlist, **options),
                      strict=True):
        np.testing.assert_allclose([f.x_m, f.y_m, f.radius_m], ref, rtol=0, atol=1e-9)
    if n_runs == 1:
        single = fit_circle_hyper_rlts(xy, rng=seed, shortlist=shortlist, **options)
        assert (single.x_m, single.radius_m) == (fits[0].x_m, fits[0].radius_m)


def test_hyper_rlts_on_few_points_draws_on():
    """6 points: the first batch of triples has too few distinct ones, so more are drawn (the
    kernel's status 2 path), as the plain reference does."""
    t = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    xy = np.r_[0.2 * np.c_[np.cos(t), np.sin(t)], [[0.05, 0.02]]] + np.array([3.0, 4.0])
    for seed in (0, 1):
        f = fit_circle_hyper_rlts(xy, rng=seed, reweight=False)
        ref = _hyper_rlts_reference(xy, seed, reweight=False)[0]
        np.testing.assert_allclose([f.x_m, f.y_m, f.radius_m], ref, rtol=0, atol=1e-9)


def test_hyper_rlts_default_is_the_shortlist_of_one():
    xy = _reference_section(0)
    assert fit_circle_hyper_rlts(xy, rng=0) == fit_circle_hyper_rlts(xy, rng=0, shortlist=1)


def test_hyper_rlts_int_seed_is_a_fresh_generator_every_call():
    """An int seed reuses a cached generator reset to the seeded state: the same draws as
    ``default_rng(seed)``, whatever ran in between."""
    xy = _reference_section(1)
    first = fit_circle_hyper_rlts(xy, rng=4)
    fit_circle_hyper_rlts(xy, rng=5)
    fit_circle_hyper_rlts(xy[:600], rng=4)
    assert fit_circle_hyper_rlts(xy, rng=4) == first
    assert fit_circle_hyper_rlts(xy, rng=np.random.default_rng(4)) == first


def test_spawned_seed_draws_numpy_generator_integers():
    """The compiled PCG64 draws of a SpawnedSeed are numpy's, bit for bit: seeds of one and
    several words, with and without a spawn key, ranges small and near 2**32 (where Lemire's
    rejection happens), odd and even counts."""
    from macif.fit._pcg_kernel import seeded_integers

    rng = np.random.default_rng(11)
    for trial in range(600):
        entropy = int(rng.integers(0, 2**63)) if trial % 3 else int(rng.integers(0, 1000))
        spawn = (int(rng.integers(0, 4)), int(rng.integers(0, 2**21))) if trial % 7 else ()
        n = int(rng.integers(1, 5000)) if trial % 5 else int(rng.integers(2**31, 2**32))
        size = int(rng.integers(1, 400))
        seed = SpawnedSeed(entropy, spawn)
        expected = seed.generator().integers(0, n, size=size)
        np.testing.assert_array_equal(seeded_integers(seed.entropy_words(), n, size), expected)


@pytest.mark.parametrize("n_points", [6, 300, 1500])
def test_hyper_rlts_spawned_seed_equals_its_generator(n_points):
    """A SpawnedSeed gives the fit of its numpy generator: the compiled first draws (300), the
    numpy generator for the point sample (1500 > max_points) and for the draws after a
    degenerate first batch (6 points)."""
    rng = np.random.default_rng(n_points)
    xy = circle_points(n_points, radius_m=0.2, sigma_m=0.002, rng=rng) if n_points > 6 else None
    if xy is None:
        t = np.linspace(0, 2 * np.pi, 5, endpoint=False)
        xy = np.r_[0.2 * np.c_[np.cos(t), np.sin(t)], [[0.05, 0.02]]]
    seed = SpawnedSeed(12345678901234, (0, 77 + 2**20))
    fast = fit_circle_hyper_rlts(xy, max_points=1000, rng=seed)
    assert fast == fit_circle_hyper_rlts(xy, max_points=1000, rng=seed.generator())


def test_hyper_rlts_shortlist_falls_back_to_every_candidate():
    """The best-ranked candidate's refit is above r_max_m: the other candidates are refitted."""
    from macif.fit import _hyper_rlts_kernel as kernel

    t = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    big = np.c_[np.cos(t), np.sin(t)]  # radius 1: ranked first (ties go to the lower index)
    small = 0.1 * np.c_[np.cos(t), np.sin(t)] + np.array([3.0, 0.0])
    xy = np.r_[big, small]
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    seeds = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 0.1]])
    for n_keep in (0, 1):
        out = kernel.fit_seeds(x, y, x, y, seeds, 1, 500, False, 0.5, n_keep, 256, np.nan)
        np.testing.assert_allclose(out[0, :3], [3.0, 0.0, 0.1], rtol=0, atol=1e-12)
    out = kernel.fit_seeds(x, y, x, y, seeds, 1, 500, False, 0.05, 1, 256, np.nan)
    assert np.isnan(out[0, :4]).all()  # nothing valid at all


def test_hyper_rlts_h_subset_ties_go_to_lower_indices():
    """Many points at the same residual: the h-subset takes the lowest indices among them."""
    from macif.fit import _hyper_rlts_kernel as kernel

    axes = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    # residuals to the unit circle: exactly 0 (40 points), then exactly 0.5 (80 points, tied)
    tied = np.r_[np.tile(axes * 1.5, (5, 1)), np.tile(axes * 0.5, (15, 1))]
    xy = np.r_[np.tile(axes, (10, 1)), tied]
    h = 60  # the 40 exact points, then the first 20 tied ones in index order
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    out = kernel.fit_seeds(x, y, x, y, np.array([[0.0, 0.0, 1.0]]), 1, h, False, np.inf, 0, 256,
                           np.nan)
    from macif.fit.algebraic import algebraic_circles

    sub = np.r_[xy[:40], xy[40:60]]
    a, b, r = (v[0] for v in algebraic_circles(sub[None, :, 0], sub[None, :, 1]))
    np.testing.assert_allclose(out[0, :3], [a, b, r], rtol=0, atol=1e-12)


def test_hyper_rlts_selection_is_exact_on_awkward_values():
    """The k-th smallest by the compiled selection equals np.sort on ties, spikes and tiny sets."""
    from macif.fit import _hyper_rlts_kernel as kernel

    rng = np.random.default_rng(0)
    cases = [rng.random(1000), np.repeat(rng.random(7), 150), np.r_[rng.random(999), 1e300],
             np.zeros(50), rng.random(5), np.exp(rng.normal(0, 20, 1000)), np.arange(1000.0)[::-1]]
    for values in cases:
        buf = np.empty(len(values) + 1)
        for k in {0, len(values) // 2, len(values) - 1, (len(values) - 1) // 3}:
            assert kernel._kth(values, buf, k) == np.sort(values)[k]
        assert kernel._median(values, buf) == np.median(values)




def test_randomised_methods_are_reproducible():
    xy = circle_points(300, radius_m=0.2, sigma_m=0.01)
    for method in ("hyper_rlts", "rht"):
        assert fit_circle(xy, method, seed=5) == fit_circle(xy, method, seed=5)
        gen = np.random.default_rng(5)
        assert fit_circle(xy, method, seed=gen).radius_m == fit_circle(xy, method, seed=5).radius_m


def test_lsq_lm_variant_agrees_with_reduced_form():
    xy = circle_points(300, x_m=3, y_m=-1, radius_m=0.2, sigma_m=0.01) + UTM
    reduced, full = fit_circle_lsq(xy), fit_circle_lsq(xy, variant="lm")
    # both minimise the same geometric objective; MINPACK stops within xtol ~1.5e-8 relative
    np.testing.assert_allclose(full.center, reduced.center, rtol=0, atol=1e-7)
    assert abs(full.radius_m - reduced.radius_m) < 1e-7


def test_lsq_equals_dendromatics():
    sections = pytest.importorskip("dendromatics.sections")
    cases = [circle_points(200, x_m=2.0, y_m=-3.0, radius_m=0.2),
             circle_points(200, x_m=2.0, y_m=-3.0, radius_m=0.2, arc_rad=2.1)]
    for k in range(20):
        cases.append(circle_points(300, x_m=2.0, y_m=-3.0, radius_m=0.2, sigma_m=0.002,
                                   rng=np.random.default_rng(k)))
    diffs = []
    for xy in cases:
        (a, b), r = sections.fit_circle(xy[:, 0], xy[:, 1])
        f = fit_circle_lsq(xy)
        diffs.append(max(abs(f.x_m - a), abs(f.y_m - b), abs(f.radius_m - r)))
    diffs = np.array(diffs)
    assert diffs[:2].max() < 1e-9  # noise-free: the same optimum to rounding
    # noisy: both are MINPACK from the centroid but take different finite-difference steps (ours
    # in the centred frame), so each stops within xtol = 1.49e-8 (relative to |c| ~ 3.6 m here)
    # of the optimum; most agree to 1e-9 m (measured: 19 of 20, worst 1.2e-8 m)
    assert np.mean(diffs[2:] < 1e-9) >= 0.8
    assert diffs.max() < 1.49e-8 * 3.6 * 2


def test_rht_3dforest_combines_independent_modes():
    # 3D Forest's x and y winners may come from different candidates; the corrected joint mode
    # returns the mean of one bin
    xy = circle_points(400, radius_m=0.2, sigma_m=0.003, rng=np.random.default_rng(2))
    quirky = fit_circle_rht(xy, rng=0)
    joint = fit_circle_rht(xy, rng=0, variant="corrected")
    assert quirky.radius_m * 1000 == round(quirky.radius_m * 1000)  # whole millimetres
    assert quirky.quality["votes_r"] > 0 and joint.quality["votes"] > 0
    assert abs(joint.radius_m - 0.2) < 0.005 and abs(quirky.radius_m - 0.2) < 0.006


def test_3dfin_reports_quality_and_keeps_failing_circles():
    good = fit_circle_3dfin(circle_points(200, radius_m=0.15, sigma_m=0.003))
    assert good.quality["review"] == 0 and good.quality["quality_ok"] == 1
    assert good.quality["second_pass"] == 0 and good.quality["sector_occupancy_pct"] == 100
    # a 120-degree arc occupies too few sectors: the circle is returned but flagged
    arc = fit_circle_3dfin(circle_points(200, radius_m=0.15, arc_rad=2 * np.pi / 3))
    assert arc.success and arc.quality["review"] == 1 and arc.quality["quality_ok"] == 0
    assert abs(arc.radius_m - 0.15) < 1e-9
    few = fit_circle_3dfin(circle_points(80, radius_m=0.15))
    assert not few.success and few.quality["review"] == 2


def test_3dfin_retry_drops_a_detached_cluster():
    rng = np.random.default_rng(4)
    stem = circle_points(300, radius_m=0.15, sigma_m=0.002, rng=rng)
    # dense clutter inside the stem, more than 2 cm from every stem point
    blob = rng.normal(0, 0.01, size=(60, 2))
    f = fit_circle_3dfin(np.r_[stem, blob])
    assert f.quality["second_pass"] == 1 and f.quality["review"] == 0
    assert abs(f.radius_m - 0.15) < 4 * 0.002 / math.sqrt(300) * 3


def test_largest_cluster_is_single_linkage():
    a = np.c_[np.arange(10) * 0.015, np.zeros(10)]  # chain, 1.5 cm steps: one cluster
    b = np.c_[np.arange(5) * 0.015, np.ones(5)]
    cluster = largest_cluster(np.r_[b, a], 0.02)
    np.testing.assert_array_equal(cluster, a)


def test_section_quality_values():
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ring = np.c_[0.2 * np.cos(t), 0.2 * np.sin(t)]
    inner = np.zeros((7, 2))
    q = section_quality(np.r_[ring, inner], 0.0, 0.0, 0.2)
    assert q == {"sector_occupancy_pct": 100.0, "inner_points": 7.0, "arc_coverage": 1.0}
    quarter = (t > 1e-3) & (t < np.pi / 2 - 1e-3)  # clear of the sector boundaries
    q = section_quality(ring[quarter], 0.0, 0.0, 0.2)
    # 99 band points -> 33 sectors of about 11 degrees, 9 of them touched by the quarter
    assert q["sector_occupancy_pct"] == 25.0 and q["arc_coverage"] == 9 / 33
    assert all(math.isnan(v) for v in section_quality(ring, 0.0, 0.0, math.nan).values())


def test_arc_coverage_adapts_to_sparse_sections():
    t = np.linspace(0, 2 * np.pi, 15, endpoint=False) + 0.01
    full = np.c_[0.2 * np.cos(t), 0.2 * np.sin(t)]
    assert section_quality(full, 0.0, 0.0, 0.2)["arc_coverage"] == 1.0  # 8 sectors, all hit
    arc = np.c_[0.2 * np.cos(t / 4), 0.2 * np.sin(t / 4)]  # the same 15 points on a quarter
    assert section_quality(arc, 0.0, 0.0, 0.2)["arc_coverage"] == 2 / 8


# --- real data: TreeScope trunk slices ------------------------------------------------------------


def _treescope_sections():
    table = shared_data("treescope", "reference_dbh.csv")
    with open(table, newline="") as fh:
        rows = [row for row in csv.DictReader(fh) if not row["note"]]
    out = []
    for row in rows:
        xyz = macif.read_cloud(table.parent / row["file"]).xyz
        sel = (xyz[:, 2] >= 1.265) & (xyz[:, 2] < 1.335)
        out.append((xyz[sel, :2], float(row["dbh_cm"])))
    return out


@pytest.fixture(scope="module")
def treescope():
    return _treescope_sections()


@pytest.mark.parametrize("method", ["lsq", "3dfin"])
def test_treescope_dbh_rmse(treescope, method):
    errors = np.array([200 * fit(xy, method).radius_m - dbh for xy, dbh in treescope])
    assert len(errors) == 16
    assert np.sqrt(np.mean(errors**2)) <= 1.5


def _hyper_rlts_rmse(treescope, seeds, **options):
    """DBH RMSE (cm) of HyperRLTS on the 16 clean slices, one value per seed."""
    return np.array([
        np.sqrt(np.mean([
            (200 * fit_circle(xy, "hyper_rlts", seed=s, **options).radius_m - dbh) ** 2
            for xy, dbh in treescope
        ]))
        for s in seeds
    ])


def test_treescope_dbh_rmse_hyper_rlts(treescope):
    # The default HyperRLTS ends with the reweighting step (Hyper refit of the Rz <= 2.5
    # inliers): measured RMSE over seeds 0-9 is 1.04-1.46 cm, median 1.09 cm.
    rmse = _hyper_rlts_rmse(treescope, range(10))
    assert rmse.max() <= 1.5


def test_treescope_dbh_rmse_hyper_rlts_paper_faithful(treescope):
    # Without reweighting (the paper's plain LTS winner) the 69-triple search is seed dependent
    # on these thick, noisy shells: over seeds 0-9 median 1.53 cm, range 0.93-2.56 cm.
    rmse = _hyper_rlts_rmse(treescope, range(10), reweight=False)
    assert np.median(rmse) <= 1.7
    assert rmse.max() <= 3.0


def test_3dfin_clustering_of_dense_sections_is_bounded_and_keeps_the_stem():
    from macif.fit.threedfin import EXACT_CLUSTER_LIMIT, largest_cluster

    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 3000)
    stem = np.c_[0.15 * np.cos(t), 0.15 * np.sin(t)]
    # a dense branch 30 cm away: 40,000 points in a 1 m x 1 cm strip (exact pairs: ~10^8)
    branch = np.c_[rng.uniform(0.45, 1.45, 40000), rng.uniform(-0.005, 0.005, 40000)]
    pts = np.r_[stem, branch]
    assert len(pts) > EXACT_CLUSTER_LIMIT
    biggest = largest_cluster(pts, 0.02)
    assert len(biggest) == len(branch)  # the branch is one cluster, apart from the stem ring
    ring = largest_cluster(stem, 0.02)  # exact path
    assert len(ring) == len(stem)


def test_section_quality_equals_a_numpy_reference():
    """The compiled quality values equal the documented rules written in numpy."""
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = int(rng.integers(5, 2000))
        xy = rng.normal(0, 0.15, (n, 2)) + rng.uniform(-1e3, 1e3, 2)
        a, b = xy.mean(axis=0) + rng.normal(0, 0.03, 2)
        r = rng.uniform(0.05, 0.3)
        dx, dy = xy[:, 0] - a, xy[:, 1] - b
        d, angle = np.hypot(dx, dy), np.arctan2(dx, dy)

        def occupied(t, k):
            return len(np.unique(np.floor(t / (2 * np.pi / k)).astype(np.int64) % k))

        band = (d >= 0.8 * r) & (d <= 1.2 * r)
        n_cci = int(np.clip(band.sum() // 3, 8, 80))
        expected = {
            "sector_occupancy_pct": 100 * occupied(angle[np.abs(d - r) < 0.02], 16) / 16,
            "inner_points": float((d < 0.5 * r).sum()),
            "arc_coverage": occupied(angle[band], n_cci) / n_cci,
        }
        assert section_quality(xy, a, b, r) == pytest.approx(expected, abs=1e-12)



def test_a_circle_fit_pickles_with_its_quality():
    """Fits travel to and from worker processes (multiprocessing, joblib, Dask)."""
    import pickle

    xy = np.random.default_rng(0).normal(size=(60, 2))
    fit = fit_circle(xy, "hyper_rlts", seed=0)
    back = pickle.loads(pickle.dumps(fit))
    assert back == fit and dict(back.quality) == dict(fit.quality) and back.quality["mse_m2"] > 0
    failed = pickle.loads(pickle.dumps(fit_circle(xy[:2], "lsq")))
    assert not failed and failed.message
