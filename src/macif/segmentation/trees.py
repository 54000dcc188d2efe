"""Tree individualisation: every point above ground to the nearest stem axis.

As in 3DFin (Laino et al. 2024; ``docs/algorithms.md`` §8), points go to the stem axis nearest in horizontal
distance (measured at the point's own elevation, so leaning axes are followed), a tree's stem is
the points close to its axis from the ground up to where the stem enters the crown, and its
height is a robust top of the points near the axis.

References
----------
Laino, D., Cabo, C., Prendes, C., Janvier, R., Ordonez, C., Nikonovas, T., Doerr, S.,
Santin, C. (2024). 3DFin: a software for automated 3D forest inventories from terrestrial point
clouds. Forestry 97(4), 479-496. https://doi.org/10.1093/forestry/cpae020
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .._arrays import stable_order
from .._typing import FloatArray
from .._validation import check_per_point, check_positive, check_xyz
from ..errors import InvalidInputError
from .stems import GROUND_BAND_M, StemAxis

logger = logging.getLogger(__name__)

__all__ = ["TreeSegmentation", "individualize_trees", "load_kernel"]

#: Points within this horizontal distance of the axis give the tree height, metres (3DFin).
HEIGHT_RADIUS_M = 1.5
#: Percentile of their heights above ground taken as the tree height (robust to a stray point).
HEIGHT_PERCENTILE = 99.5
#: Height bins in which the stem's entry into the crown is looked for, metres.
CROWN_BIN_M = 0.5
#: A bin is crown when more than this share of its near-axis points lie off the stem surface.
CROWN_SHARE = 0.5
#: This many empty bins in a row end the stem too (an occluded gap of 1.5 m).
MAX_EMPTY_BINS = 3

@dataclass(frozen=True)
class TreeSegmentation:
    """Trees of a plot: a tree per point, and each tree's stem points.

    Attributes
    ----------
    tree_id : ndarray of shape (n_points,), int32
        Stem id of the tree of every point (``StemAxis.stem_id``); 0 for ground and points
        farther than ``max_distance_m`` from every axis.
    stem_mask : ndarray of shape (n_points,), bool
        Points within ``stem_radius_m`` of their tree's axis and below its crown: what gets
        circle-fitted.
    height_m : ndarray of shape (n_stems,)
        Tree height above ground, metres, aligned with ``stems``.
    stems : list of StemAxis
        The axes the points were assigned to.
    stem_top_m : ndarray of shape (n_stems,)
        Height above ground where each stem enters the crown (top of its ``stem_mask``), metres.
    """

    tree_id: np.ndarray
    stem_mask: np.ndarray
    height_m: FloatArray
    stems: list[StemAxis]
    stem_top_m: FloatArray

    def stem_points(self, stem_id: int) -> np.ndarray:
        """Indices of the stem points (``stem_mask``) of the tree ``stem_id``."""
        return np.flatnonzero(self.stem_mask & (self.tree_id == stem_id))


def load_kernel() -> None:
    """Load the compiled nearest-axis kernel (compile it, the first time on a machine) with a
    call on one point: what a process does ahead of its first plot, e.g. while it reads it."""
    from ._trees_kernel import nearest_axis

    one = np.zeros(1)
    nearest_axis(one, one, one, one, one, one, one, one)


def _nearest_axis(xyz: FloatArray, stems: list[StemAxis]) -> tuple[np.ndarray, FloatArray]:
    """Index of the nearest axis of every point and its horizontal distance, metres (at the
    point's elevation; compiled: :func:`macif.segmentation._trees_kernel.nearest_axis`)."""
    from ._trees_kernel import nearest_axis

    origin = np.array([[s.x_m, s.y_m, s.z_m] for s in stems])
    direction = np.array([s.direction for s in stems])
    slope = direction[:, :2] / direction[:, 2:3]  # planar shift per metre of elevation
    columns = [np.ascontiguousarray(v) for v in (*xyz.T, *origin.T, *slope.T)]
    return nearest_axis(*columns)  # type: ignore[no-any-return]


def _stem_top(hag: FloatArray, distance: FloatArray, stem: StemAxis, top_m: float) -> float:
    """Height above ground where the stem enters the crown, metres.

    Above the stripe, the first ``CROWN_BIN_M`` bin where more than ``CROWN_SHARE`` of the
    points lie farther than ``2 r + 0.1 m`` from the axis (``r`` the radius hint), or where
    ``MAX_EMPTY_BINS`` bins in a row are empty; at most ``top_m``.
    """
    off_surface_m = 2 * stem.radius_hint_m + 0.1
    edges = np.arange(stem.z_max_m, top_m + CROWN_BIN_M, CROWN_BIN_M)
    if len(edges) < 2:
        return top_m
    above = hag >= stem.z_max_m
    which = np.digitize(hag[above], edges) - 1
    n_bins = len(edges) - 1
    inside = which < n_bins
    total = np.bincount(which[inside], minlength=n_bins)
    off = np.bincount(which[inside], weights=distance[above][inside] > off_surface_m, minlength=n_bins)
    crown = off > CROWN_SHARE * np.maximum(total, 1)
    empty = total == 0
    run = np.convolve(empty, np.ones(MAX_EMPTY_BINS, dtype=int), mode="full")[: n_bins]
    gap_end = run >= MAX_EMPTY_BINS  # the bin that completes a run of empty bins
    stop = crown.copy()
    stop[np.flatnonzero(gap_end) - (MAX_EMPTY_BINS - 1)] = True
    first = np.flatnonzero(stop)
    return float(min(edges[first[0]], top_m)) if len(first) else top_m


def individualize_trees(
    xyz: npt.ArrayLike,
    hag: npt.ArrayLike,
    stems: list[StemAxis],
    *,
    max_distance_m: float | None = None,
    stem_radius_m: float = 1.0,
) -> TreeSegmentation:
    """Assign every point above ground to the nearest stem axis and mark each tree's stem.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres, in the frame the axes were detected in.
    hag : array-like of shape (n_points,)
        Height above ground, metres.
    stems : list of StemAxis
        From :func:`~macif.segmentation.detect_stems`.
    max_distance_m : float, optional
        Points farther than this (horizontally) from every axis stay unassigned, metres;
        default no limit.
    stem_radius_m : float, default=1.0
        Points within this horizontal distance of their axis, between the ground and the crown,
        are stem points, metres (3DFin's ``stem_search_diameter / 2``).

    Returns
    -------
    TreeSegmentation
    """
    xyz = check_xyz(xyz)
    hag = check_per_point(hag, len(xyz), "hag", "height")
    stem_radius_m = check_positive(stem_radius_m, "stem_radius_m")
    limit = np.inf if max_distance_m is None else check_positive(max_distance_m, "max_distance_m")
    if not stems:
        raise InvalidInputError("individualize_trees needs at least one stem axis, got none")
    ids = np.array([s.stem_id for s in stems])
    if len(np.unique(ids)) != len(ids) or ids.min() < 1:
        raise InvalidInputError(f"stem ids must be distinct and >= 1, got {ids.tolist()}")

    above = np.flatnonzero(hag > GROUND_BAND_M)
    nearest, distance = _nearest_axis(xyz[above], stems)
    assigned = distance <= limit
    tree_id = np.zeros(len(xyz), dtype=np.int32)
    tree_id[above[assigned]] = ids[nearest[assigned]]

    stem_mask = np.zeros(len(xyz), dtype=bool)
    height = np.full(len(stems), np.nan)
    stem_top = np.full(len(stems), np.nan)
    order = stable_order(np.where(assigned, nearest, -1))
    bounds = np.searchsorted(np.where(assigned, nearest, -1)[order], np.arange(len(stems) + 1))
    for k, stem in enumerate(stems):
        members = order[bounds[k] : bounds[k + 1]]
        h, d = hag[above[members]], distance[members]
        near = h[d <= HEIGHT_RADIUS_M]
        height[k] = float(np.percentile(near if len(near) else h, HEIGHT_PERCENTILE)) if len(h) else np.nan
        close = d <= stem_radius_m
        if not np.isfinite(height[k]):
            continue
        stem_top[k] = _stem_top(h[close], d[close], stem, height[k])
        stem_mask[above[members[close & (h <= stem_top[k])]]] = True
    logger.info(
        "trees: %d of %d points assigned to %d trees; %d stem points",
        int(assigned.sum()), len(xyz), len(stems), int(stem_mask.sum()),
    )
    return TreeSegmentation(tree_id, stem_mask, height, list(stems), stem_top)
