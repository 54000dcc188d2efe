"""3DFin-style circle fit: the LS fit, 3DFin's quality checks and one clustering retry.

Re-implements dendromatics' ``fit_circle_check`` (``docs/algorithms.md`` §2.5) with the 3DFin 0.6.0
configuration defaults (listed there): the geometric least-squares fit
(:func:`macif.fit.lsq.fit_circle_lsq`), then the checks "too many inner points", "too few
occupied sectors" and "radius out of bounds". If a check fails, the points are clustered once by
single linkage cut at ``max_dist_m`` and the largest cluster is fitted and checked again.

Single linkage cut at a distance equals the connected components of the graph joining points at
most ``max_dist_m`` apart (``scipy.cluster.hierarchy.fclusterdata(..., criterion="distance")``
in 3DFin); it is computed with a k-d tree and a sparse graph, in memory linear in the pairs.

Unlike 3DFin, a circle that fails its checks is still returned (``success=True``), flagged by
``quality["quality_ok"] = 0`` and ``quality["review"] = 1``: the MACiF paper includes every
prediction regardless of its quality. When the cluster is too small for a retry, the first
circle is kept (3DFin would return a zero radius). Only too few points gives ``success=False``.

References
----------
Laino, D., Cabo, C., Prendes, C., et al. (2024). 3DFin: a software for automated 3D forest
inventories from terrestrial point clouds. Forestry 97(4), 479-496.
https://doi.org/10.1093/forestry/cpae020
Cabo, C., Ordonez, C., Lopez-Sanchez, C. A., Armesto, J. (2018). Automatic dendrometry: tree
detection, tree height and diameter estimation using terrestrial laser scanning. Int. J. Appl.
Earth Obs. Geoinf. 69, 164-174. https://doi.org/10.1016/j.jag.2018.01.011
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .._typing import FloatArray
from .._validation import check_positive, check_xy
from ..errors import InvalidInputError
from ._result import CircleFit
from .lsq import fit_circle_lsq
from .quality import section_quality

METHOD = "3dfin"


#: Above this many points, or this many in one ``max_dist / 2`` cell, the clustering links
#: grid-cell representatives instead of points (the pair list would grow quadratically).
EXACT_CLUSTER_LIMIT = 5000
MAX_POINTS_PER_CELL = 4


def largest_cluster(xy: FloatArray, max_dist_m: float) -> FloatArray:
    """Points of the largest single-linkage cluster cut at ``max_dist_m`` (metres).

    Ties go to the cluster holding the lowest point index. Up to :data:`EXACT_CLUSTER_LIMIT`
    points with at most :data:`MAX_POINTS_PER_CELL` per cell the linkage is exact. Denser
    sections (a simulated branch puts tens of thousands of
    points within 2 cm of each other, and the exact pair list then needs gigabytes) link one
    representative per ``max_dist_m / 2`` grid cell instead: memory stays linear in the points,
    and a point joins its cell's cluster, so the cut is exact to within ``0.71 max_dist_m``.
    """
    cell = np.floor((xy - xy.min(axis=0)) / (max_dist_m / 2)).astype(np.int64)
    _, first, point_cell, per_cell = np.unique(
        cell, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    if len(xy) > EXACT_CLUSTER_LIMIT or per_cell.max() > MAX_POINTS_PER_CELL:
        labels = _components(xy[first], max_dist_m)[point_cell.ravel()]
    else:
        labels = _components(xy, max_dist_m)
    return xy[labels == np.argmax(np.bincount(labels))]


def _components(xy: FloatArray, max_dist_m: float) -> np.ndarray:
    """Connected-component label of each point of the graph linking points within the distance."""
    pairs = cKDTree(xy).query_pairs(max_dist_m, output_type="ndarray")
    n = len(xy)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


@dataclass(frozen=True)
class _Checks:
    """3DFin's quality checks of a circle (the arguments of :func:`fit_circle_3dfin`)."""

    threshold: int
    r_min_m: float
    r_max_m: float
    n_sectors: int
    min_n_sectors: int
    width_m: float
    times_r: float


def _fit_and_check(
    points: FloatArray, checks: _Checks
) -> tuple[CircleFit, dict[str, float], bool]:
    """The LS circle of ``points``, its quality values, and whether it passes the checks."""
    fit = fit_circle_lsq(points)
    if not fit:
        return fit, {}, False
    q = section_quality(
        points,
        fit.x_m,
        fit.y_m,
        fit.radius_m,
        n_sectors=checks.n_sectors,
        width_m=checks.width_m,
        times_r=checks.times_r,
    )
    ok = (
        q["inner_points"] <= checks.threshold
        and checks.r_min_m <= fit.radius_m <= checks.r_max_m
        and round(q["sector_occupancy_pct"] * checks.n_sectors / 100) >= checks.min_n_sectors
    )
    return fit, q, ok


def fit_circle_3dfin(
    xy: npt.ArrayLike,
    *,
    times_r: float = 0.5,
    threshold: int = 5,
    r_min_m: float = 0.045,
    r_max_m: float = 0.5,
    max_dist_m: float = 0.02,
    n_points_section: int = 80,
    n_sectors: int = 16,
    min_n_sectors: int = 9,
    width_m: float = 0.02,
) -> CircleFit:
    """3DFin-style circle fit of planar points with quality checks and one clustering retry.

    Defaults are 3DFin 0.6.0's configuration (``configuration.py``).

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    times_r : float, default=0.5
        Inner-circle ratio: points with ``d < times_r * R`` are inner points
        (``diameter_proportion``).
    threshold : int, default=5
        Most inner points a good circle may have (``point_threshold``).
    r_min_m, r_max_m : float, default=0.045, 0.5
        Radius bounds of a good circle, metres (``minimum_diameter / 2``,
        ``maximum_diameter / 2``).
    max_dist_m : float, default=0.02
        Single-linkage cut of the retry, metres (``point_distance``).
    n_points_section : int, default=80
        A section (and a retry cluster) needs strictly more points (``number_points_section``).
    n_sectors, min_n_sectors : int, default=16, 9
        Angular sectors and the fewest occupied ones of a good circle (``number_sectors``,
        ``m_number_sectors``).
    width_m : float, default=0.02
        Half-width of the ring whose points occupy sectors, metres (``circle_width``).

    Returns
    -------
    CircleFit
        Quality values: ``sector_occupancy_pct``, ``inner_points``, ``arc_coverage`` (see
        :func:`macif.fit.quality.section_quality`), ``quality_ok`` (1 or 0), ``review`` (3DFin's:
        0 passed, 1 failed after the retry or no retry possible, 2 too few points) and
        ``second_pass`` (1 when the circle comes from the retry). ``success=False`` only with too
        few points or when no least-squares circle exists.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    >>> fit = fit_circle_3dfin(np.c_[0.2 * np.cos(t), 0.2 * np.sin(t)])
    >>> round(fit.radius_m, 6), fit.quality["review"], fit.quality["sector_occupancy_pct"]
    (0.2, 0.0, 100.0)
    """
    for name, value in (
        ("times_r", times_r),
        ("max_dist_m", max_dist_m),
        ("width_m", width_m),
        ("r_min_m", r_min_m),
        ("r_max_m", r_max_m),
    ):
        check_positive(value, name)
    if r_min_m > r_max_m:
        raise InvalidInputError(f"r_min_m must not exceed r_max_m, got {r_min_m} > {r_max_m}")
    pts = check_xy(xy)
    n = len(pts)
    if n <= n_points_section:
        return CircleFit.failure(
            METHOD,
            n,
            f"needs more than {n_points_section} points, got {n}",
            review=2.0,
            second_pass=0.0,
            quality_ok=0.0,
        )
    origin = pts.mean(axis=0)
    local = pts - origin

    checks = _Checks(threshold, r_min_m, r_max_m, n_sectors, min_n_sectors, width_m, times_r)
    fit, q, ok = _fit_and_check(local, checks)
    second_pass = 0.0
    message = ""
    if not ok:
        cluster = largest_cluster(local, max_dist_m)
        if len(cluster) > n_points_section:
            retry = _fit_and_check(cluster, checks)
            if retry[0] or not fit:
                (fit, q, ok), second_pass = retry, 1.0
        else:
            message = (
                f"failed the quality checks; largest cluster has {len(cluster)} points, "
                f"too few for a retry"
            )
    if not fit:
        return CircleFit.failure(
            METHOD, n, fit.message, review=1.0, second_pass=second_pass, quality_ok=0.0
        )
    if not ok and not message:
        message = "failed the quality checks" + (
            " after the clustering retry" if second_pass else ""
        )
    return CircleFit(
        fit.x_m + float(origin[0]),
        fit.y_m + float(origin[1]),
        fit.radius_m,
        fit.rmse_m,
        n,
        METHOD,
        message=message,
        quality={
            **q,
            "quality_ok": float(ok),
            "review": 0.0 if ok else 1.0,
            "second_pass": second_pass,
        },
    )


__all__ = ["fit_circle_3dfin", "largest_cluster"]
