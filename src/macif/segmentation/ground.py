"""Ground points, the digital terrain model (DTM) and height above ground.

Ground is found with the cloth simulation filter (CSF, Zhang et al. 2016) from the package
``cloth-simulation-filter``, as 3DFin does (the MACiF paper uses a 0.1 m class threshold). CSF runs
on the lowest point of every small cell (a few per cent of a dense cloud), a DTM is built from the
points it calls ground, and every point is then classified by its height above that DTM: the
result is the same surface in a fraction of the time.

References
----------
Zhang, W., Qi, J., Wan, P., Wang, H., Xie, D., Wang, X., Yan, G. (2016). An easy-to-use airborne
LiDAR data filtering method based on cloth simulation. Remote Sensing 8(6), 501.
https://doi.org/10.3390/rs8060501
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view
from scipy.spatial import cKDTree

from .._typing import FloatArray
from .._validation import check_positive, check_xy, check_xyz
from ..errors import InvalidInputError, NoTreesFoundError

logger = logging.getLogger(__name__)

__all__ = ["Dtm", "build_dtm", "classify_ground", "height_above_ground"]

#: CSF runs on the lowest point of cells this many times smaller than the cloth resolution.
CSF_CELLS_PER_CLOTH_CELL = 4
#: A ground whose cells cover less than this area (m²) is not a ground (a stem cut above it).
MIN_GROUND_AREA_M2 = 2.0
#: ... or less than this share of the cells holding any point.
MIN_GROUND_COVER = 0.2
#: Ground points are thinned to the lowest per cell this many times smaller than a DTM node.
THIN_CELLS_PER_NODE = 10
#: Empty DTM nodes are filled from a plane through this many nearest filled nodes.
FILL_NEIGHBOURS = 12
#: Side (nodes) of the DTM window whose median a spike is compared with.
SPIKE_WINDOW = 5


@dataclass(frozen=True)
class Dtm:
    """A raster of ground heights with bilinear interpolation.

    Attributes
    ----------
    x0_m, y0_m : float
        Coordinates of the node ``z[0, 0]``, metres, in the frame of the points it was built from.
    resolution_m : float
        Node spacing, metres.
    z : ndarray of shape (n_y, n_x)
        Ground height of the node ``(x0_m + j * resolution_m, y0_m + i * resolution_m)`` at
        ``z[i, j]``, metres; no gaps (filled when built).
    """

    x0_m: float
    y0_m: float
    resolution_m: float
    z: FloatArray

    def __post_init__(self) -> None:
        z = np.array(self.z, dtype=np.float64)
        if z.ndim != 2 or z.size == 0 or not np.isfinite(z).all():
            raise InvalidInputError(
                f"Dtm.z must be a finite non-empty 2-D array, got shape {z.shape}"
            )
        z.setflags(write=False)
        object.__setattr__(self, "z", z)
        check_positive(self.resolution_m, "resolution_m")

    def height_at(self, xy: npt.ArrayLike) -> FloatArray:
        """Ground height at planar points, bilinear between nodes, clamped to the raster's edge.

        Parameters
        ----------
        xy : array-like of shape (n_points, 2)
            Planar coordinates, metres.

        Returns
        -------
        ndarray of shape (n_points,)
            Ground height, metres.

        Examples
        --------
        >>> dtm = Dtm(0.0, 0.0, 1.0, np.array([[0.0, 1.0], [2.0, 3.0]]))
        >>> dtm.height_at([[0.5, 0.5], [5.0, -1.0]]).tolist()
        [1.5, 1.0]
        """
        xy = check_xy(xy)
        n_y, n_x = self.z.shape
        fx = np.clip((xy[:, 0] - self.x0_m) / self.resolution_m, 0, n_x - 1)
        fy = np.clip((xy[:, 1] - self.y0_m) / self.resolution_m, 0, n_y - 1)
        jx = np.minimum(fx.astype(np.intp), max(n_x - 2, 0))
        iy = np.minimum(fy.astype(np.intp), max(n_y - 2, 0))
        tx, ty = fx - jx, fy - iy
        jx1, iy1 = np.minimum(jx + 1, n_x - 1), np.minimum(iy + 1, n_y - 1)
        z = self.z
        bottom = z[iy, jx] * (1 - tx) + z[iy, jx1] * tx
        top = z[iy1, jx] * (1 - tx) + z[iy1, jx1] * tx
        return bottom * (1 - ty) + top * ty  # type: ignore[no-any-return]


def _cell_index(xy: FloatArray, origin: FloatArray, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Integer cell coordinates of planar points (cells of ``size_m`` from ``origin``)."""
    ij = np.floor((xy - origin) / size_m).astype(np.int64)
    return ij[:, 0], ij[:, 1]


def _lowest_per_cell(xyz: FloatArray, size_m: float) -> np.ndarray:
    """Indices of the lowest point of every occupied ``size_m`` cell."""
    ix, iy = _cell_index(xyz[:, :2], xyz[:, :2].min(axis=0), size_m)
    key = ix * (int(iy.max()) + 1) + iy
    order = np.lexsort((xyz[:, 2], key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    return order[first]


@contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence writes to file descriptor 1 (CSF's C++ progress lines) for the block."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real fd 1 (some embedded interpreters): nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _run_csf(points: FloatArray, **params: Any) -> np.ndarray:
    """Boolean ground mask of ``points`` from CSF (cloth-simulation-filter)."""
    import CSF

    csf = CSF.CSF()
    csf.params.cloth_resolution = params["cloth_resolution_m"]
    csf.params.class_threshold = params["class_threshold_m"]
    csf.params.rigidness = int(params["rigidness"])
    csf.params.bSloopSmooth = bool(params["slope_smooth"])
    csf.params.interations = int(params["iterations"])
    local = points - points.min(axis=0)  # CSF is happier near the origin (large UTM offsets)
    csf.setPointCloud(local)
    ground, non_ground = CSF.VecInt(), CSF.VecInt()
    with _quiet_stdout():
        csf.do_filtering(ground, non_ground, exportCloth=False)
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(ground, dtype=np.intp)] = True
    return mask


def classify_ground(
    xyz: npt.ArrayLike,
    *,
    cloth_resolution_m: float = 0.5,
    class_threshold_m: float = 0.1,
    rigidness: int = 2,
    slope_smooth: bool = True,
    iterations: int = 500,
) -> np.ndarray:
    """Classify ground points with the cloth simulation filter.

    CSF runs on the lowest point of every cell of ``cloth_resolution_m / 4``; a DTM at
    ``cloth_resolution_m`` is built from the ground it finds, rebuilt once from all the points
    within ``2 * class_threshold_m`` of it, and every point within ``class_threshold_m`` of that
    DTM is ground.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres, z up.
    cloth_resolution_m : float, default=0.5
        Cloth grid spacing, metres (CSF's default; 3DFin uses 0.45).
    class_threshold_m : float, default=0.1
        Largest distance above or below the ground surface of a ground point, metres (MACiF
        paper).
    rigidness : int, default=2
        CSF cloth rigidness: 1 steep relief, 2 relief, 3 flat.
    slope_smooth : bool, default=True
        CSF post-processing of steep slopes (as 3DFin).
    iterations : int, default=500
        Maximum cloth-simulation iterations.

    Returns
    -------
    ndarray of shape (n_points,), bool
        True for ground points.

    Raises
    ------
    NoTreesFoundError
        When the cloud has no ground (for example a single stem cut above the ground).
    """
    xyz = check_xyz(xyz)
    if len(xyz) < 3:
        raise InvalidInputError(f"ground classification needs at least 3 points, got {len(xyz)}")
    cloth_resolution_m = check_positive(cloth_resolution_m, "cloth_resolution_m")
    class_threshold_m = check_positive(class_threshold_m, "class_threshold_m")
    cell_m = cloth_resolution_m / CSF_CELLS_PER_CLOTH_CELL
    lowest = _lowest_per_cell(xyz, cell_m)
    _check_has_ground(len(lowest), len(lowest), cell_m)  # too small a footprint: skip CSF
    on_cloth = _run_csf(
        xyz[lowest],
        cloth_resolution_m=cloth_resolution_m,
        class_threshold_m=class_threshold_m,
        rigidness=rigidness,
        slope_smooth=slope_smooth,
        iterations=iterations,
    )
    _check_has_ground(len(lowest), int(on_cloth.sum()), cell_m)
    dtm = build_dtm(xyz[lowest[on_cloth]], resolution_m=cloth_resolution_m)
    # one refinement from all the points near the cloth (the cloth is stiff at edges and slopes)
    band = np.abs(xyz[:, 2] - dtm.height_at(xyz[:, :2])) <= 2 * class_threshold_m
    dtm = build_dtm(xyz[band], resolution_m=cloth_resolution_m)
    mask = np.abs(xyz[:, 2] - dtm.height_at(xyz[:, :2])) <= class_threshold_m
    logger.info(
        "ground: CSF on %d of %d points (lowest per %.3f m cell); %d ground points",
        len(lowest), len(xyz), cell_m, int(mask.sum()),
    )
    return mask


def _check_has_ground(n_cells: int, n_ground_cells: int, cell_m: float) -> None:
    """Raise when the ground covers too little of the cloud's footprint to be a ground."""
    footprint_m2 = n_cells * cell_m**2
    ground_m2 = n_ground_cells * cell_m**2
    if ground_m2 < MIN_GROUND_AREA_M2 or ground_m2 < MIN_GROUND_COVER * footprint_m2:
        raise NoTreesFoundError(
            f"no ground found: the cloth filter's ground covers {ground_m2:.2f} m² of the cloud's "
            f"{footprint_m2:.2f} m² footprint (needs >= {MIN_GROUND_AREA_M2:g} m² and "
            f">= {MIN_GROUND_COVER:.0%}); if the cloud is a stem or is already normalised, "
            "pass its height above ground (a 'hag'/'Z0' field) instead of classifying ground"
        )


def _median_per_cell(
    ix: np.ndarray, iy: np.ndarray, z: FloatArray, shape: tuple[int, int]
) -> FloatArray:
    """Median of ``z`` in every cell ``(iy, ix)`` of a raster of ``shape``; NaN where empty."""
    key = iy * shape[1] + ix
    order = np.lexsort((z, key))
    key_sorted, z_sorted = key[order], z[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(key_sorted)])
    low = z_sorted[starts + (counts - 1) // 2]
    high = z_sorted[starts + counts // 2]
    grid = np.full(shape[0] * shape[1], np.nan)
    grid[key_sorted[starts]] = 0.5 * (low + high)
    return grid.reshape(shape)


def _nan_median_filter(grid: FloatArray, size: int) -> FloatArray:
    """Median of the finite values in the ``size`` x ``size`` window around every node."""
    half = size // 2
    padded = np.pad(grid, half, constant_values=np.nan)
    windows = sliding_window_view(padded, (size, size)).reshape(*grid.shape, size * size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows give NaN, as wanted
        return np.nanmedian(windows, axis=-1)  # type: ignore[no-any-return]


def _local_planes(known: FloatArray, values: FloatArray, holes: FloatArray) -> FloatArray:
    """Values at ``holes`` from planes fitted to the nearest ``FILL_NEIGHBOURS`` known nodes.

    Inverse-squared-distance weighted least squares; where the neighbours are collinear, their
    weighted mean.
    """
    k = min(FILL_NEIGHBOURS, len(known))
    distance, index = cKDTree(known).query(holes, k=k)
    distance, index = distance.reshape(len(holes), k), index.reshape(len(holes), k)
    weight = 1.0 / distance**2
    mean = (weight * values[index]).sum(axis=1) / weight.sum(axis=1)
    design = np.concatenate([np.ones((len(holes), k, 1)), known[index] - holes[:, None, :]], axis=2)
    normal = np.einsum("hk,hki,hkj->hij", weight, design, design)
    rhs = np.einsum("hk,hki,hk->hi", weight, design, values[index])
    ok = np.linalg.cond(normal) < 1e8
    out = mean.copy()
    if ok.any():
        out[ok] = np.linalg.solve(normal[ok], rhs[ok][..., None])[:, 0, 0]
    return out


def build_dtm(ground_xyz: npt.ArrayLike, *, resolution_m: float = 0.5, spike_m: float = 0.3) -> Dtm:
    """Raster of ground heights from ground points: median per cell, spikes removed, gaps filled.

    The points are first thinned to the lowest of every ``resolution_m / 10`` cell, so a dense
    vertical surface in the ground band (a stem's base) weighs no more than its footprint. Each
    node then takes the median height of the points within half a cell of it; a node more
    than ``spike_m`` away from the median of its 5 x 5 neighbourhood is dropped; empty nodes are
    filled from a weighted plane through the 12 nearest filled nodes.

    Parameters
    ----------
    ground_xyz : array-like of shape (n_points, 3)
        Ground points, metres.
    resolution_m : float, default=0.5
        Node spacing, metres.
    spike_m : float, default=0.3
        Largest difference between a node and its neighbourhood's median, metres.

    Returns
    -------
    Dtm

    Examples
    --------
    >>> g = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 2.0], [1.0, 1.0, 2.0]])
    >>> build_dtm(g, resolution_m=1.0).height_at([[0.5, 0.5]]).tolist()
    [1.5]
    """
    ground = check_xyz(ground_xyz, name="ground_xyz")
    resolution_m = check_positive(resolution_m, "resolution_m")
    spike_m = check_positive(spike_m, "spike_m")
    if len(ground) == 0:
        raise InvalidInputError("build_dtm needs at least one ground point, got none")
    ground = ground[_lowest_per_cell(ground, resolution_m / THIN_CELLS_PER_NODE)]
    origin = ground[:, :2].min(axis=0)
    ix, iy = _cell_index(ground[:, :2] + 0.5 * resolution_m, origin, resolution_m)
    shape = (int(iy.max()) + 1, int(ix.max()) + 1)
    grid = _median_per_cell(ix, iy, ground[:, 2], shape)
    if min(shape) >= 3:
        grid[np.abs(grid - _nan_median_filter(grid, SPIKE_WINDOW)) > spike_m] = np.nan
    filled = np.isfinite(grid)
    if not filled.any():
        raise InvalidInputError(f"build_dtm: no usable node in {len(ground)} ground points")
    if not filled.all():
        iy_all, ix_all = np.indices(shape)
        known = np.c_[ix_all[filled], iy_all[filled]].astype(np.float64)
        holes = np.c_[ix_all[~filled], iy_all[~filled]].astype(np.float64)
        grid[~filled] = _local_planes(known, grid[filled], holes)
        logger.debug("DTM: filled %d of %d nodes", int((~filled).sum()), grid.size)
    return Dtm(float(origin[0]), float(origin[1]), resolution_m, grid)


def height_above_ground(
    xyz: npt.ArrayLike,
    *,
    dtm: Dtm | None = None,
    ground_mask: npt.ArrayLike | None = None,
    **csf_options: Any,
) -> tuple[FloatArray, Dtm]:
    """Height of every point above the ground surface.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres.
    dtm : Dtm, optional
        The terrain to use; by default built from the ground points.
    ground_mask : array-like of shape (n_points,), bool, optional
        Known ground points; by default :func:`classify_ground` ``(xyz, **csf_options)``.
    **csf_options
        Passed to :func:`classify_ground` (``cloth_resolution_m`` also sets the DTM resolution).

    Returns
    -------
    hag : ndarray of shape (n_points,)
        Height above ground, metres.
    dtm : Dtm
        The terrain used.
    """
    xyz = check_xyz(xyz)
    if dtm is None:
        if ground_mask is None:
            mask = classify_ground(xyz, **csf_options)
        else:
            mask = np.asarray(ground_mask, dtype=bool)
            if mask.shape != (len(xyz),):
                raise InvalidInputError(
                    f"ground_mask must have shape ({len(xyz)},), got {mask.shape}"
                )
        dtm = build_dtm(xyz[mask], resolution_m=csf_options.get("cloth_resolution_m", 0.5))
    return xyz[:, 2] - dtm.height_at(xyz[:, :2]), dtm
