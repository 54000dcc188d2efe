"""Stem isolation: find the stem among branches before any section circle is fitted.

On a branchy conifer the stem can hold fewer than a third of the points of every 7 cm slice, so
a robust circle fit (HyperRLTS keeps half of the points) locks onto the crown, and MACiF's
continuity correction then follows a consistent sequence of wrong circles. What singles the stem
out is that its bark is a vertical surface whose normals all point at one axis, slab after slab;
branch surfaces point their normals sideways (across the branch) or up and down, and needles point
them anywhere. :func:`isolate_stem` uses that, in three steps:

1. **Normals.** The normal of every point is the smallest principal axis of its ``k`` nearest
   neighbours (Hoppe et al. 1992); points whose normal is not nearly horizontal, or whose
   neighbourhood is not surface-like (surface variation ``l0 / (l0 + l1 + l2)``, Pauly et al.
   2002), get no vote.
2. **Circle Hough voting along the normals** (Rabbani, van den Heuvel & Vosselman 2006 use the
   same idea for cylinders): in each horizontal slab every voting point votes for the centres at
   distance ``r`` on both sides along its horizontal normal, for a geometric series of radii;
   the votes go into a ``(x, y, r)`` accumulator, smoothed, and the strongest few peaks of each
   slab are kept.
3. **Continuity along the height** (MACiF's own idea, applied before the fit): the chain of peaks,
   one per slab at most, with the largest total vote whose centres and radii change gradually from
   slab to slab is the stem; each of its circles is refitted (Hyper) to the points in a band around
   it, and straight lines of centre and radius over height give the isolated stem.

:meth:`StemIsolation.keep` then selects the points in an annulus around the isolated stem (wider
away from the slabs it was found in), which is what the section fits see.

References
----------
Hoppe, H., DeRose, T., Duchamp, T., McDonald, J., Stuetzle, W. (1992). Surface reconstruction from
unorganized points. SIGGRAPH '92, 71-78. https://doi.org/10.1145/133994.134011
Pauly, M., Gross, M., Kobbelt, L. P. (2002). Efficient simplification of point-sampled surfaces.
IEEE Visualization 2002, 163-170. https://doi.org/10.1109/VISUAL.2002.1183771
Rabbani, T., van den Heuvel, F., Vosselman, G. (2006). Segmentation of point clouds using
smoothness constraint. ISPRS Archives XXXVI-5, 248-253.
Duda, R. O., Hart, P. E. (1972). Use of the Hough transformation to detect lines and curves in
pictures. Communications of the ACM 15(1), 11-15. https://doi.org/10.1145/361237.361242
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ._arrays import column_max, column_min
from ._typing import FloatArray
from ._validation import check_positive, check_xyz
from .errors import InvalidInputError
from .fit.algebraic import fit_circle_algebraic
from .fit.quality import section_quality
from .geometry import circle_iou
from .robust import robust_line

logger = logging.getLogger(__name__)

#: Values of ``isolate`` in :func:`macif.fit_stem` and the plot pipeline.
ISOLATE_CHOICES: tuple[str, ...] = ("auto", "none")

#: Heights searched for the stem, metres relative to breast height (0.3-4.0 m at 1.3 m).
SEARCH_BELOW_M, SEARCH_ABOVE_M = 1.0, 2.7
#: Thickness of the voting slabs, metres.
SLAB_M = 0.4
#: Side of the voxels whose centroids carry the normals and the votes, metres (evens out density
#: and averages noise: a 1-2 cm mobile-lidar shell gives usable normals at this scale).
VOXEL_M = 0.02
#: Neighbours (voxel centroids) of the normal estimation.
NORMAL_NEIGHBOURS = 16
#: Cell side of the neighbour search's lattice, metres: about the 16th neighbour's distance on
#: a stem's voxel centroids, where the search is fastest (any side gives the same neighbours).
NEIGHBOUR_CELL_M = 3 * VOXEL_M
#: A point votes only when ``|n_z|`` is below this (the bark of a stem leaning < 15 degrees).
MAX_NORMAL_Z = 0.3
#: ... and its neighbourhood's surface variation is below this (0 for a plane, 1/3 for a cloud).
MAX_SURFACE_VARIATION = 0.15
#: Smallest stem radius voted for, metres (thinner are branches).
MIN_RADIUS_M = 0.03
#: Cell of the centre accumulator, metres (coarser when the cloud is wide).
CELL_M = 0.015
#: Most cells of the accumulator (bounds memory: 8 bytes a cell).
MAX_CELLS = 2_000_000
#: Voxel centroids per slab whose normals are estimated and vote, at most (a seeded sample).
MAX_VOTERS_PER_SLAB = 3_000
#: Peaks kept per slab for the chain.
PEAKS_PER_SLAB = 5
#: Consecutive slabs of a chain may differ by this much in centre (metres per slab, at least) ...
MAX_CENTRE_STEP_M = 0.05
#: ... or this fraction of the radius, whichever is larger ...
MAX_CENTRE_STEP_RADII = 0.4
#: ... and in radius by at most this ratio.
MAX_RADIUS_STEP_RATIO = 1.35
#: A chain may skip this many slabs (one-sided gaps, a dense whorl).
MAX_SKIPPED_SLABS = 2
#: Refit band around a Hough circle: this fraction of its radius, at least ``REFIT_BAND_MIN_M``.
REFIT_BAND_RADII = 0.25
REFIT_BAND_MIN_M = 0.015
#: A slab circle is evidence of the stem only with at least this arc coverage (FSCT CCI, 0-1) ...
MIN_SLAB_COVERAGE = 0.3
#: ... and a sharp rim: the density of points within ``RIM_BAND`` of it at least this many times
#: the density just beside that band (bark is a thin surface; a haze of needles scores ~1, the
#: TreeScope mobile-lidar slices 2.5-5.7, synthetic stems far more).
MIN_RIM_CONTRAST = 2.0
#: Half-width of that band: this fraction of the radius, at least ``RIM_BAND_MIN_M``; the band
#: beside it reaches to three half-widths.
RIM_BAND_RADII = 0.08
RIM_BAND_MIN_M = 0.02
#: Half-width of the annulus kept by :meth:`StemIsolation.keep`: this fraction of the radius ...
KEEP_BAND_RADII = 0.5
#: ... at least this, metres ...
KEEP_BAND_MIN_M = 0.03
#: ... widened by this much per metre of height away from the searched heights.
KEEP_WIDEN_PER_M = 0.1


@dataclass(frozen=True)
class StemIsolation:
    """Where the stem is: its circles in the searched slabs and straight lines through them.

    Attributes
    ----------
    found : bool
        Whether a stem was isolated (False: the points are best used as they are).
    z_m, x_m, y_m, radius_m : ndarray of shape (n_slabs,)
        Heights and refitted circles of the slabs on the stem, metres.
    coverage : ndarray of shape (n_slabs,)
        Arc coverage (0-1) of those circles over their slab's points.
    z_range_m : (float, float)
        Heights searched, metres.
    centre_line : (float, float, float, float)
        ``x0, sx, y0, sy``: centre ``x = x0 + sx z``, ``y = y0 + sy z``, metres.
    radius_line : (float, float)
        ``r0, sr``: radius ``r = r0 + sr z`` (bounded below by a third of the median slab
        radius), metres.
    message : str
        Why no stem was found, or empty.
    """

    found: bool
    z_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    radius_m: FloatArray
    coverage: FloatArray
    z_range_m: tuple[float, float]
    centre_line: tuple[float, float, float, float]
    radius_line: tuple[float, float]
    message: str = ""

    def circle_at(self, z_m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre x, y and radius of the isolated stem at heights ``z_m``, metres."""
        z = np.asarray(z_m, dtype=np.float64)
        x0, sx, y0, sy = self.centre_line
        r0, sr = self.radius_line
        floor = float(np.median(self.radius_m)) / 3 if len(self.radius_m) else 0.0
        return x0 + sx * z, y0 + sy * z, np.maximum(r0 + sr * z, floor)

    def keep(self, xyz: FloatArray) -> np.ndarray:
        """Mask of the points in an annulus around the stem (all points when not found).

        The annulus is ``|d - r(z)| <= max(KEEP_BAND_RADII r(z), KEEP_BAND_MIN_M)`` around the
        isolated centre line, widened by ``KEEP_WIDEN_PER_M`` per metre above or below the
        searched heights (the stem's lines are extrapolated there; MACiF's propagation follows the
        stem from the isolated part).
        """
        if not self.found:
            return np.ones(len(xyz), dtype=bool)
        z = xyz[:, 2]
        cx, cy, r = self.circle_at(z)
        outside = np.maximum(self.z_range_m[0] - z, 0) + np.maximum(z - self.z_range_m[1], 0)
        band = np.maximum(KEEP_BAND_RADII * r, KEEP_BAND_MIN_M) + KEEP_WIDEN_PER_M * outside
        return np.abs(np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy) - r) <= band  # type: ignore[no-any-return]

    def agreement(self, x_m: float, y_m: float, radius_m: float, z_m: float) -> float:
        """IoU (0-1) of a circle at height ``z_m`` with the isolated stem there (NaN if not found)."""
        if not self.found:
            return math.nan
        cx, cy, r = (float(v[0]) for v in self.circle_at(np.array([z_m])))
        return float(circle_iou(x_m, y_m, radius_m, cx, cy, r))


def _not_found(z_range: tuple[float, float], message: str) -> StemIsolation:
    empty = np.empty(0)
    nan = math.nan
    return StemIsolation(
        False, empty, empty, empty, empty, empty, z_range, (nan, 0.0, nan, 0.0), (nan, 0.0), message
    )


def voxel_centroids(points: FloatArray, voxel_m: float) -> FloatArray:
    """Centroids of the points of every occupied cubic voxel of side ``voxel_m`` (metres)."""
    cell = np.floor((points - column_min(points)) / voxel_m).astype(np.int64)
    dims = column_max(cell) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    for k in range(3):
        sums[:, k] = np.bincount(inverse.ravel(), weights=points[:, k], minlength=len(counts))
    return sums / counts[:, None]  # type: ignore[no-any-return]


def surface_normals(
    points: FloatArray,
    k: int = NORMAL_NEIGHBOURS,
    *,
    query: np.ndarray | None = None,
    cell_m: float = NEIGHBOUR_CELL_M,
) -> tuple[FloatArray, FloatArray]:
    """Unit normals (m, 3) and surface variation (m,) of the points ``query`` indexes (default:
    every point) from their ``k`` nearest neighbours among all ``points`` (finite): the
    eigenvector of the neighbourhood covariance's smallest eigenvalue (sign arbitrary), and
    that eigenvalue over the three's sum (Pauly et al. 2002).

    ``cell_m`` is the cell side of the exact neighbour search's lattice (metres): any value
    gives the same neighbours; about the k-th neighbour's distance is fastest (the default
    suits the isolation's voxel centroids)."""
    from ._isolation_kernel import nearest_neighbours, neighbourhood_normals

    pts = check_xyz(points, name="points")
    at = np.arange(len(pts)) if query is None else np.asarray(query, dtype=np.int64).reshape(-1)
    if len(at) and not (at.min() >= 0 and at.max() < len(pts)):
        raise InvalidInputError(f"query indexes points 0-{len(pts) - 1}; got {at.min()}-{at.max()}")
    k = min(k, len(pts))
    if k == 0 or not len(at):
        return np.empty((len(at), 3)), np.empty(len(at))
    idx = nearest_neighbours(pts, at, k, check_positive(cell_m, "cell_m"))
    return neighbourhood_normals(pts, idx)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class _Grid:
    """The centre accumulator lattice of one isolation and the distances a normal votes at."""

    origin: FloatArray
    cell_m: float
    shape: tuple[int, int]
    steps_m: FloatArray


def _grid(xy: FloatArray, r_max_m: float) -> _Grid:
    lo = column_min(xy) - r_max_m
    extent = column_max(xy) + r_max_m - lo
    cell = max(CELL_M, math.sqrt(float(extent[0] * extent[1]) / MAX_CELLS))
    shape = (int(extent[0] // cell) + 1, int(extent[1] // cell) + 1)
    return _Grid(lo, cell, shape, np.arange(MIN_RADIUS_M, r_max_m + cell / 2, cell))


def _slab_peaks(
    xy: FloatArray, normal_xy: FloatArray, grid: _Grid
) -> list[tuple[float, float, float, float]]:
    """The strongest centre peaks ``(votes, x, y, r)`` of one slab's voting points.

    Every point votes for the cells along its normal line at ``MIN_RADIUS_M`` to ``r_max_m`` on
    both sides (gradient circle Hough: the centre is where the normals meet); the radius of a peak
    is the median distance of the points whose normal passes within two cells of it.
    """
    from ._isolation_kernel import box_sums, local_peaks, vote_centres

    nx, ny = grid.shape
    # positions in cell units and float32 (a vote only needs its cell)
    at = ((xy - grid.origin) / grid.cell_m).astype(np.float32)
    normals = np.ascontiguousarray(normal_xy, dtype=np.float64)
    acc = vote_centres(at, normals, grid.steps_m / grid.cell_m, nx, ny)
    acc2 = box_sums(acc.reshape(nx, ny))  # votes within one cell of each cell
    peaks = local_peaks(acc2, 3)  # the 7 x 7 maxima
    where = np.flatnonzero(peaks.ravel())
    # the strongest first, equal votes (common: they are counts) to the lower cell, on every
    # machine (numpy's default sort may order ties differently from one CPU to another)
    best = where[np.argsort(-acc2.ravel()[where], kind="stable")[:PEAKS_PER_SLAB]]
    out = []
    for k in best:
        ix, iy = divmod(int(k), ny)
        c = grid.origin + (np.array([ix, iy]) + 0.5) * grid.cell_m
        offset = c - xy
        d = np.hypot(offset[:, 0], offset[:, 1])
        miss = np.abs(offset[:, 0] * normal_xy[:, 1] - offset[:, 1] * normal_xy[:, 0])
        aimed = (miss <= 2 * grid.cell_m) & (d >= MIN_RADIUS_M) & (d <= grid.steps_m[-1])
        if aimed.sum() >= 3:
            out.append((float(acc2.ravel()[k]), float(c[0]), float(c[1]), float(np.median(d[aimed]))))
    return out


def _compatible(a: tuple[float, ...], b: tuple[float, ...], gap: int) -> bool:
    """Whether peak ``b`` may follow peak ``a`` (``(votes, x, y, r)``) ``gap`` slabs later."""
    r = max(a[3], b[3])
    step = max(MAX_CENTRE_STEP_M, MAX_CENTRE_STEP_RADII * r) * gap
    return bool(math.hypot(a[1] - b[1], a[2] - b[2]) <= step and r / min(a[3], b[3]) <= MAX_RADIUS_STEP_RATIO)


def _best_chain(peaks: list[list[tuple[float, float, float, float]]]) -> list[tuple[int, int]]:
    """The chain ``[(slab, peak), ...]`` of compatible peaks with the largest total vote."""
    score: dict[tuple[int, int], float] = {}
    back: dict[tuple[int, int], tuple[int, int] | None] = {}
    for s, slab in enumerate(peaks):
        for p, peak in enumerate(slab):
            best, prev = 0.0, None
            for gap in range(1, MAX_SKIPPED_SLABS + 2):
                for q, other in enumerate(peaks[s - gap] if s - gap >= 0 else []):
                    if score[(s - gap, q)] > best and _compatible(other, peak, gap):
                        best, prev = score[(s - gap, q)], (s - gap, q)
            score[(s, p)], back[(s, p)] = best + peak[0], prev
    if not score:
        return []
    node: tuple[int, int] | None = max(score, key=lambda k: score[k])
    chain = []
    while node is not None:
        chain.append(node)
        node = back[node]
    return chain[::-1]


def rim_contrast(xy: FloatArray, x_m: float, y_m: float, radius_m: float) -> float:
    """Density of points in the thin band around a circle over the density beside it (see
    :data:`MIN_RIM_CONTRAST`)."""
    from ._isolation_kernel import rim_counts

    t = max(RIM_BAND_RADII * radius_m, RIM_BAND_MIN_M)
    inside, beside = rim_counts(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                                float(x_m), float(y_m), float(radius_m), float(t))  # fmt: skip
    return inside / (2 * t) / max(beside / (4 * t), 1 / (4 * t))


def _refit(xy: FloatArray, circle: tuple[float, float, float]) -> tuple[float, float, float, float]:
    """Hyper refit of a Hough circle on its band's points; with its arc coverage."""
    cx, cy, r = circle
    band = max(REFIT_BAND_RADII * r, REFIT_BAND_MIN_M)
    for _ in range(3):
        near = np.abs(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r) <= band
        if near.sum() < 10:
            break
        fit = fit_circle_algebraic(xy[near], variant="hyper")
        if not fit or circle_iou(fit.x_m, fit.y_m, fit.radius_m, cx, cy, r) < 0.7:
            break
        cx, cy, r = fit.x_m, fit.y_m, fit.radius_m
        band = max(REFIT_BAND_RADII * r, REFIT_BAND_MIN_M)
    coverage = section_quality(xy, cx, cy, r)["arc_coverage"]
    return cx, cy, r, coverage


def isolate_stem(
    xyz: FloatArray,
    *,
    breast_height_m: float = 1.3,
    r_max_m: float = 1.0,
    rng: np.random.Generator | None = None,
) -> StemIsolation:
    """Find the stem in a tree's points (z = height above ground, metres).

    Parameters
    ----------
    xyz : ndarray of shape (n_points, 3)
        The points, metres (a whole tree with its crown, a pre-segmented stem or a slice). Not
        modified.
    breast_height_m : float, default=1.3
        Heights ``breast_height_m - 1.0`` to ``breast_height_m + 2.7`` are searched (the part of
        the cloud inside that range when the cloud is shorter, e.g. a slice).
    r_max_m : float, default=1.0
        Largest stem radius considered, metres.
    rng : numpy.random.Generator, optional
        Draws the sample of voters of a dense slab (default: seed 0).

    Returns
    -------
    StemIsolation
        ``found`` is False (with a message) when no slab holds a stem-like circle.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    z = xyz[:, 2]
    lo = max(breast_height_m - SEARCH_BELOW_M, float(z.min())) if len(z) else 0.0
    hi = min(breast_height_m + SEARCH_ABOVE_M, float(z.max())) if len(z) else 0.0
    z_range = (lo, hi)
    band = np.flatnonzero((z >= lo) & (z <= hi))
    if len(band) < 3 * NORMAL_NEIGHBOURS:
        return _not_found(z_range, f"{len(band)} points at {lo:.2f}-{hi:.2f} m: too few to isolate")
    origin = xyz[band].mean(axis=0)
    pts = xyz[band] - origin  # local frame: plot coordinates keep their precision
    cen = voxel_centroids(pts, VOXEL_M)
    if len(cen) < NORMAL_NEIGHBOURS:
        return _not_found(z_range, f"{len(cen)} voxels at {lo:.2f}-{hi:.2f} m: too few to isolate")
    n_slabs = max(1, round((hi - lo) / SLAB_M))
    edges = np.linspace(lo - origin[2], hi - origin[2], n_slabs + 1)

    def slab_index(zz: FloatArray) -> np.ndarray:
        return np.clip(np.searchsorted(edges, zz, side="right") - 1, 0, n_slabs - 1)  # type: ignore[no-any-return]

    voxel_slab, slab_of = slab_index(cen[:, 2]), slab_index(pts[:, 2])
    # a seeded sample of each slab's centroids is enough to vote (their neighbours are all)
    query = np.concatenate([_sample(np.flatnonzero(voxel_slab == s), rng) for s in range(n_slabs)])
    normals, variation = surface_normals(cen, query=query)
    horizontal = np.hypot(normals[:, 0], normals[:, 1])
    voter = (np.abs(normals[:, 2]) < MAX_NORMAL_Z) & (variation < MAX_SURFACE_VARIATION)
    normal_xy = normals[:, :2] / np.maximum(horizontal, 1e-12)[:, None]
    grid = _grid(cen[:, :2], r_max_m)
    peaks = []
    for s in range(n_slabs):
        vote = np.flatnonzero(voter & (voxel_slab[query] == s))
        xy = cen[query[vote], :2]
        peaks.append(_slab_peaks(xy, normal_xy[vote], grid) if len(vote) >= 10 else [])
    rows = []
    for s, p in _best_chain(peaks):
        in_slab = slab_of == s
        cx, cy, r, cov = _refit(pts[in_slab, :2], peaks[s][p][1:])
        sharp = rim_contrast(pts[in_slab, :2], cx, cy, r) >= MIN_RIM_CONTRAST
        if cov >= MIN_SLAB_COVERAGE and sharp and r <= r_max_m:
            rows.append((float(pts[in_slab, 2].mean()) + origin[2], cx + origin[0], cy + origin[1], r, cov))
    if not rows:
        return _not_found(z_range, f"no stem-like circle at {lo:.2f}-{hi:.2f} m")
    zs, xs, ys, rs, covs = (np.array(c) for c in zip(*rows))
    x0, sx = _line_or_level(zs, xs)
    y0, sy = _line_or_level(zs, ys)
    r0, sr = _line_or_level(zs, rs)
    logger.debug("isolation: %d slabs on the stem, radius %.3f m", len(zs), float(np.median(rs)))
    return StemIsolation(True, zs, xs, ys, rs, covs, z_range, (x0, sx, y0, sy), (r0, sr))


def _sample(indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """At most ``MAX_VOTERS_PER_SLAB`` of ``indices`` (a seeded sample, in order)."""
    if len(indices) <= MAX_VOTERS_PER_SLAB:
        return indices
    return np.sort(rng.choice(indices, MAX_VOTERS_PER_SLAB, replace=False))


def _line_or_level(z: FloatArray, v: FloatArray) -> tuple[float, float]:
    """Robust line ``v = c0 + c1 z`` through the slab values (their median with < 3 slabs)."""
    if len(z) < 3 or np.ptp(z) < 0.5:
        return float(np.median(v)), 0.0
    c0, c1, _ = robust_line(z, v)
    return c0, c1


__all__ = [
    "ISOLATE_CHOICES",
    "StemIsolation",
    "isolate_stem",
    "rim_contrast",
    "surface_normals",
    "voxel_centroids",
]
