"""Synthetic stems with known truth: taper, butt swell, lean, sweep, ellipses, bark ridges, forks.

The stem is a stack of horizontal cross-sections. The section at height ``z`` (metres above
ground) has the polar shape

``r(theta, z) = R(z) e(theta - theta_e) - ridge_depth_m (1 - cos(n_ridges (theta - theta_r))) / 2``

where ``e`` is the unit ellipse with minor/major ratio ``1 - ellipticity`` and ``R(z)`` is the
major semi-axis: a linear diameter taper times an exponential butt swell, scaled so that the tape
diameter at 1.3 m equals ``dbh_m``. The section centre follows the axis
``(x_m, y_m) + z * tan(lean) * u_lean + sweep_m * sin(pi * z / height_m) * u_sweep``. Lean is a
shear of the stack (sections stay horizontal and keep their shape), which differs from a rigid
rotation by ``1 - cos(lean)`` (< 0.4 % at 5 degrees).

The truth a tape would give is the perimeter of the cross-section's convex hull divided by pi (a
tape spans the bark-ridge crests); the centre is the area centroid of the cross-section.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull

from .._typing import FloatArray, RNGLike
from .._validation import check_positive
from ..errors import InvalidInputError
from ..sections import BREAST_HEIGHT_M, section_grid
from ..table import Table

#: Point labels of the synthetic clouds.
LABEL_STEM, LABEL_BRANCH, LABEL_CLUTTER, LABEL_OUTLIER = 0, 1, 2, 3
#: Polygon vertices per cross-section when the truth is computed numerically.
_N_THETA = 1024
#: Half-width of the sector a one-sided view sees, degrees (``n_views``).
VIEW_HALF_WIDTH_DEG = 60.0
#: Divergence of the two leaders above a fork, degrees from vertical.
FORK_ANGLE_DEG = 15.0
#: Smallest radius the taper may reach, as a fraction of the DBH radius.
_MIN_RADIUS_FRACTION = 0.05
#: Smallest polar radius of a cross-section (deep ridges on a thin top), metres.
_MIN_SECTION_RADIUS_M = 1e-4


@dataclass(frozen=True)
class SyntheticStem:
    """A synthetic stem cloud and its true cross-sections.

    Attributes
    ----------
    xyz : ndarray of shape (n_points, 3)
        Points, metres; z is height above ground.
    labels : ndarray of shape (n_points,), int8
        0 stem surface, 1 branch, 2 clutter/understory, 3 random outlier.
    truth : Table
        One row per section of the breast-height-anchored grid (every 0.035 m) up to the top (or
        the fork): ``z_m, x_m, y_m`` (cross-section centroid), ``diameter_m`` (tape: convex-hull
        perimeter / pi) and ``radius_m`` (``diameter_m / 2``), metres.
    params : dict
        The arguments the stem was made with (``rng`` recorded as ``seed`` when it was an int).
    name : str
        A label for reports.
    """

    xyz: FloatArray
    labels: np.ndarray
    truth: Table
    params: dict[str, Any] = field(default_factory=dict)
    name: str = "stem"

    def _at_breast_height(self, column: str) -> float:
        z = self.truth["z_m"]
        k = np.flatnonzero(np.isclose(z, BREAST_HEIGHT_M, atol=1e-9))
        return float(self.truth[column][k[0]]) if k.size else math.nan

    @property
    def dbh_m(self) -> float:
        """True tape diameter at 1.3 m, metres (NaN if the stem does not reach it)."""
        return self._at_breast_height("diameter_m")

    @property
    def x_m(self) -> float:
        """True stem centre x at 1.3 m, metres."""
        return self._at_breast_height("x_m")

    @property
    def y_m(self) -> float:
        """True stem centre y at 1.3 m, metres."""
        return self._at_breast_height("y_m")


@dataclass(frozen=True)
class _Shape:
    """The geometric model of one stem (everything but the sampling)."""

    scale_m: float
    dbh_m: float
    height_m: float
    taper_m_per_m: float
    butt_swell: float
    butt_swell_height_m: float
    ellipticity: float
    ellipse_azimuth_rad: float
    n_ridges: int
    ridge_depth_m: float
    ridge_phase_rad: float
    base_xy_m: FloatArray
    lean_vector: FloatArray
    sweep_vector_m: FloatArray

    def major_radius(self, z: FloatArray) -> FloatArray:
        """Major semi-axis ``R(z)``, metres."""
        rel = np.maximum(
            1.0 - self.taper_m_per_m * (z - BREAST_HEIGHT_M) / self.dbh_m, _MIN_RADIUS_FRACTION
        )
        swell = 1.0 + self.butt_swell * np.exp(-np.maximum(z, 0.0) / self.butt_swell_height_m)
        return self.scale_m * rel * swell

    def radius(self, theta: FloatArray, z: FloatArray) -> FloatArray:
        """Polar radius of the cross-section at azimuth ``theta`` (rad) and height ``z``, metres."""
        return self.radius_and_slope(theta, z)[0]

    def radius_and_slope(self, theta: FloatArray, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Polar radius (metres) and its derivative with respect to ``theta`` (metres/rad)."""
        phi = theta - self.ellipse_azimuth_rad
        b = 1.0 - self.ellipticity
        cos_phi, sin_phi = np.cos(phi), np.sin(phi)
        denom = (b * cos_phi) ** 2 + sin_phi**2
        major = self.major_radius(z)
        r = major * b / np.sqrt(denom)
        dr = -major * b * (1.0 - b**2) * sin_phi * cos_phi / denom**1.5
        if self.n_ridges and self.ridge_depth_m:
            ridge = self.n_ridges * (theta - self.ridge_phase_rad)
            r = r - self.ridge_depth_m * 0.5 * (1.0 - np.cos(ridge))
            dr = dr - self.ridge_depth_m * 0.5 * self.n_ridges * np.sin(ridge)
        clamped = r < _MIN_SECTION_RADIUS_M
        return np.where(clamped, _MIN_SECTION_RADIUS_M, r), np.where(clamped, 0.0, dr)

    def axis(self, z: FloatArray) -> FloatArray:
        """Axis point (x, y) at each height, metres, shape (n, 2)."""
        bow = np.sin(np.pi * z / self.height_m)
        return self.base_xy_m + z[:, None] * self.lean_vector + bow[:, None] * self.sweep_vector_m

    def sections(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Tape diameters (n,) and centroids (n, 2) of the cross-sections at heights ``z``."""
        theta = np.linspace(0.0, 2 * np.pi, _N_THETA, endpoint=False)
        r = self.radius(theta[None, :], z[:, None])
        px, py = r * np.cos(theta), r * np.sin(theta)
        qx, qy = np.roll(px, -1, axis=1), np.roll(py, -1, axis=1)
        ex, ey = qx - px, qy - py
        perimeter = np.hypot(ex, ey).sum(axis=1)
        # a convex polygon is its own hull; only ridged (non-convex) sections need qhull
        turns = ex * np.roll(ey, -1, axis=1) - ey * np.roll(ex, -1, axis=1)
        for k in np.flatnonzero((turns < 0).any(axis=1)):
            perimeter[k] = _hull_perimeter(np.c_[px[k], py[k]])
        diameters = perimeter / np.pi
        cross = px * qy - qx * py
        area = cross.sum(axis=1) / 2
        cx = ((px + qx) * cross).sum(axis=1) / (6 * area)
        cy = ((py + qy) * cross).sum(axis=1) / (6 * area)
        return diameters, self.axis(z) + np.c_[cx, cy]


def _hull_perimeter(xy: FloatArray) -> float:
    """Perimeter of the convex hull of planar points, metres."""
    v = xy[ConvexHull(xy).vertices]
    return float(np.hypot(*(np.roll(v, -1, axis=0) - v).T).sum())


def _unit(azimuth_rad: float) -> FloatArray:
    return np.array([math.cos(azimuth_rad), math.sin(azimuth_rad)])


def _surface_points(
    shape: _Shape,
    rng: np.random.Generator,
    *,
    z_lo: float,
    z_hi: float,
    points_per_m2: float,
    density_decay_per_m: float,
    radius_factor: float = 1.0,
    offset_m: Any = None,
) -> tuple[FloatArray, FloatArray]:
    """Points uniform on the lateral surface between two heights, and their outward azimuths.

    Rejection sampling on ``(theta, z)`` with weight ``|dp/dtheta| * exp(-decay * z)``, so the
    density is ``points_per_m2`` per square metre of bark, decaying with height.
    ``offset_m(z)`` (optional) shifts the axis, shape (n, 2); ``radius_factor`` scales the section.
    """
    if z_hi <= z_lo:
        return np.empty((0, 3)), np.empty(0)

    def weight(theta: FloatArray, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        r, dr = shape.radius_and_slope(theta, z)
        return np.hypot(r, dr) * radius_factor * np.exp(-density_decay_per_m * z), r * radius_factor

    grid_t, grid_z = np.meshgrid(np.linspace(0, 2 * np.pi, 1024), np.linspace(z_lo, z_hi, 64))
    w_max = 1.05 * float(weight(grid_t, grid_z)[0].max())
    n_candidates = rng.poisson(points_per_m2 * 2 * np.pi * w_max * (z_hi - z_lo))
    theta = rng.uniform(0, 2 * np.pi, n_candidates)
    z = rng.uniform(z_lo, z_hi, n_candidates)
    w, r = weight(theta, z)
    keep = rng.uniform(0, w_max, n_candidates) < w
    theta, z, r = theta[keep], z[keep], r[keep]
    centre = shape.axis(z)
    if offset_m is not None:
        centre = centre + offset_m(z)
    xyz = np.empty((len(z), 3))
    xyz[:, 0] = centre[:, 0] + r * np.cos(theta)
    xyz[:, 1] = centre[:, 1] + r * np.sin(theta)
    xyz[:, 2] = z
    return xyz, theta


def _visible(
    theta: FloatArray, rng: np.random.Generator, occluded_sector_deg: float, n_views: int | None
) -> np.ndarray:
    """Mask of points kept after removing an occluded sector and keeping one-sided views."""
    keep = np.ones(len(theta), dtype=bool)
    if occluded_sector_deg > 0:
        centre = rng.uniform(0, 2 * np.pi)
        keep &= (
            np.abs(np.angle(np.exp(1j * (theta - centre)))) > np.radians(occluded_sector_deg) / 2
        )
    if n_views is not None:
        views = rng.uniform(0, 2 * np.pi, n_views)
        seen = np.zeros(len(theta), dtype=bool)
        for v in views:
            seen |= np.abs(np.angle(np.exp(1j * (theta - v)))) <= np.radians(VIEW_HALF_WIDTH_DEG)
        keep &= seen
    return keep


def _clutter(
    rng: np.random.Generator,
    n_points: int,
    centre_xy: FloatArray,
    z_lo: float,
    z_hi: float,
    radius_m: float,
) -> FloatArray:
    """``n_points`` in 3-6 Gaussian blobs (shrubs, crown fragments) 0.3-1.5 m beside the stem."""
    n_blobs = int(rng.integers(3, 7))
    azimuth = rng.uniform(0, 2 * np.pi, n_blobs)
    distance = radius_m + rng.uniform(0.3, 1.5, n_blobs)
    centres = np.c_[
        centre_xy[0] + distance * np.cos(azimuth),
        centre_xy[1] + distance * np.sin(azimuth),
        rng.uniform(z_lo, z_hi, n_blobs),
    ]
    sigma = rng.uniform(0.1, 0.3, n_blobs)
    blob = rng.integers(0, n_blobs, n_points)
    return centres[blob] + rng.normal(size=(n_points, 3)) * sigma[blob, None]


def _fork(
    shape: _Shape,
    rng: np.random.Generator,
    top: float,
    height_m: float,
    points_per_m2: float,
    density_decay_per_m: float,
) -> list[tuple[FloatArray, FloatArray]]:
    """Bark points of the two fork stems from ``top`` to ``height_m``: each of radius
    ``R / sqrt(2)``, leaving the axis at :data:`FORK_ANGLE_DEG` on opposite sides."""
    fork_dir = _unit(rng.uniform(0, 2 * np.pi))
    spread = math.tan(math.radians(FORK_ANGLE_DEG))
    r_fork = float(shape.major_radius(np.array([top]))[0]) / math.sqrt(2)
    parts = []
    for sign in (1.0, -1.0):

        def offset(z: FloatArray, sign: float = sign) -> FloatArray:
            return sign * (r_fork + (z - top) * spread)[:, None] * fork_dir

        parts.append(
            _surface_points(
                shape,
                rng,
                z_lo=top,
                z_hi=height_m,
                points_per_m2=points_per_m2,
                density_decay_per_m=density_decay_per_m,
                radius_factor=1 / math.sqrt(2),
                offset_m=offset,
            )
        )
    return parts


def _with_clutter_and_outliers(
    stem: FloatArray,
    shape: _Shape,
    rng: np.random.Generator,
    clutter_points: int,
    outlier_fraction: float,
    z_min_m: float,
    height_m: float,
) -> tuple[FloatArray, np.ndarray]:
    """The stem points followed by clutter and uniform outliers, and the label of each."""
    chunks = [stem]
    if clutter_points:
        centre = shape.axis(np.array([BREAST_HEIGHT_M]))[0]
        chunks.append(_clutter(rng, clutter_points, centre, z_min_m, height_m, shape.scale_m))
    n_out = round(outlier_fraction * len(stem))
    if n_out:
        margin = np.array([0.5, 0.5, 0.0])
        box_lo, box_hi = stem.min(axis=0) - margin, stem.max(axis=0) + margin
        chunks.append(rng.uniform(box_lo, box_hi, size=(n_out, 3)))
    labels = np.concatenate(
        [
            np.full(len(stem), LABEL_STEM, np.int8),
            np.full(clutter_points, LABEL_CLUTTER, np.int8),
            np.full(n_out, LABEL_OUTLIER, np.int8),
        ]
    )
    return (np.concatenate(chunks) if len(chunks) > 1 else stem), labels


def simulate_stem(
    *,
    rng: RNGLike = None,
    dbh_m: float = 0.30,
    height_m: float = 12.0,
    points_per_m2: float = 8000.0,
    noise_m: float = 0.003,
    taper_m_per_m: float = 0.012,
    butt_swell: float = 0.15,
    butt_swell_height_m: float = 0.8,
    lean_deg: float = 0.0,
    lean_azimuth_deg: float = 0.0,
    sweep_m: float = 0.0,
    ellipticity: float = 0.0,
    bark_ridges: int = 0,
    ridge_depth_m: float = 0.0,
    density_decay_per_m: float = 0.0,
    occluded_sector_deg: float = 0.0,
    n_views: int | None = None,
    outlier_fraction: float = 0.0,
    clutter_points: int = 0,
    fork_height_m: float | None = None,
    x_m: float = 0.0,
    y_m: float = 0.0,
    z_min_m: float = 0.0,
) -> SyntheticStem:
    """A synthetic stem cloud between ``z_min_m`` and ``height_m`` with its true sections.

    Parameters
    ----------
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; the same seed gives the same cloud.
    dbh_m : float, default=0.30
        Tape diameter at 1.3 m, metres, butt swell, ellipticity and ridges included.
    height_m : float, default=12.0
        Top of the stem, metres above ground.
    points_per_m2 : float, default=8000.0
        Surface density at the ground, points per square metre of bark.
    noise_m : float, default=0.003
        Standard deviation of the Gaussian radial noise, metres.
    taper_m_per_m : float, default=0.012
        Loss of diameter per metre of height, metres per metre.
    butt_swell, butt_swell_height_m : float, default=0.15, 0.8
        Radius factor ``1 + butt_swell * exp(-z / butt_swell_height_m)``.
    lean_deg, lean_azimuth_deg : float, default=0.0
        Tilt of the axis from vertical and its direction (counted from +x towards +y), degrees.
    sweep_m : float, default=0.0
        Bow: horizontal offset ``sweep_m * sin(pi z / height_m)`` towards a random azimuth, metres.
    ellipticity : float, default=0.0
        ``1 - b / a`` of the elliptical sections (random major-axis azimuth).
    bark_ridges : int, default=0
        Number of radial cosine ridges around the section.
    ridge_depth_m : float, default=0.0
        Crest-to-valley depth of the ridges, metres.
    density_decay_per_m : float, default=0.0
        Density falls as ``exp(-density_decay_per_m * z)``, per metre.
    occluded_sector_deg : float, default=0.0
        Width of a sector (random azimuth) with no points, degrees.
    n_views : int or None, default=None
        If 1 or 2, keep only points facing that many random viewing directions (within
        +-60 degrees of each); None sees all sides.
    outlier_fraction : float, default=0.0
        Uniform random outliers, as a fraction of the stem points, in the stem's box widened by
        0.5 m.
    clutter_points : int, default=0
        Points in understory/crown-like Gaussian blobs beside the stem.
    fork_height_m : float or None, default=None
        Above it the stem splits into two leaders (same cross-sectional area each half of the
        original); the truth stops at the fork.
    x_m, y_m : float, default=0.0
        Axis position at the ground, metres.
    z_min_m : float, default=0.0
        Lowest point height, metres.

    Returns
    -------
    SyntheticStem

    Examples
    --------
    >>> stem = simulate_stem(rng=0, height_m=3.0, points_per_m2=2000.0)
    >>> round(stem.dbh_m, 6)
    0.3
    """
    params = {k: v for k, v in locals().items() if k != "rng"}
    params["seed"] = rng if isinstance(rng, int) else None
    dbh_m = check_positive(dbh_m, "dbh_m")
    height_m = check_positive(height_m, "height_m")
    check_positive(butt_swell_height_m, "butt_swell_height_m")
    if points_per_m2 < 0 or noise_m < 0 or not 0 <= ellipticity < 1 or outlier_fraction < 0:
        raise InvalidInputError(
            "points_per_m2, noise_m, outlier_fraction must be >= 0 and ellipticity in [0, 1); got "
            f"{points_per_m2}, {noise_m}, {outlier_fraction}, {ellipticity}"
        )
    if n_views not in (None, 1, 2):
        raise InvalidInputError(f"n_views must be None, 1 or 2, got {n_views!r}")
    if z_min_m >= height_m:
        raise InvalidInputError(f"z_min_m ({z_min_m}) must be below height_m ({height_m})")
    rng = np.random.default_rng(rng)
    shape = _Shape(
        scale_m=dbh_m / 2,
        dbh_m=dbh_m,
        height_m=height_m,
        taper_m_per_m=float(taper_m_per_m),
        butt_swell=float(butt_swell),
        butt_swell_height_m=float(butt_swell_height_m),
        ellipticity=float(ellipticity),
        ellipse_azimuth_rad=rng.uniform(0, np.pi),
        n_ridges=int(bark_ridges),
        ridge_depth_m=float(ridge_depth_m),
        ridge_phase_rad=rng.uniform(0, 2 * np.pi),
        base_xy_m=np.array([x_m, y_m], dtype=np.float64),
        lean_vector=math.tan(math.radians(lean_deg)) * _unit(math.radians(lean_azimuth_deg)),
        sweep_vector_m=sweep_m * _unit(rng.uniform(0, 2 * np.pi)),
    )
    # scale R(z) so the tape diameter at breast height is dbh_m (fixed point; converges at once
    # for smooth sections, in a few steps with ridges)
    for _ in range(4):
        tape = shape.sections(np.array([BREAST_HEIGHT_M]))[0][0]
        shape = dataclasses.replace(shape, scale_m=shape.scale_m * dbh_m / tape)

    top = height_m if fork_height_m is None else min(float(fork_height_m), height_m)
    parts = [
        _surface_points(
            shape,
            rng,
            z_lo=z_min_m,
            z_hi=top,
            points_per_m2=points_per_m2,
            density_decay_per_m=density_decay_per_m,
        )
    ]
    if top < height_m:
        parts += _fork(shape, rng, top, height_m, points_per_m2, density_decay_per_m)
    stem = np.concatenate([p[0] for p in parts])
    theta = np.concatenate([p[1] for p in parts])
    if noise_m > 0:
        e = rng.normal(0.0, noise_m, len(stem))
        stem[:, 0] += e * np.cos(theta)
        stem[:, 1] += e * np.sin(theta)
    stem = stem[_visible(theta, rng, occluded_sector_deg, n_views)]

    xyz, labels = _with_clutter_and_outliers(
        stem, shape, rng, int(clutter_points), outlier_fraction, z_min_m, height_m
    )
    xyz.setflags(write=False)
    labels.setflags(write=False)

    z_sec = section_grid(z_min_m, top).centers_m
    diameters, centres = shape.sections(z_sec)
    truth = Table(
        {
            "z_m": z_sec,
            "x_m": centres[:, 0],
            "y_m": centres[:, 1],
            "diameter_m": diameters,
            "radius_m": diameters / 2,
        }
    )
    return SyntheticStem(xyz=xyz, labels=labels, truth=truth, params=params)
