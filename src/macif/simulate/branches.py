"""The MACiF paper's branch simulation (Prendes et al., section 3.3).

Least-squares circles fitted on the stem's 7 cm sections locate its surface. Between one and six
branches sprout from those circles' perimeters, one always at 1.3 m, each a segment of random
length (0.15-1 m) and outward orientation, with points scattered uniformly along it no farther
than 2 cm from it. The branched cloud holds 1.91-5.46 times the original number of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from .._typing import FloatArray, RNGLike
from .._validation import check_xyz
from ..errors import InvalidInputError
from ..fit import CircleFit, fit_circle
from ..sections import BREAST_HEIGHT_M, SectionGrid, section_grid
from ..table import Table
from .stems import LABEL_BRANCH, SyntheticStem

#: Largest deviation of a branch's azimuth from the outward normal, degrees.
MAX_AZIMUTH_DEVIATION_DEG = 60.0
#: Range of branch elevation above the horizontal, degrees.
ELEVATION_RANGE_DEG = (-20.0, 60.0)
#: Fewest points a section needs for its circle to locate the surface.
_MIN_SECTION_POINTS = 10


@dataclass(frozen=True)
class BranchedStem:
    """A stem cloud with simulated branches.

    Attributes
    ----------
    xyz : ndarray of shape (n_points, 3)
        The original points followed by the branch points, metres.
    is_branch : ndarray of shape (n_points,), bool
        True for the simulated branch points.
    branches : Table
        One row per branch: ``z_m`` (sprouting height), ``azimuth_deg`` (direction, counted from
        +x towards +y), ``elevation_deg``, ``length_m``, ``n_points``; also ``x0_m, y0_m`` (its
        start on the fitted circle).
    size_ratio : float
        ``len(xyz) / n_original``.
    """

    xyz: FloatArray
    is_branch: np.ndarray
    branches: Table
    size_ratio: float


def _as_range(value: Any, name: str) -> tuple[float, float]:
    """A ``(low, high)`` pair from a number or a pair."""
    lo, hi = (value, value) if np.ndim(value) == 0 else tuple(value)
    if not lo <= hi:
        raise InvalidInputError(f"{name} must be a number or a (low, high) pair, got {value!r}")
    return float(lo), float(hi)


def _surface_circle(
    xy: FloatArray, grid: SectionGrid, members: list[np.ndarray], z_m: float
) -> CircleFit:
    """Least-squares circle of the section nearest to ``z_m`` that has enough points and fits.

    A circle wider than its section's points spread (a near-straight arc of a sparse, one-sided
    section) is not the stem's surface: a branch started on it once began 690 m from its tree.
    """
    for k in np.argsort(np.abs(grid.centers_m - z_m), kind="stable"):
        if len(members[k]) >= _MIN_SECTION_POINTS:
            section = xy[members[k]]
            fit = fit_circle(section, "lsq")
            if fit and fit.radius_m <= np.ptp(section, axis=0).max():
                return fit
    raise InvalidInputError(f"no section of the stem could be fitted near z = {z_m:.2f} m")


def scatter_segments(
    rng: np.random.Generator,
    starts_m: FloatArray,
    azimuth_rad: FloatArray,
    elevation_rad: FloatArray,
    lengths_m: FloatArray,
    counts: np.ndarray,
    max_distance_m: float,
) -> FloatArray:
    """Points uniform along segments and within ``max_distance_m`` of them (uniform in a disc).

    Segment ``i`` starts at ``starts_m[i]`` (x, y, z) and points towards ``azimuth_rad[i]``
    (counted from +x towards +y) and ``elevation_rad[i]`` (above the horizontal, |.| < pi / 2);
    it receives ``counts[i]`` points. Returns shape ``(counts.sum(), 3)``, metres.
    """
    idx = np.repeat(np.arange(len(counts)), counts)
    cos_el = np.cos(elevation_rad)
    u = np.c_[cos_el * np.cos(azimuth_rad), cos_el * np.sin(azimuth_rad), np.sin(elevation_rad)]
    v = np.c_[-np.sin(azimuth_rad), np.cos(azimuth_rad), np.zeros(len(counts))]
    w = np.cross(u, v)
    t = rng.uniform(0, 1, len(idx)) * lengths_m[idx]
    rho = max_distance_m * np.sqrt(rng.uniform(0, 1, len(idx)))
    psi = rng.uniform(0, 2 * np.pi, len(idx))
    return (
        starts_m[idx]
        + t[:, None] * u[idx]
        + (rho * np.cos(psi))[:, None] * v[idx]
        + (rho * np.sin(psi))[:, None] * w[idx]
    )


def add_branches(
    xyz: npt.ArrayLike,
    *,
    rng: RNGLike = None,
    n_branches: int | tuple[int, int] = (1, 6),
    length_m: float | tuple[float, float] = (0.15, 1.0),
    max_distance_m: float = 0.02,
    size_ratio: float | tuple[float, float] = (1.9, 5.5),
    breast_height_m: float = BREAST_HEIGHT_M,
    z_range_m: tuple[float, float] | None = None,
) -> BranchedStem:
    """Add the paper's simulated branches to a stem cloud.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Stem points, metres, z = height above ground; not modified.
    rng : {numpy.random.Generator, int, None}, default=None
        Random source.
    n_branches : int or (int, int), default=(1, 6)
        Number of branches, uniform over the inclusive range; one is always at breast height.
    length_m : float or (float, float), default=(0.15, 1.0)
        Branch length range, metres (uniform).
    max_distance_m : float, default=0.02
        Points lie uniformly in a disc of this radius perpendicular to the branch, metres.
    size_ratio : float or (float, float), default=(1.9, 5.5)
        Size of the branched cloud over the original's (uniform in the range; the paper's
        clouds were 1.91-5.46 times larger). Branch points are split in proportion to length.
    breast_height_m : float, default=1.3
        Height of the branch that is always there, metres.
    z_range_m : (float, float) or None, default=None
        Heights of the other branches (uniform), metres; the stem's z range by default.

    Returns
    -------
    BranchedStem

    References
    ----------
    Prendes, C. et al. MACiF: Morphology-Aware Circle Fit, section 3.3 (branch simulation).

    Examples
    --------
    >>> from macif.simulate import simulate_stem
    >>> stem = simulate_stem(rng=0, height_m=3.0, points_per_m2=2000.0)
    >>> b = add_branches(stem.xyz, rng=1, n_branches=2, size_ratio=3.0)
    >>> len(b.branches), round(b.size_ratio, 3), float(b.branches["z_m"][0])
    (2, 3.0, 1.3)
    """
    pts = check_xyz(xyz, name="stem points")
    if len(pts) < _MIN_SECTION_POINTS:
        raise InvalidInputError(
            f"the stem needs at least {_MIN_SECTION_POINTS} points, got {len(pts)}"
        )
    rng = np.random.default_rng(rng)
    n_lo, n_hi = _as_range(n_branches, "n_branches")
    len_lo, len_hi = _as_range(length_m, "length_m")
    ratio_lo, ratio_hi = _as_range(size_ratio, "size_ratio")
    if n_lo < 1 or ratio_lo < 1 or len_lo <= 0 or max_distance_m < 0:
        raise InvalidInputError(
            "n_branches >= 1, size_ratio >= 1, length_m > 0 and max_distance_m >= 0 are required"
        )
    z_lo, z_hi = (
        (float(pts[:, 2].min()), float(pts[:, 2].max())) if z_range_m is None else z_range_m
    )

    n = int(rng.integers(int(n_lo), int(n_hi) + 1))
    heights = np.r_[breast_height_m, rng.uniform(z_lo, z_hi, n - 1)]
    azimuth_out = rng.uniform(0, 2 * np.pi, n)
    azimuth = azimuth_out + np.radians(
        rng.uniform(-MAX_AZIMUTH_DEVIATION_DEG, MAX_AZIMUTH_DEVIATION_DEG, n)
    )
    elevation = np.radians(rng.uniform(*ELEVATION_RANGE_DEG, n))
    lengths = rng.uniform(len_lo, len_hi, n)
    ratio = rng.uniform(ratio_lo, ratio_hi)
    n_total = round((ratio - 1.0) * len(pts))
    counts = np.diff(np.round(np.r_[0.0, np.cumsum(lengths)] / lengths.sum() * n_total)).astype(
        np.int64
    )

    grid = section_grid(
        float(pts[:, 2].min()), float(pts[:, 2].max()), breast_height_m=breast_height_m
    )
    members = grid.members(pts[:, 2])
    xy = pts[:, :2]
    starts = np.empty((n, 2))
    for i in range(n):
        fit = _surface_circle(xy, grid, members, heights[i])
        starts[i] = fit.center + fit.radius_m * np.array(
            [math.cos(azimuth_out[i]), math.sin(azimuth_out[i])]
        )
    out = scatter_segments(
        rng, np.c_[starts, heights], azimuth, elevation, lengths, counts, max_distance_m
    )

    all_xyz = np.concatenate([pts, out])
    is_branch = np.r_[np.zeros(len(pts), bool), np.ones(len(out), bool)]
    all_xyz.setflags(write=False)
    is_branch.setflags(write=False)
    table = Table(
        {
            "z_m": heights,
            "azimuth_deg": np.degrees(azimuth) % 360.0,
            "elevation_deg": np.degrees(elevation),
            "length_m": lengths,
            "n_points": counts,
            "x0_m": starts[:, 0],
            "y0_m": starts[:, 1],
        }
    )
    return BranchedStem(
        xyz=all_xyz, is_branch=is_branch, branches=table, size_ratio=len(all_xyz) / len(pts)
    )


def with_branches(stem: SyntheticStem, *, rng: RNGLike = None, **options: Any) -> SyntheticStem:
    """The same stem (same truth) with branches added by :func:`add_branches`, labelled 1.

    Examples
    --------
    >>> from macif.simulate import simulate_stem
    >>> stem = with_branches(simulate_stem(rng=0, height_m=3.0, points_per_m2=2000.0), rng=1)
    >>> bool((stem.labels == 1).any())
    True
    """
    branched = add_branches(stem.xyz, rng=rng, **options)
    labels = np.r_[stem.labels, np.full(int(branched.is_branch.sum()), LABEL_BRANCH, np.int8)]
    labels.setflags(write=False)
    params = {**stem.params, "size_ratio": branched.size_ratio}
    return SyntheticStem(branched.xyz, labels, stem.truth, params, stem.name)
