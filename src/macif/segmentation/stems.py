"""Stem detection in a height stripe: voxels, verticality, clusters, axes.

The steps follow 3DFin's stripe detection (Laino et al. 2024; ``docs/algorithms.md`` §7) re-implemented from its
description, with every size derived from the measured point spacing instead of fixed numbers, so
a 1 cm TLS cloud and a noisy 3 cm UAV photogrammetry cloud run with the same defaults:

1. points between ``stripe_m`` above ground, voxelised (voxel from the spacing);
2. verticality ``1 - |n_z|`` of every voxel, ``n`` the normal of its neighbourhood's PCA;
3. connected components of the vertical voxels on a radius graph;
4. pieces of one stem joined (axes within a few centimetres, then circle centres that agree);
5. a robust line through each stem, placed at 1.3 m on the centre of a circle fitted to its
   points there (one-sided stems have their centroid off the axis), and checks of height,
   size, tilt and shape that reject branches and shrubs.

References
----------
Laino, D., Cabo, C., Prendes, C., Janvier, R., Ordonez, C., Nikonovas, T., Doerr, S.,
Santin, C. (2024). 3DFin: a software for automated 3D forest inventories from terrestrial point
clouds. Forestry 97(4), 479-496. https://doi.org/10.1093/forestry/cpae020
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .._arrays import column_max, column_min
from .._interrupts import interrupts_deferred
from .._seeds import POSITION_CELL_M, position_cell
from .._typing import FloatArray, RNGLike
from .._validation import check_in_range, check_per_point, check_positive, check_xyz
from ..errors import InvalidInputError, NoTreesFoundError
from ..fit import fit_circle
from ..isolation import isolate_stem
from ..parallel import cpu_threads, thread_map
from ..robust import MAD_NORMAL_SCALE

logger = logging.getLogger(__name__)

__all__ = ["StemAxis", "detect_stems", "estimate_density", "load_kernel"]

#: Height above ground of the axis position reported for each stem, metres (breast height).
AXIS_HEIGHT_M = 1.3
#: Points within this height of the ground count as ground in :func:`estimate_density`, metres.
GROUND_BAND_M = 0.1
#: Cell side of the footprints in :func:`estimate_density`, metres.
FOOTPRINT_CELL_M = 0.5
#: Stripe points whose nearest-neighbour distance is measured (evenly strided), at most.
N_SPACING_SAMPLE = 20_000
#: Default voxel = this many point spacings, clipped to ``VOXEL_RANGE_M``.
VOXEL_PER_SPACING = 2.0
VOXEL_RANGE_M = (0.03, 0.06)
#: Neighbourhood of the verticality PCA: radius (m, at least, or 3 voxels) and neighbours.
PCA_RADIUS_MIN_M = 0.1
PCA_NEIGHBOURS = 24
#: Points per block of the verticality's covariances (blocks run on threads; memory bound).
VERTICALITY_BLOCK = 16_384
#: Half height of the slab around 1.3 m whose points are circle-fitted, metres.
SLAB_HALF_M = 0.3
#: Largest plausible stem radius, metres; a circle fit larger than this is a shrub or a wall.
MAX_RADIUS_M = 1.0
#: A stem's circle may not have an RMSE above this share of its radius.
MAX_RELATIVE_RMSE = 0.35
#: Pieces steeper than this from vertical are branches, not pieces of stems (degrees).
MAX_PIECE_TILT_DEG = 60.0
#: Points given to the circle fit of one stem, at most (random subsample beyond).
MAX_FIT_POINTS = 3000
#: Candidates with at least this many points whose circle is not clean are placed by stem
#: isolation; clean means an RMSE of at most this share of the radius and an axis within this
#: many degrees of the vertical.
ISOLATE_MIN_POINTS = 500
CLEAN_RELATIVE_RMSE = 0.1
CLEAN_TILT_DEG = 8.0
#: Cell of the position grid that seeds each candidate's circle fit, metres.
POSITION_SEED_CELL_M = POSITION_CELL_M


@dataclass(frozen=True)
class StemAxis:
    """A detected stem: a straight axis through its stripe, placed at 1.3 m above ground.

    Attributes
    ----------
    stem_id : int
        1 to the number of stems, in order of decreasing ``n_points``.
    x_m, y_m : float
        Axis position 1.3 m above ground (the centre of the stem's circle there), metres, in the
        frame of the detection's ``xyz``.
    direction : ndarray of shape (3,)
        Unit vector along the axis, pointing up.
    n_points : int
        Points of the stem in the stripe.
    z_min_m, z_max_m : float
        Height above ground of the lowest and highest of those points, metres.
    radius_hint_m : float
        Radius of the circle fitted at 1.3 m, metres (rough: a few centimetres off is normal).
    tilt_deg : float
        Angle of the axis from the vertical, degrees.
    z_m : float
        Elevation of the point ``(x_m, y_m)`` in the frame of ``xyz`` (ground + 1.3 m), metres.
    """

    stem_id: int
    x_m: float
    y_m: float
    direction: FloatArray
    n_points: int
    z_min_m: float
    z_max_m: float
    radius_hint_m: float
    tilt_deg: float
    z_m: float

    def xy_at(self, z_m: npt.ArrayLike) -> FloatArray:
        """Planar position of the axis at elevations ``z_m`` (frame of ``xyz``), shape (n, 2).

        Examples
        --------
        >>> axis = StemAxis(1, 0.0, 0.0, np.array([0.6, 0.0, 0.8]), 10, 0.7, 2.7, 0.1, 36.9, 1.3)
        >>> axis.xy_at([2.1]).round(6).tolist()
        [[0.6, 0.0]]
        """
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)
        step = (z - self.z_m) / self.direction[2]
        return np.c_[self.x_m + step * self.direction[0], self.y_m + step * self.direction[1]]


def _check_stripe(stripe_m: tuple[float, float]) -> tuple[float, float]:
    low, high = (float(v) for v in stripe_m)
    if not (np.isfinite(low) and np.isfinite(high) and 0 <= low < high):
        raise InvalidInputError(
            f"stripe_m must be (low, high) with 0 <= low < high, got {stripe_m}"
        )
    if not low <= AXIS_HEIGHT_M <= high:
        raise InvalidInputError(
            f"stripe_m must contain the axis height {AXIS_HEIGHT_M} m, got {stripe_m}"
        )
    return low, high


#: Fewest points in the stripe for :func:`detect_stems` to search it.
MIN_STRIPE_POINTS = 10


def stripe_mask(hag: npt.ArrayLike, stripe_m: tuple[float, float]) -> np.ndarray:
    """Which points lie in the height stripe ``stripe_m`` (low <= height < high, metres above
    ground) that :func:`detect_stems` searches."""
    low, high = _check_stripe(stripe_m)
    hag = np.asarray(hag)
    return (hag >= low) & (hag < high)  # type: ignore[no-any-return]


def _footprint_m2(xy: FloatArray) -> float:
    """Area of the ``FOOTPRINT_CELL_M`` cells holding at least one point, m²."""
    if len(xy) == 0:
        return 0.0
    ij = np.floor((xy - column_min(xy)) / FOOTPRINT_CELL_M).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    return len(np.unique(key)) * FOOTPRINT_CELL_M**2


def _median_spacing(points: FloatArray) -> float:
    """Median distance from (up to ``N_SPACING_SAMPLE``) points to their nearest neighbour, m."""
    if len(points) < 2:
        return float("nan")
    sample = np.unique(
        np.linspace(0, len(points) - 1, min(len(points), N_SPACING_SAMPLE)).astype(int)
    )
    # imported here: a pool worker that only fits stems does without scipy.spatial
    from scipy.spatial import cKDTree

    with interrupts_deferred():  # its threads outlive an interrupted join
        distance, _ = cKDTree(points).query(points[sample], k=2, workers=cpu_threads())
    nearest = distance[:, 1]
    positive = nearest[nearest > 0]
    return float(np.median(positive)) if len(positive) else 0.0


def estimate_density(
    xyz: npt.ArrayLike, hag: npt.ArrayLike, *, stripe_m: tuple[float, float] = (0.7, 2.7)
) -> dict[str, float]:
    """Measured point density of a plot: the facts the detection defaults are derived from.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres.
    hag : array-like of shape (n_points,)
        Height above ground, metres.
    stripe_m : (float, float), default=(0.7, 2.7)
        Height range of the stem stripe, metres above ground.

    Returns
    -------
    dict
        ``n_points``; ``footprint_m2`` (area of the 0.5 m cells holding points);
        ``ground_points_per_m2`` (points within 0.1 m of the ground per m² of footprint);
        ``n_stripe_points``; ``stripe_points_per_m3`` (per m³ of the stripe over the stripe
        points' own footprint); ``stripe_spacing_m`` (median nearest-neighbour distance in the
        stripe, NaN with fewer than 2 points).
    """
    xyz = check_xyz(xyz)
    hag = check_per_point(hag, len(xyz), "hag", "height")
    low, high = _check_stripe(stripe_m)
    footprint = _footprint_m2(xyz[:, :2])
    n_ground = int((np.abs(hag) <= GROUND_BAND_M).sum())
    stripe = xyz[stripe_mask(hag, stripe_m)]
    stripe_volume = _footprint_m2(stripe[:, :2]) * (high - low)
    return {
        "n_points": len(xyz),
        "footprint_m2": footprint,
        "ground_points_per_m2": n_ground / footprint if footprint else 0.0,
        "n_stripe_points": len(stripe),
        "stripe_points_per_m3": len(stripe) / stripe_volume if stripe_volume else 0.0,
        "stripe_spacing_m": _median_spacing(stripe),
    }


def _voxelise(points: FloatArray, voxel_m: float) -> tuple[FloatArray, np.ndarray, np.ndarray]:
    """Voxel centroids (of all columns; voxels from the first three), the voxel of every point
    and the point count of every voxel."""
    # a lattice anchored at the frame's origin, not at the data's minimum, so a tile (window)
    # of a cloud voxelises its points exactly as the whole cloud does
    ijk = np.floor(points[:, :3] / voxel_m).astype(np.int64)
    ijk -= column_min(ijk)
    size = column_max(ijk) + 1
    key = (ijk[:, 0] * size[1] + ijk[:, 1]) * size[2] + ijk[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.empty((len(counts), points.shape[1]))
    for column in range(points.shape[1]):
        centroids[:, column] = np.bincount(inverse, weights=points[:, column]) / counts
    return centroids, inverse, counts


def _verticality(points: FloatArray, radius_m: float) -> FloatArray:
    """``1 - |n_z|`` of every point, ``n`` the smallest-variance direction of its neighbours.

    Neighbourhoods are the ``PCA_NEIGHBOURS`` nearest points within ``radius_m``; points with
    fewer than 5 neighbours get 0. Blocks of ``VERTICALITY_BLOCK`` points run on threads (the
    compiled kernel releases the GIL).
    """
    from scipy.spatial import cKDTree

    points = np.ascontiguousarray(points, dtype=np.float64)
    k = min(PCA_NEIGHBOURS, len(points))
    with interrupts_deferred():  # its threads outlive an interrupted join
        distance, index = cKDTree(points).query(
            points, k=k, distance_upper_bound=radius_m, workers=cpu_threads()
        )
    distance, index = distance.reshape(len(points), k), index.reshape(len(points), k)
    blocks = [
        (points, distance[i : i + VERTICALITY_BLOCK], index[i : i + VERTICALITY_BLOCK], i)
        for i in range(0, len(points), VERTICALITY_BLOCK)
    ]
    return np.concatenate(thread_map(_block_verticality, blocks)) if blocks else np.zeros(0)


def _block_verticality(
    points: FloatArray, distance: FloatArray, index: np.ndarray, first: int
) -> FloatArray:
    """:func:`_verticality` of the points ``first, first + 1, ...`` whose neighbours' distances
    and indices (``cKDTree.query``, ``inf`` and ``len(points)`` past the radius) are given
    (compiled: :func:`macif.segmentation._stems_kernel.block_verticality`)."""
    from ._stems_kernel import block_verticality

    return block_verticality(points, distance, index, first)  # type: ignore[no-any-return]


def load_kernel() -> None:
    """Load what the stem detection loads on its first call, ahead of it: the compiled
    verticality kernel (compiled, the first time on a machine), with a call on one point, and
    scipy's neighbour search and connected components.

    A plot's pool worker runs it before its first task, the detection: imported there, on the
    critical path, scipy's modules took ~0.1 s of it (``macif run --workers 2`` on the 30 m TLS
    plot: detection 0.41 s against 0.52 s, traced).
    """
    # what _verticality, _median_spacing and _pieces import
    import scipy.sparse.csgraph
    import scipy.spatial  # noqa: F401

    one = np.zeros((1, 3))
    _block_verticality(one, np.zeros((1, 1)), np.zeros((1, 1), dtype=np.intp), 0)


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = np.arange(n)

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = int(self.parent[i])
        return i

    def union(self, i: int, j: int) -> None:
        self.parent[self.find(i)] = self.find(j)

    def groups(self) -> list[np.ndarray]:
        roots = np.array([self.find(i) for i in range(len(self.parent))])
        return [np.flatnonzero(roots == r) for r in np.unique(roots)]


def _line(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Centroid and unit direction (z up) of the principal axis, refitted without outliers.

    Points farther from the first line than the median distance plus 3 normal-scaled MADs are
    dropped before the second fit.
    """
    centroid = points.mean(axis=0)
    direction = np.linalg.svd(points - centroid, full_matrices=False)[2][0]
    offsets = points - centroid
    distance = np.linalg.norm(offsets - np.outer(offsets @ direction, direction), axis=1)
    median = np.median(distance)
    keep = distance <= median + 3 * MAD_NORMAL_SCALE * np.median(np.abs(distance - median)) + 1e-9
    if keep.sum() >= 3:
        centroid = points[keep].mean(axis=0)
        direction = np.linalg.svd(points[keep] - centroid, full_matrices=False)[2][0]
    return centroid, direction if direction[2] >= 0 else -direction


@dataclass
class _Candidate:
    """One stem candidate: a group of stripe voxels, its axis and its circle at 1.3 m."""

    voxels: np.ndarray
    n_voxels: int
    n_points: int
    z_min_m: float
    z_max_m: float
    centre: FloatArray  # axis point at the target elevation, (3,)
    direction: FloatArray
    tilt_deg: float
    radius_m: float = float("nan")
    rmse_m: float = float("nan")


def _plane_basis(direction: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors perpendicular to ``direction`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(direction, u)


class _StripeStems:
    """Stem candidates of one stripe: the voxels, their points, and how to describe a group."""

    def __init__(
        self,
        points: FloatArray,
        hag: FloatArray,
        voxel_of_point: np.ndarray,
        vox: FloatArray,
        vox_hag: FloatArray,
        vox_counts: np.ndarray,
        entropy: int,
    ) -> None:
        self.points, self.hag = points, hag
        self.vox, self.vox_hag, self.vox_counts = vox, vox_hag, vox_counts
        order = np.argsort(voxel_of_point, kind="stable")
        self.point_order = order
        self.point_start = np.r_[0, np.cumsum(vox_counts)]
        self.entropy = entropy

    def points_of(self, voxels: np.ndarray) -> np.ndarray:
        """Indices of the stripe points that fall in ``voxels``."""
        starts, stops = self.point_start[voxels], self.point_start[voxels + 1]
        lengths = stops - starts
        flat = np.repeat(starts - np.r_[0, np.cumsum(lengths)[:-1]], lengths)
        return self.point_order[flat + np.arange(lengths.sum())]  # type: ignore[no-any-return]

    def describe(self, voxels: np.ndarray, *, with_circle: bool) -> _Candidate | None:
        """Axis (and circle) of a group of voxels; None when it is too flat to have an axis."""
        vox = self.vox[voxels]
        if len(vox) < 3:
            return None
        centroid, direction = _line(vox)
        if direction[2] < np.cos(np.radians(MAX_PIECE_TILT_DEG)):
            return None
        ground = float(np.median(vox[:, 2] - self.vox_hag[voxels]))
        target = ground + AXIS_HEIGHT_M
        centre = centroid + direction * (target - centroid[2]) / direction[2]
        vox_hag = self.vox_hag[voxels]
        candidate = _Candidate(
            voxels=voxels,
            n_voxels=len(voxels),
            n_points=int(self.vox_counts[voxels].sum()),
            z_min_m=float(vox_hag.min()),
            z_max_m=float(vox_hag.max()),
            centre=centre,
            direction=direction,
            tilt_deg=float(np.degrees(np.arccos(np.clip(direction[2], -1.0, 1.0)))),
        )
        if with_circle:
            self._fit_circle(candidate, target)
        return candidate

    def _fit_circle(self, candidate: _Candidate, target_z: float) -> None:
        """Place ``candidate`` on its stem: centre (and, when isolated, axis) at 1.3 m.

        First a HyperRLTS circle through its points near 1.3 m. When that circle is not clean
        (RMSE above ``CLEAN_RELATIVE_RMSE`` of its radius, or the voxels' axis tilted more than
        ``CLEAN_TILT_DEG``: what whorls of branches do to a stem's voxels) and the candidate has
        at least ``ISOLATE_MIN_POINTS`` points, it is isolated (:func:`macif.isolation.isolate_stem`):
        where its surface normals meet, slab after slab, is the stem, and the isolated centre
        line replaces the voxels' principal axis. A clean stem skips that cost.
        """
        idx = self.points_of(candidate.voxels)
        # the candidate's own generator, seeded by where it is: the same stem gets the same
        # circle whatever else the cloud (or a tile of it) holds
        cell = position_cell(candidate.centre[:2])
        rng = np.random.default_rng([self.entropy, *(c + 2**40 for c in cell)])
        self._place_by_circle(candidate, idx, target_z, rng)
        clean = (
            candidate.rmse_m <= CLEAN_RELATIVE_RMSE * candidate.radius_m
            and candidate.tilt_deg <= CLEAN_TILT_DEG
        )
        if not clean and len(idx) >= ISOLATE_MIN_POINTS:
            self._place_isolated(candidate, idx, target_z, rng)

    def _place_by_circle(
        self, candidate: _Candidate, idx: np.ndarray, target_z: float, rng: np.random.Generator
    ) -> None:
        """Centre, radius and RMSE of ``candidate`` from a HyperRLTS circle near 1.3 m."""
        pts = self.points[idx]
        d = candidate.direction
        along = (pts - candidate.centre) @ d
        near = np.abs(along) <= SLAB_HALF_M
        if near.sum() >= 20:
            pts = pts[near]
        if len(pts) > MAX_FIT_POINTS:
            pts = pts[rng.choice(len(pts), MAX_FIT_POINTS, replace=False)]
        u, v = _plane_basis(d)
        offsets = pts - candidate.centre
        fit = fit_circle(np.c_[offsets @ u, offsets @ v], "hyper_rlts", seed=rng)
        if not fit.success or not fit.radius_m < MAX_RADIUS_M:
            return
        centre = candidate.centre + fit.x_m * u + fit.y_m * v
        candidate.centre = centre + d * (target_z - centre[2]) / d[2]
        candidate.radius_m, candidate.rmse_m = fit.radius_m, fit.rmse_m

    def _place_isolated(
        self, candidate: _Candidate, idx: np.ndarray, target_z: float, rng: np.random.Generator
    ) -> bool:
        """Centre, axis, radius and RMSE of ``candidate`` from its isolated stem (False: none)."""
        pts, hag = self.points[idx], self.hag[idx]
        iso = isolate_stem(np.c_[pts[:, :2], hag], breast_height_m=AXIS_HEIGHT_M, r_max_m=MAX_RADIUS_M, rng=rng)
        if not iso.found:
            return False
        cx, cy, r = (float(v[0]) for v in iso.circle_at(np.array([AXIS_HEIGHT_M])))
        _, sx, _, sy = iso.centre_line
        direction = np.array([sx, sy, 1.0]) / math.sqrt(1.0 + sx * sx + sy * sy)
        candidate.centre = np.array([cx, cy, target_z])
        candidate.direction = direction
        candidate.tilt_deg = float(np.degrees(np.arccos(direction[2])))
        near = np.abs(hag - AXIS_HEIGHT_M) <= SLAB_HALF_M
        ax, ay, ar = iso.circle_at(hag[near])
        resid = np.hypot(pts[near, 0] - ax, pts[near, 1] - ay) - ar
        band = np.abs(resid) <= max(0.35 * r, 0.03)
        candidate.radius_m = r
        candidate.rmse_m = float(np.sqrt(np.mean(resid[band] ** 2))) if band.any() else math.nan
        return True


def _merge(candidates: list[_Candidate], distance_m: FloatArray | float) -> list[np.ndarray]:
    """Groups of candidate indices whose axis points at 1.3 m are closer than ``distance_m``.

    ``distance_m`` is a scalar or an (n, n) matrix of per-pair thresholds.
    """
    centres = np.array([c.centre[:2] for c in candidates]).reshape(-1, 2)
    gap = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=-1)
    union = _UnionFind(len(candidates))
    for i, j in zip(*np.nonzero(np.triu(gap < distance_m, k=1))):
        union.union(int(i), int(j))
    return union.groups()


def detect_stems(
    xyz: npt.ArrayLike,
    hag: npt.ArrayLike,
    *,
    stripe_m: tuple[float, float] = (0.7, 2.7),
    voxel_m: float | None = None,
    verticality_min: float = 0.7,
    min_points: int | None = None,
    min_height_fraction: float = 0.6,
    max_tilt_deg: float = 25.0,
    rng: RNGLike = None,
) -> list[StemAxis]:
    """Detect tree stems in a stripe of heights above ground.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres.
    hag : array-like of shape (n_points,)
        Height above ground of every point, metres.
    stripe_m : (float, float), default=(0.7, 2.7)
        Heights above ground of the stripe, metres (the MACiF paper used a 2 m stripe; 3DFin's
        default is 0.7-3.5 m). Must contain 1.3 m.
    voxel_m : float, optional
        Voxel side, metres; default twice the median point spacing in the stripe, clipped to
        0.03-0.06 m.
    verticality_min : float, default=0.7
        Voxels less vertical than this (``1 - |n_z|``, 1 for a vertical surface) are dropped
        (3DFin's value).
    min_points : int, optional
        Fewest vertical voxels of a stem; default: half the voxels of a 10 cm wide strip over
        ``min_height_fraction`` of the stripe, so it follows the voxel size.
    min_height_fraction : float, default=0.6
        A stem's voxels must span at least this share of the stripe's height (3DFin: 0.7).
    max_tilt_deg : float, default=25.0
        Largest angle of a stem's axis from the vertical, degrees (3DFin's ``maximum_dev``).
    rng : {numpy.random.Generator, int, None}, default=None
        Random source of the robust circle fits; an int is a seed.

    Returns
    -------
    list of StemAxis
        Ordered by decreasing number of points, ``stem_id`` 1 to n.

    Raises
    ------
    NoTreesFoundError
        When no stem passes; the message gives the measured density, the clusters found, why
        they were rejected, and which parameter to change.
    """
    xyz = check_xyz(xyz)
    hag = check_per_point(hag, len(xyz), "hag", "height")
    low, high = _check_stripe(stripe_m)
    check_in_range(verticality_min, "verticality_min", 0, 1, include_high=False)
    check_in_range(min_height_fraction, "min_height_fraction", 0, 1)
    max_tilt_deg = check_positive(max_tilt_deg, "max_tilt_deg")
    rng = np.random.default_rng(rng)

    in_stripe = stripe_mask(hag, stripe_m)
    points, points_hag = xyz[in_stripe], hag[in_stripe]
    if len(points) < MIN_STRIPE_POINTS:
        raise NoTreesFoundError(
            f"no stems found: {len(points)} points lie {low:g}-{high:g} m above ground (heights "
            f"of the cloud span {hag.min():.2f} to {hag.max():.2f} m); check the height above "
            "ground (is the ground in the cloud?) or change stripe_m"
        )
    spacing = _median_spacing(points)
    if voxel_m is None:
        # rounded to 5 mm so windows of one cloud (tiles) with slightly different measured
        # spacings still get the same voxels
        voxel_m = float(np.clip(round(VOXEL_PER_SPACING * spacing / 0.005) * 0.005, *VOXEL_RANGE_M))
    voxel_m = check_positive(voxel_m, "voxel_m")
    min_height_m = min_height_fraction * (high - low)
    if min_points is None:
        min_points = max(10, int(0.5 * 0.1 * min_height_m / voxel_m**2))
    facts = (
        f"{len(points)} points {low:g}-{high:g} m above ground, spacing {spacing * 100:.2f} cm, "
        f"voxel {voxel_m * 100:.1f} cm"
    )

    vox, voxel_of_point, counts = _voxelise(np.c_[points, points_hag], voxel_m)
    vox, vox_hag = vox[:, :3], vox[:, 3]
    vertical = np.flatnonzero(
        _verticality(vox, max(PCA_RADIUS_MIN_M, 3 * voxel_m)) >= verticality_min
    )
    entropy = int(rng.integers(2**62))
    stripe = _StripeStems(points, points_hag, voxel_of_point, vox, vox_hag, counts, entropy)
    pieces = _pieces(vox[vertical], 2 * voxel_m, max(5, min_points // 10))
    logger.info(
        "stems: %s; %d voxels, %d vertical, %d pieces",
        facts,
        len(vox),
        len(vertical),
        len(pieces),
    )

    candidates = _merged_candidates(stripe, [vertical[p] for p in pieces], voxel_m)

    reasons: Counter[str] = Counter()
    kept = []
    for c in candidates:
        reason = _rejection(c, min_height_m, min_points, max_tilt_deg)
        if reason:
            reasons[reason] += 1
        else:
            kept.append(c)
    if not kept:
        why = ", ".join(f"{n} {r}" for r, n in reasons.most_common()) or "none"
        raise NoTreesFoundError(
            f"no stems found: {facts}; {len(vertical)} of {len(vox)} voxels vertical "
            f"(verticality >= {verticality_min:g}) in {len(candidates)} cluster(s), rejected: "
            f"{why} (min_height_fraction={min_height_fraction:g} -> {min_height_m:.2f} m, "
            f"min_points={min_points}, max_tilt_deg={max_tilt_deg:g}); lower min_points or "
            "min_height_fraction, or set voxel_m, for sparse or short stems"
        )
    kept.sort(key=lambda c: -c.n_points)
    logger.info("stems: %d found; rejected: %s", len(kept), dict(reasons))
    return [_stem_axis(i, c) for i, c in enumerate(kept, start=1)]


def _stem_axis(stem_id: int, c: _Candidate) -> StemAxis:
    """The detected stem ``stem_id`` of a kept candidate."""
    return StemAxis(
        stem_id=stem_id,
        x_m=float(c.centre[0]),
        y_m=float(c.centre[1]),
        direction=c.direction.copy(),
        n_points=c.n_points,
        z_min_m=c.z_min_m,
        z_max_m=c.z_max_m,
        radius_hint_m=float(c.radius_m),
        tilt_deg=c.tilt_deg,
        z_m=float(c.centre[2]),
    )


def _merged_candidates(
    stripe: _StripeStems, pieces: list[np.ndarray], voxel_m: float
) -> list[_Candidate]:
    """Candidates of the vertical pieces (voxel indices), merged where they are one stem."""
    described = [stripe.describe(piece, with_circle=False) for piece in pieces]
    candidates = [c for c in described if c is not None]
    # pieces of one stem one above the other: axes within a few centimetres
    candidates = _regroup(stripe, candidates, _merge(candidates, max(0.1, 3 * voxel_m)))
    # sides of one stem (two arcs): circle centres within half the larger radius
    radii = np.array([c.radius_m if np.isfinite(c.radius_m) else 0.0 for c in candidates])
    return _regroup(stripe, candidates, _merge(candidates, 0.5 * np.maximum.outer(radii, radii)))


def _pieces(points: FloatArray, link_m: float, min_size: int) -> list[np.ndarray]:
    """Connected components (at least ``min_size`` points) of the ``link_m`` radius graph."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return []
    pairs = cKDTree(points).query_pairs(link_m, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points))
    )
    _, labels = connected_components(graph, directed=False)
    order = np.argsort(labels, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(labels[order]) != 0])
    groups = np.split(order, starts[1:])
    return [g for g in groups if len(g) >= min_size]


def _regroup(
    stripe: _StripeStems, candidates: list[_Candidate], groups: list[np.ndarray]
) -> list[_Candidate]:
    """Candidates of the merged groups, each with a fresh axis and circle."""
    out = []
    for group in groups:
        if len(group) == 1 and np.isfinite(candidates[group[0]].radius_m):
            out.append(candidates[group[0]])
            continue
        voxels = np.concatenate([candidates[i].voxels for i in group])
        merged = stripe.describe(voxels, with_circle=True)
        if merged is not None:
            out.append(merged)
    return out


def _rejection(c: _Candidate, min_height_m: float, min_points: int, max_tilt_deg: float) -> str:
    """Why a candidate is not a stem (empty when it is one)."""
    if c.z_max_m - c.z_min_m < min_height_m:
        return "too short"
    if c.n_voxels < min_points:
        return "too few voxels"
    if c.tilt_deg > max_tilt_deg:
        return "too tilted"
    if not np.isfinite(c.radius_m) or c.rmse_m > MAX_RELATIVE_RMSE * c.radius_m:
        return "not round at 1.3 m"
    return ""
