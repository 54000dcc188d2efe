"""Circumcircle, circle IoU (against Monte Carlo), robust z-score and the section grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from macif.geometry import circle_iou, circumcircle
from macif.robust import mad, robust_z
from macif.sections import section_grid


def test_circumcircle_vectorised_and_exact():
    rng = np.random.default_rng(0)
    centre = rng.uniform(-1, 1, (50, 2)) + np.array([5e5, 4.5e6])
    r = rng.uniform(0.05, 1.0, 50)
    t = rng.uniform(0, 2 * np.pi, (50, 3))
    p = centre[:, None, :] + r[:, None, None] * np.stack([np.cos(t), np.sin(t)], axis=-1)
    x, y, radius, valid = circumcircle(p[:, 0], p[:, 1], p[:, 2])
    assert valid.all()
    # three points of a circle of radius >= 5 cm at a UTM offset: the conditioning of the
    # triple (not float64) limits the accuracy; 1e-6 m holds for random triples
    np.testing.assert_allclose(np.c_[x, y], centre, rtol=0, atol=1e-6)
    np.testing.assert_allclose(radius, r, rtol=0, atol=1e-6)


def test_circumcircle_degenerate():
    x, _, r, valid = circumcircle([0, 0], [1, 1], [2, 2])
    assert not valid and math.isnan(r) and math.isnan(x)
    assert not circumcircle([1, 1], [1, 1], [0, 2])[3]


@pytest.mark.parametrize(
    ("c1", "c2"),
    [((0.0, 0.0, 1.0), (0.5, 0.0, 0.8)), ((0.0, 0.0, 0.15), (0.03, -0.02, 0.14)),
     ((0.0, 0.0, 1.0), (1.5, 0.0, 1.0)), ((0.0, 0.0, 1.0), (0.1, 0.0, 0.3))],
)
def test_circle_iou_matches_monte_carlo(c1, c2):
    rng = np.random.default_rng(1)
    n = 400_000
    lo = np.minimum(c1[0] - c1[2], c2[0] - c2[2]), np.minimum(c1[1] - c1[2], c2[1] - c2[2])
    hi = np.maximum(c1[0] + c1[2], c2[0] + c2[2]), np.maximum(c1[1] + c1[2], c2[1] + c2[2])
    pts = rng.uniform(lo, hi, size=(n, 2))
    in1 = np.hypot(pts[:, 0] - c1[0], pts[:, 1] - c1[1]) <= c1[2]
    in2 = np.hypot(pts[:, 0] - c2[0], pts[:, 1] - c2[1]) <= c2[2]
    union = np.count_nonzero(in1 | in2)
    mc = np.count_nonzero(in1 & in2) / union
    # binomial standard error of the Monte Carlo ratio; 5 of them
    se = math.sqrt(mc * (1 - mc) / union)
    assert abs(float(circle_iou(*c1, *c2)) - mc) < 5 * se + 1e-12


def test_circle_iou_edge_cases():
    assert float(circle_iou(0, 0, 1, 3, 0, 1)) == 0.0
    assert float(circle_iou(0, 0, 1, 0.2, 0, 0.5)) == pytest.approx(0.25)
    assert math.isnan(float(circle_iou(0, 0, 0, 0, 0, 1)))
    assert math.isnan(float(circle_iou(0, 0, math.nan, 0, 0, 1)))
    out = circle_iou(np.zeros(3), 0, 1, np.array([0.0, 0.5, 5.0]), 0, 1)
    assert out.shape == (3,) and out[0] == 1.0 and 0 < out[1] < 1 and out[2] == 0


@settings(max_examples=40, deadline=None)
@given(
    d=st.floats(0, 3), r1=st.floats(0.01, 2), r2=st.floats(0.01, 2), angle=st.floats(0, 6.3),
    shift=st.floats(-1e3, 1e3),
)
def test_circle_iou_symmetric_bounded_invariant(d, r1, r2, angle, shift):
    x2, y2 = d * math.cos(angle), d * math.sin(angle)
    iou = float(circle_iou(0, 0, r1, x2, y2, r2))
    assert 0.0 <= iou <= 1.0
    assert iou == pytest.approx(float(circle_iou(x2, y2, r2, 0, 0, r1)), abs=1e-12)
    assert iou == pytest.approx(float(circle_iou(shift, 0, r1, x2 + shift, y2, r2)), abs=1e-9)
    s = 3.0
    assert iou == pytest.approx(float(circle_iou(0, 0, s * r1, s * x2, s * y2, s * r2)), abs=1e-9)


def test_robust_z_and_mad():
    rng = np.random.default_rng(2)
    v = rng.normal(3.0, 2.0, 20_000)
    # 1.4826 makes the MAD consistent for sigma; its standard error is about 1.17 sigma / sqrt(n)
    assert abs(mad(v) - 2.0) < 4 * 1.17 * 2.0 / math.sqrt(len(v))
    assert mad([1.0, 2.0, 4.0], scale=1) == 1.0
    z = robust_z([1.0, 2.0, 3.0, 4.0, 100.0])
    np.testing.assert_allclose(z[:4], np.array([2, 1, 0, 1]) / 1.4826)
    assert z[4] > 2.5
    z = robust_z([5.0, 5.0, 5.0, 7.0])
    assert z[0] == 0 and np.isinf(z[3])
    # no values: no score and no spread, without numpy's empty-slice warnings (errors here)
    assert robust_z([]).shape == (0,) and math.isnan(mad([]))


def test_section_grid_centred_on_breast_height():
    g = section_grid(0.3, 3.0)
    k = g.breast_height_index
    assert k is not None and g.centers_m[k] == pytest.approx(1.3, abs=1e-12)
    np.testing.assert_allclose(np.diff(g.centers_m), 0.035, atol=1e-12)
    assert g.thickness_m == 0.07
    eps = 1e-9  # 1.3 - 0.035 rounds to 1.2650000000000001: stay clear of the exact edges
    z = np.array([1.265 - eps, 1.265 + eps, 1.2999, 1.335 - eps, 1.335 + eps, 1.4])
    members = g.members(z)[k]
    np.testing.assert_array_equal(np.sort(members), [1, 2, 3])  # [1.265, 1.335)
    # 50 % overlap: every interior point is in exactly two sections
    zz = np.random.default_rng(3).uniform(1.0, 2.0, 500)
    counts = np.bincount(np.concatenate(g.members(zz)), minlength=len(zz))
    assert np.all(counts == 2)
    assert len(section_grid(2.0, 1.0).centers_m) == 0


def test_section_edges_are_exact_decimal_boundaries():
    grid = section_grid(1.3, 1.3)
    (members,) = grid.members(np.array([1.265, 1.2649999, 1.335, 1.3349999]))
    assert sorted(members.tolist()) == [0, 3]


def test_circle_iou_scalar_path_equals_vector_path():
    rng = np.random.default_rng(7)
    pairs = np.c_[rng.normal(0, 0.2, (200, 2)), rng.uniform(0.05, 0.4, 200),
                  rng.normal(0, 0.2, (200, 2)), rng.uniform(0.05, 0.4, 200)]
    vector = circle_iou(*pairs.T)
    scalar = np.array([float(circle_iou(*row)) for row in pairs])
    np.testing.assert_allclose(scalar, vector, rtol=1e-12, atol=1e-15)
    assert np.count_nonzero((vector > 0) & (vector < 1)) > 0
    assert math.isnan(float(circle_iou(0.0, 0.0, math.nan, 0.0, 0.0, 1.0)))


def test_circle_iou_of_nearly_concentric_discs():
    """Centres a denormal apart (found by hypothesis) are concentric, scalar and vectorised."""
    assert float(circle_iou(0, 0, 0.1, 5e-324, 0, 0.1)) == 1.0
    np.testing.assert_array_equal(circle_iou([0.0], [0.0], [0.1], [5e-324], [0.0], [0.1]), [1.0])
    assert float(circle_iou(0, 0, 0.2, 1e-300, 0, 0.1)) == pytest.approx(0.25)


def test_circle_iou_of_equal_discs_is_exactly_one():
    """Equal discs (found by hypothesis: rounding gave 1 + 4e-16)."""
    r = 0.30208042445809236
    assert float(circle_iou(0, 0, r, 0, 0, r)) == 1.0
    assert circle_iou([0.0], [0.0], [r], [0.0], [0.0], [r])[0] == 1.0


def test_bounded_atan2_error_and_sectors():
    """atan2_bounded stays within ATAN2_ERROR of math.atan2 (a dense sweep of angles), and the
    sectors the kernels take from it are those of math.atan2 (random points, points on and next
    to the sector edges, the axes and the origin)."""
    from numba import njit

    from macif._jit import ATAN2_ERROR, atan2_bounded, near_sector_edge

    @njit
    def worst_error(y, x):
        return max([abs(atan2_bounded(y[i], x[i]) - math.atan2(y[i], x[i])) for i in range(len(x))])

    @njit
    def sectors(y, x, n):  # the quality kernel's rule, fast and exact
        width = 2 * math.pi / n
        fast = np.empty(len(x), dtype=np.int64)
        exact = np.empty(len(x), dtype=np.int64)
        refine_differs = 0
        for i in range(len(x)):
            f = atan2_bounded(y[i], x[i]) / width
            if near_sector_edge(f, 1 / width):
                f = math.atan2(y[i], x[i]) / width
            fast[i] = np.int64(math.floor(f)) % n
            exact[i] = np.int64(math.floor(math.atan2(y[i], x[i]) / width)) % n
            if n == 80:  # the refinement's rule: (angle + pi) / (2 pi) * 80
                g = (atan2_bounded(y[i], x[i]) + math.pi) / (2 * math.pi) * n
                if near_sector_edge(g, n / (2 * math.pi)):
                    g = (math.atan2(y[i], x[i]) + math.pi) / (2 * math.pi) * n
                exact_g = np.int64((math.atan2(y[i], x[i]) + math.pi) / (2 * math.pi) * n) % n
                refine_differs += np.int64(math.floor(g)) % n != exact_g
        return fast, exact, refine_differs

    t = np.linspace(-np.pi, np.pi, 2_000_001)
    assert worst_error(np.sin(t), np.cos(t)) < ATAN2_ERROR / 3
    rng = np.random.default_rng(3)
    for n in (8, 16, 80):
        edges = np.arange(-n, n + 1) * (2 * np.pi / n) / 2
        a = np.r_[rng.uniform(-np.pi, np.pi, 200_000), edges, np.nextafter(edges, 9), np.nextafter(edges, -9)]
        r = rng.uniform(1e-3, 2.0, len(a))
        y, x = np.r_[r * np.sin(a), 0.0, 0.0, -0.0, 1.0, -1.0], np.r_[r * np.cos(a), 0.0, -1.0, -1.0, 0.0, 0.0]
        fast, exact, refine_differs = sectors(y, x, n)
        np.testing.assert_array_equal(fast, exact)
        assert refine_differs == 0
