"""MACiF's continuity correction: reference window, Rz repair, propagation, parameters."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import circle_points
from macif.continuity import MacifParams, correct_sections, reference_window, repair_reference
from macif.errors import InvalidInputError
from macif.fit import CircleFit


def _straight(n: int) -> tuple[np.ndarray, np.ndarray]:
    z = 1.3 + 0.035 * np.arange(n)
    circles = np.c_[0.001 * np.arange(n), np.zeros(n), 0.15 - 0.001 * np.arange(n)]
    return z, circles


def test_reference_window_avoids_ineligible_sections():
    z, circles = _straight(30)
    circles[3, 2] = 0.3  # a sub-arc or branch fit
    eligible = np.ones(30, dtype=bool)
    eligible[15] = False
    ref = reference_window(z, circles, eligible, MacifParams())
    assert len(ref) == 10
    assert 3 not in ref and 15 not in ref


def test_reference_window_short_stem_uses_longest_run():
    z, circles = _straight(7)
    eligible = np.array([True, True, False, True, True, True, True])
    assert reference_window(z, circles, eligible, MacifParams()) == (3, 4, 5, 6)
    assert reference_window(z, circles, np.zeros(7, dtype=bool), MacifParams()) == ()


@pytest.mark.parametrize("relmse", ["literal", "ratio"])
@pytest.mark.parametrize("regression", ["global", "window"])
def test_reference_window_options_pick_the_clean_part(relmse, regression):
    rng = np.random.default_rng(0)
    z, circles = _straight(40)
    circles[:20] += rng.normal(0, 0.004, (20, 3))  # noisy lower half
    ref = reference_window(z, circles, np.ones(40, dtype=bool),
                           MacifParams(relmse=relmse, regression=regression))
    assert min(ref) >= 15  # mostly the clean half


def _loop_reference_window(z, circles, eligible, params):
    """The reference window as a plain loop over the windows (ties to the first)."""
    w, n = params.window, len(z)
    idx = np.flatnonzero(eligible)
    if not len(idx):
        return ()
    models = []
    for m in range(3):  # least-squares lines over the eligible sections
        dz = z[idx] - np.mean(z[idx])
        slope = np.dot(dz, circles[idx, m] - np.mean(circles[idx, m])) / np.dot(dz, dz)
        models.append((np.mean(circles[idx, m]) - slope * np.mean(z[idx]), slope))
    runs = [i for i in range(w - 1, n) if eligible[i - w + 1 : i + 1].all()]

    def score(e):
        total = 0.0
        for m, (c0, c1) in enumerate(models):
            y = circles[e - w + 1 : e + 1, m]
            resid2 = (y - (c0 + c1 * z[e - w + 1 : e + 1])) ** 2
            total += float(np.sum(resid2 / np.maximum((y - y.mean()) ** 2, params.relmse_eps_m2)))
        return total / 3

    best = None
    for e in runs:
        radii = circles[e - w + 1 : e + 1, 2]
        consistent = np.max(np.abs(radii / np.median(radii) - 1)) <= params.ref_max_radius_spread
        if consistent and (best is None or score(e) < best[0]):
            best = (score(e), e)
    if best is None and runs:
        best = min((score(e), e) for e in runs)
    if best is None:
        return ()  # (the longest run's fallback is covered by its own test)
    return tuple(range(best[1] - w + 1, best[1] + 1))


def test_reference_window_equals_a_loop_over_windows():
    """All windows are scored at once: the same choice as scoring them one by one, on stems
    with noise, outlying radii and ineligible sections."""
    rng = np.random.default_rng(5)
    params = MacifParams()
    for trial in range(300):
        n = int(rng.integers(12, 120))
        z = 0.3 + 0.035 * np.arange(n)
        circles = np.c_[rng.normal(0, 0.01, (n, 2)), 0.15 + rng.exponential(0.003, n)]
        circles[rng.random(n) < 0.1 * (trial % 2), 2] *= 1.5
        eligible = rng.random(n) < 0.97
        expected = _loop_reference_window(z, circles, eligible, params)
        if expected:
            assert reference_window(z, circles, eligible, params) == expected


def test_repair_reference_interpolates_outliers_only():
    z, circles = _straight(10)
    bad = circles.copy()
    bad[4, 2] = 0.25
    repaired, changed = repair_reference(z, bad, rz_cutoff=2.5)
    np.testing.assert_allclose(repaired[4, 2], circles[4, 2], atol=1e-12)
    assert changed.tolist() == [i == 4 for i in range(10)]
    assert bad[4, 2] == 0.25  # input untouched


def _sections(n, rng, spoil=()):
    z = 1.3 + 0.035 * np.arange(n)
    xy, fits = [], []
    for i in range(n):
        pts = circle_points(300, radius_m=0.15, sigma_m=0.002, rng=rng)
        if i in spoil:  # a dense straight branch next to the stem
            t = rng.uniform(0, 0.8, 900)
            pts = np.vstack([pts, np.c_[0.15 + t, 0.3 * t + rng.normal(0, 0.005, 900)]])
            fits.append(CircleFit(0.6, 0.1, 0.55, 0.001, len(pts), "hyper_rlts", quality={"mse_m2": 1e-6}))
        else:
            fits.append(CircleFit(0.0, 0.0, 0.15, 0.002, len(pts), "hyper_rlts", quality={"mse_m2": 4e-6}))
        xy.append(pts)
    return z, xy, fits


@pytest.mark.parametrize("params", [MacifParams(), MacifParams.paper()], ids=["guarded", "paper"])
def test_correction_repairs_spoiled_sections(params):
    rng = np.random.default_rng(3)
    z, xy, fits = _sections(24, rng, spoil=(2, 20, 21))
    cov = np.where([f.radius_m > 0.3 for f in fits], 0.1, 0.9)
    rngs = [np.random.default_rng(i) for i in range(24)]
    corr = correct_sections(xy, z, fits, arc_coverage=cov, rngs=rngs, params=params)
    if params.guards:
        assert not {2, 20, 21} & set(corr.reference)
    for i in (2, 20, 21):
        assert corr.status[i] in ("corrected", "carried")
        assert abs(corr.radius_m[i] - 0.15) < 0.01
    assert set(corr.status) <= {"reference", "accepted", "corrected", "carried"}


def test_empty_sections_and_gaps():
    rng = np.random.default_rng(4)
    z, xy, fits = _sections(30, rng)
    for i in range(14, 24):  # a 0.35 m gap
        xy[i] = np.empty((0, 2))
        fits[i] = CircleFit.failure("hyper_rlts", 0, "no points")
    rngs = [np.random.default_rng(i) for i in range(30)]
    corr = correct_sections(xy, z, fits, arc_coverage=np.full(30, 0.9), rngs=rngs)
    assert (corr.status[14:24] == "empty").all()
    assert np.isnan(corr.radius_m[14:24]).all()
    good = corr.status != "empty"
    np.testing.assert_allclose(corr.radius_m[good], 0.15, atol=0.003)


def test_params_validation_and_record():
    with pytest.raises(InvalidInputError, match="relmse"):
        MacifParams(relmse="bogus")
    with pytest.raises(InvalidInputError, match="guards"):
        MacifParams(guards=("nope",))
    with pytest.raises(InvalidInputError, match="unknown MACiF parameter"):
        MacifParams.from_any({"windw": 3})
    assert MacifParams.from_any({"window": 5}).window == 5
    assert MacifParams().as_dict()["crop_factors"] == [1.1, 1.3, 1.5]
    assert MacifParams.paper().guards == ()


def _refine_reference(xy, circle, params):
    """The refinement in plain numpy, as documented in :func:`macif.continuity._refine`."""
    from macif.fit.algebraic import algebraic_circles
    from macif.geometry import circle_iou

    current = tuple(float(v) for v in circle)
    for band_m in (params.refine_band_m, params.refine_band_m / 2):
        for _ in range(params.refine_rounds):
            resid = np.abs(np.hypot(xy[:, 0] - current[0], xy[:, 1] - current[1]) - current[2])
            inside = np.flatnonzero(resid <= band_m)
            angle = np.arctan2(xy[inside, 1] - current[1], xy[inside, 0] - current[0])
            sector = ((angle + np.pi) / (2 * np.pi) * 80).astype(np.int64) % 80
            counts = np.bincount(sector, minlength=80)
            cap = max(1, int(np.median(counts[counts > 0]))) if inside.size else 0
            order = np.lexsort((resid[inside], sector))
            rank = np.arange(len(order)) - np.searchsorted(sector[order], sector[order])
            band = xy[inside[order[rank < cap]]]
            if len(band) < params.min_points:
                break
            a, b, r = algebraic_circles(band[None, :, 0] - current[0], band[None, :, 1] - current[1])
            new = (float(a[0]) + current[0], float(b[0]) + current[1], float(r[0]))
            if not (np.isfinite(new[2]) and circle_iou(*current, *new) >= params.refine_min_iou):
                break
            moved = max(abs(n - c) for n, c in zip(new, current))
            current = new
            if moved < 5e-4:
                break
    return current


def test_refine_equals_the_numpy_reference_and_ignores_a_branch_base():
    """The compiled refinement gives the documented numpy result on noisy stems with a dense
    branch base on one side, and that result stays on the stem."""
    from macif.continuity import _refine

    params = MacifParams()
    rng = np.random.default_rng(3)
    for trial in range(20):
        r_true = rng.uniform(0.08, 0.3)
        stem = circle_points(400, radius_m=r_true, sigma_m=0.004, rng=rng)
        blob = rng.normal([r_true + 0.03, 0.0], 0.015, (int(rng.integers(50, 400)), 2))
        xy = np.r_[stem, blob] + rng.uniform(-20, 20, 2)
        start = (xy[:400, 0].mean() + 0.01, xy[:400, 1].mean(), r_true * 1.08)
        got = _refine(xy, start, params)
        assert got == pytest.approx(_refine_reference(xy, start, params), abs=1e-12)
        assert abs(got[2] - r_true) < 0.01, trial


def test_compiled_sorts_match_numpy():
    """The small sorts of the compiled kernels: Shell sort as np.sort, the index sort stable."""
    from macif._continuity_kernel import _stable_sort_by
    from macif._jit import shell_sort

    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 7, 80, 1500):
        a = rng.integers(0, 5, n).astype(np.float64) if n % 2 else rng.normal(size=n)
        got = a.copy()
        shell_sort(got)
        np.testing.assert_array_equal(got, np.sort(a))
        idx = rng.permutation(n).astype(np.int64)
        expected = idx[np.argsort(a[idx], kind="stable")]
        _stable_sort_by(idx, a)
        np.testing.assert_array_equal(idx, expected)


def test_prediction_radius_slope_is_bounded():
    """The taper prediction keeps the radius level by default; None follows the fitted slope."""
    from macif._continuity_kernel import chain_prediction
    from macif.continuity import _prediction_args

    z = 0.9 + 0.035 * np.arange(10)
    circles = np.c_[np.zeros(10), 0.01 * (z - 0.9), 0.2 - 0.2 * (z - 0.9)]  # steep, as noise

    def predict(at, params):
        return chain_prediction(z, circles, len(z), at, *_prediction_args(params))

    level = predict(2.0, MacifParams())
    free = predict(2.0, MacifParams(max_radius_slope=None))  # radius floor 1e-6
    assert level[2] == pytest.approx(np.median(circles[:, 2]))
    assert free[2] == 1e-6
    assert predict(1.5, MacifParams(max_radius_slope=None))[2] == pytest.approx(0.2 - 0.2 * (1.5 - 0.9))
    assert level[1] == pytest.approx(free[1]) == pytest.approx(0.01 * (2.0 - 0.9))
    # only the circles within prediction_span_m of the last one give the slope
    bent = circles.copy()
    bent[:3, 1] += 0.5
    short = MacifParams(window=5, prediction_span_m=0.035 * 6.5)
    wide = MacifParams(window=5)

    def predict_bent(at, params):
        return chain_prediction(z, bent, len(z), at, *_prediction_args(params))

    assert predict_bent(2.0, short) == pytest.approx(predict(2.0, short))
    assert predict_bent(2.0, wide)[1] < predict(2.0, wide)[1] - 0.01  # the bend pulls it down
    with pytest.raises(InvalidInputError, match="max_radius_slope"):
        MacifParams(max_radius_slope=-0.1)
