"""Ground, the digital terrain model (DTM) and height above ground.

Ground is found with the cloth simulation filter (CSF, Zhang et al. 2016) from the package
``cloth-simulation-filter``, as 3DFin does (the MACiF paper uses a 0.1 m class threshold). CSF runs
on the lowest point of every small cell (a few per cent of a dense cloud), a DTM is built from the
points it calls ground, then rebuilt once from all the points near it: the same surface as CSF on
every point in a fraction of the time.

Both steps only need the lowest point of every cell of a lattice fixed in the cloud's frame, a
reduction that merges chunk by chunk, and the DTM's nodes sit on a lattice fixed in that frame
too. So the DTM of a file streamed in chunks (:func:`dtm_from_file`) is, bit for bit, the DTM of
the whole cloud in memory (:func:`ground_dtm`), and the tiles of a plot can share it.

References
----------
Zhang, W., Qi, J., Wan, P., Wang, H., Xie, D., Wang, X., Yan, G. (2016). An easy-to-use airborne
LiDAR data filtering method based on cloth simulation. Remote Sensing 8(6), 501.
https://doi.org/10.3390/rs8060501
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from .._arrays import column_min
from .._atomic import atomic_path
from .._typing import FloatArray
from .._validation import check_positive, check_xy, check_xyz
from ..errors import InvalidInputError, NoTreesFoundError
from ..io import read_bounds, read_xyz_chunk, reads_in_chunks
from ..parallel import serial_map, thread_map

logger = logging.getLogger(__name__)

__all__ = [
    "Dtm",
    "build_dtm",
    "classify_ground",
    "dtm_from_file",
    "ground_dtm",
    "height_above_ground",
]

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
#: Largest difference between a DTM node and its window's median, metres (:func:`build_dtm`).
SPIKE_M = 0.3
#: Points per chunk of the ground filter's passes, in memory or streamed (bounds their memory;
#: the DTM does not depend on it).
CHUNK_POINTS = 2_000_000
#: Side (m) of the coarse cells whose 8-connected occupied groups are the cloud's islands. CSF
#: drapes one cloth per island: its cost grows with the cloth's area, and a 0.3 m cluster of 68
#: stray points 690 m from a 30 m plot kept one cloth over the whole box busy for over 13 minutes.
ISLAND_CELL_M = 5.0
#: Islands holding less than this share of the cloud's lowest points (all but the largest) are
#: strays (a photogrammetric ghost, a bird): no cloth of their own, so the DTM does not span the
#: empty box between them and the plot; their heights come from the nearest ground.
STRAY_ISLAND_SHARE = 0.01
#: Cell indices must fit in 32 bits (the two of a cell share one int64 key).
_MAX_CELL_INDEX = 2**31 - 1

#: ``read_chunk(k)``: chunk ``k`` of a cloud, ``(n, 3)`` local coordinates (chunks in file order).
ReadChunk = Callable[[int], FloatArray]
#: Chunk results merged at once: bounds the memory of a pass run as a parallel map.
_CHUNKS_PER_MERGE = 16
#: Points per chunk of a cloud in memory (:func:`ground_dtm`), whose chunks run on threads.
THREAD_CHUNK_POINTS = 250_000
#: Points of reduced chunks :class:`_LowestPerCell` keeps aside at least before merging them.
_MIN_MERGE_POINTS = 1_000_000


@dataclass(frozen=True)
class Dtm:
    """A raster of ground heights with bilinear interpolation.

    Attributes
    ----------
    x0_m, y0_m : float
        Coordinates of the node ``z[0, 0]``, metres, in the frame of the points it was built from
        (multiples of ``resolution_m`` when built here, so the DTMs of one frame share nodes).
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
        heights = np.empty(len(xy))
        for start in range(0, len(xy), THREAD_CHUNK_POINTS):  # a dozen temporaries per point
            stop = start + THREAD_CHUNK_POINTS
            heights[start:stop] = self._bilinear(xy[start:stop])
        return heights

    def _bilinear(self, xy: FloatArray) -> FloatArray:
        """:meth:`height_at` of checked points ``(n, 2)``, metres."""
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


def _cell_ij(xy: FloatArray, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Column and row of the ``size_m`` cell of every planar point, corners at multiples of
    ``size_m`` (a lattice fixed in the frame, not in the data)."""
    ij = np.floor(xy / size_m)
    if len(ij) and np.abs(ij).max() > _MAX_CELL_INDEX:
        raise InvalidInputError(
            f"coordinates up to {np.abs(xy).max():.0f} m are too far from the frame's origin for "
            f"{size_m:g} m cells; shift them to a local origin (macif.PointCloud.from_xyz)"
        )
    ij = ij.astype(np.int64)
    return ij[:, 0], ij[:, 1]


def _first_lowest(key: np.ndarray, z: FloatArray) -> np.ndarray:
    """Index of the lowest point of every key (of equal heights the first), ordered by key."""
    order = np.argsort(key, kind="stable")  # one sort, not lexsort's two: file order in a cell
    key, z = key[order], z[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    cell = np.repeat(np.arange(len(start)), np.diff(np.r_[start, len(key)]))
    at_lowest = np.flatnonzero(z == np.minimum.reduceat(z, start)[cell])
    return order[at_lowest[np.r_[True, cell[at_lowest][1:] != cell[at_lowest][:-1]]]]  # type: ignore[no-any-return]


class _LowestPerCell:
    """The lowest point of every occupied ``size_m`` cell (:func:`_cell_ij`), gathered chunk by
    chunk.

    Of equal heights in a cell the point added first wins, so chunks added in file order give
    the same points, in the same order (by cell), however the cloud was cut. Each chunk is
    reduced when added and kept aside; the kept chunks are merged into the cells once they hold
    as many points as the cells so far (one stable sort of the merged cells, then the chunks, in
    the order added), so the work grows with the points, not with chunks x cells.
    """

    def __init__(self, size_m: float) -> None:
        self.size_m = size_m
        self._key = np.empty(0, dtype=np.int64)  # sorted, one per cell
        self._xyz = np.empty((0, 3))
        self._pending: list[tuple[np.ndarray, FloatArray]] = []
        self._n_pending = 0

    def add(self, xyz: FloatArray) -> None:
        """Merge points ``(n, 3)``, metres, that come after every point added so far."""
        if len(xyz) == 0:
            return
        ix, iy = _cell_ij(xyz[:, :2], self.size_m)
        key = ix * 2**32 + iy  # sorts by column, then row
        first = _first_lowest(key, xyz[:, 2])
        self._pending.append((key[first], xyz[first]))
        self._n_pending += len(first)
        if self._n_pending >= max(len(self._key), _MIN_MERGE_POINTS):
            self._merge()

    def _merge(self) -> None:
        """Fold the kept chunks into the cells (a tie keeps the earlier point)."""
        if not self._pending:
            return
        key = np.concatenate([self._key, *(k for k, _ in self._pending)])
        xyz = np.concatenate([self._xyz, *(p for _, p in self._pending)])
        self._pending, self._n_pending = [], 0
        first = _first_lowest(key, xyz[:, 2])
        self._key, self._xyz = key[first], xyz[first]

    @property
    def points(self) -> FloatArray:
        """The lowest point of every occupied cell, ``(n_cells, 3)``, ordered by cell."""
        self._merge()
        return self._xyz


def _lowest_per_cell(xyz: FloatArray, size_m: float) -> FloatArray:
    """The lowest point of every occupied ``size_m`` cell of the points ``xyz``."""
    lowest = _LowestPerCell(size_m)
    lowest.add(xyz)
    return lowest.points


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


@contextmanager
def _one_openmp_thread(extension_path: str) -> Iterator[None]:
    """Run the OpenMP loops of the compiled extension at ``extension_path`` on one thread.

    CSF's cloth depends on its thread count (the benchmark plot: 592 742 of 625 247 cells
    ground on 2 threads, 593 154 on 1), so one thread gives the same ground in every process
    (main, pool or Dask worker) on every machine; CSF takes well under a second anyway.
    """
    try:
        openmp = ctypes.CDLL(extension_path)  # its symbols include those of its libgomp
        get_threads, set_threads = openmp.omp_get_max_threads, openmp.omp_set_num_threads
    except (OSError, AttributeError):  # built without OpenMP: one thread already
        yield
        return
    threads = get_threads()
    set_threads(1)
    try:
        yield
    finally:
        set_threads(threads)


def _run_csf(points: FloatArray, **params: Any) -> np.ndarray:
    """Boolean ground mask of ``points`` from CSF (cloth-simulation-filter), on one thread."""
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
    with _quiet_stdout(), _one_openmp_thread(CSF._CSF.__file__):
        csf.do_filtering(ground, non_ground, exportCloth=False)
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(ground, dtype=np.intp)] = True
    return mask


def _islands(xy: FloatArray, cell_m: float) -> list[np.ndarray]:
    """Indices of the points of each island, largest first: 8-connected groups of the occupied
    ``cell_m`` cells (found on the occupied cells only, so a vast empty box costs nothing)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ij = np.floor((xy - column_min(xy)) / cell_m).astype(np.int64)
    keys, point_cell = np.unique((ij[:, 0] << 32) | ij[:, 1], return_inverse=True)
    cells = np.c_[keys >> 32, keys & 0xFFFFFFFF]
    rows, cols = [], []
    for di, dj in ((0, 1), (1, -1), (1, 0), (1, 1)):  # each neighbour pair once
        neighbour = ((cells[:, 0] + di) << 32) | (cells[:, 1] + dj)
        at = np.minimum(np.searchsorted(keys, neighbour), len(keys) - 1)
        found = keys[at] == neighbour
        rows.append(np.flatnonzero(found))
        cols.append(at[found])
    row, col = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(row), np.int8), (row, col)), shape=(len(keys), len(keys)))
    _, cell_island = connected_components(graph, directed=False)
    island = cell_island[point_cell.ravel()]
    order = np.argsort(island, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(island[order])) + 1)
    return sorted(groups, key=len, reverse=True)


def _lowest_of_chunk(
    read_chunk: ReadChunk,
    k: int,
    cell_m: float,
    on_first_pass: Callable[[FloatArray, int], None] | None,
) -> tuple[FloatArray, int]:
    """First pass over chunk ``k``: its lowest point per cell and its number of points."""
    xyz = read_chunk(k)
    if on_first_pass is not None:
        on_first_pass(xyz, k)
    return _lowest_per_cell(xyz, cell_m), len(xyz)


def _lowest_near_cloth_of_chunk(
    read_chunk: ReadChunk, k: int, cloth: Dtm, band_m: float, cell_m: float
) -> tuple[FloatArray, int]:
    """Second pass over chunk ``k``: the lowest point per cell of its points within ``band_m``
    of the cloth."""
    xyz = read_chunk(k)
    near = np.abs(xyz[:, 2] - cloth.height_at(xyz[:, :2])) <= band_m
    return _lowest_per_cell(xyz[near], cell_m), len(xyz)


def _merged_pass(
    task_map: Any, function: Callable[..., tuple[FloatArray, int]], tasks: list[tuple[Any, ...]],
    cell_m: float,
) -> tuple[_LowestPerCell, int]:
    """Run ``function`` over the chunks and merge their lowest points in chunk order (a tie
    keeps the earlier chunk's point, as one pass over the whole cloud would)."""
    lowest, n_points = _LowestPerCell(cell_m), 0
    for first in range(0, len(tasks), _CHUNKS_PER_MERGE):
        for points, n in task_map(function, tasks[first : first + _CHUNKS_PER_MERGE]):
            lowest.add(points)
            n_points += n
    return lowest, n_points


def _ground_dtm(
    read_chunk: ReadChunk,
    n_chunks: int,
    *,
    task_map: Any = None,
    on_first_pass: Callable[[FloatArray, int], None] | None = None,
    cloth_resolution_m: float = 0.5,
    class_threshold_m: float = 0.1,
    rigidness: int = 2,
    slope_smooth: bool = True,
    iterations: int = 500,
) -> Dtm:
    """The DTM of a cloud read as ``n_chunks`` chunks in file order, each pass a map over them.

    Two passes: the lowest point per CSF cell, CSF on those and a first DTM; then the lowest
    point per thinning cell of the points within ``2 * class_threshold_m`` of it, and the DTM.
    Chunk results merge in chunk order, so the DTM depends neither on the chunks nor on the map
    (``task_map(function, tasks) -> list``, in this process when None).
    """
    cloth_resolution_m = check_positive(cloth_resolution_m, "cloth_resolution_m")
    class_threshold_m = check_positive(class_threshold_m, "class_threshold_m")
    task_map = task_map or serial_map
    cell_m = cloth_resolution_m / CSF_CELLS_PER_CLOTH_CELL
    tasks = [(read_chunk, k, cell_m, on_first_pass) for k in range(n_chunks)]
    lowest, n_points = _merged_pass(task_map, _lowest_of_chunk, tasks, cell_m)
    if n_points < 3:
        raise InvalidInputError(f"ground classification needs at least 3 points, got {n_points}")
    low = lowest.points
    _check_has_ground(len(low), len(low), cell_m)  # too small a footprint: skip CSF
    on_cloth = np.zeros(len(low), dtype=bool)
    islands = _islands(low[:, :2], ISLAND_CELL_M)
    draped = [islands[0]] + [m for m in islands[1:] if len(m) >= STRAY_ISLAND_SHARE * len(low)]
    for members in draped:
        on_cloth[members] = _run_csf(
            low[members],
            cloth_resolution_m=cloth_resolution_m,
            class_threshold_m=class_threshold_m,
            rigidness=rigidness,
            slope_smooth=slope_smooth,
            iterations=iterations,
        )
    if len(draped) > 1:
        logger.info("ground: %d islands more than %.0f m apart, one cloth each", len(draped),
                    ISLAND_CELL_M)
    if len(draped) < len(islands):
        strays = islands[len(draped):]
        logger.warning(
            "ground: %d small groups of points (%d lowest points) lie more than %.0f m from the "
            "rest of the cloud; left out of the ground, their heights come from the nearest "
            "ground", len(strays), sum(map(len, strays)), ISLAND_CELL_M,
        )
    _check_has_ground(len(low), int(on_cloth.sum()), cell_m)
    cloth = build_dtm(low[on_cloth], resolution_m=cloth_resolution_m)
    # one refinement from all the points near the cloth (the cloth is stiff at edges and slopes)
    thin_m = cloth_resolution_m / THIN_CELLS_PER_NODE
    tasks = [(read_chunk, k, cloth, 2 * class_threshold_m, thin_m) for k in range(n_chunks)]
    near, _ = _merged_pass(task_map, _lowest_near_cloth_of_chunk, tasks, thin_m)
    dtm = _dtm_of_thinned(near.points, cloth_resolution_m, SPIKE_M)
    logger.info(
        "ground: CSF on %d of %d points (lowest per %.3f m cell); DTM of %d x %d nodes from %d "
        "points near the cloth", len(low), n_points, cell_m, *dtm.z.shape, len(near.points),
    )
    return dtm


def ground_dtm(xyz: npt.ArrayLike, **csf_options: Any) -> Dtm:
    """The terrain of a cloud: CSF ground, a DTM from it, rebuilt once from the points near it.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates, metres, z up, in file order.
    **csf_options
        The settings of :func:`classify_ground` (``cloth_resolution_m`` is also the DTM's node
        spacing).

    Returns
    -------
    Dtm
        Nodes at multiples of ``cloth_resolution_m`` in the frame of ``xyz``; equal, bit for bit,
        to :func:`dtm_from_file` of a file holding these points.

    Raises
    ------
    NoTreesFoundError
        When the cloud has no ground (for example a single stem cut above the ground).
    """
    xyz = check_xyz(xyz)
    size = THREAD_CHUNK_POINTS  # the DTM does not depend on the chunks: threads share them
    n_chunks = max(1, -(-len(xyz) // size))
    return _ground_dtm(
        lambda k: xyz[k * size : (k + 1) * size], n_chunks, task_map=thread_map, **csf_options
    )


def dtm_from_file(
    path: str | os.PathLike[str],
    *,
    chunk_size: int = CHUNK_POINTS,
    task_map: Any = None,
    on_first_pass: Callable[[FloatArray, int], None] | None = None,
    scratch_dir: str | os.PathLike[str] | None = None,
    **csf_options: Any,
) -> Dtm:
    """:func:`ground_dtm` of a point-cloud file, streamed: two passes over LAS/LAZ chunks.

    Memory is that of a few chunks plus the lowest point per cell (a few per cent of the points).

    Parameters
    ----------
    path : str or path-like
        Any file :func:`macif.read_cloud` reads (formats other than LAS/LAZ are read whole).
    chunk_size : int, default=2_000_000
        Points per chunk; the result does not depend on it.
    task_map : callable, optional
        ``task_map(function, tasks) -> list`` running each pass's chunks, e.g. a
        :class:`macif.parallel.ProcessMap` (each task reads its chunk itself: LAS/LAZ are read
        in parallel); this process when None. The result does not depend on it.
    on_first_pass : callable ``(xyz, k)``, optional
        Called with every chunk of the first pass (chunk ``k``, ``(n, 3)`` local coordinates),
        in the process that read it; :func:`macif.tiles.process_tiled` cuts the file into
        tiles this way while it is read. Must pickle for a process map.
    scratch_dir : str or path-like, optional
        An existing folder the first pass writes every chunk to, raw (24 bytes a point), for the
        second pass to read instead of decompressing the file again; the caller removes it.
    **csf_options
        The settings of :func:`classify_ground`.

    Returns
    -------
    Dtm
        In the local frame of :func:`macif.read_cloud` ``(path)``, which every window of the file
        (``bounds=...``) shares.
    """
    n_points = read_bounds(path)[4]
    if not reads_in_chunks(path):
        chunk_size = max(n_points, 1)  # read whole anyway: once, not once per chunk
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise InvalidInputError(f"{path}: chunk_size must be >= 1, got {chunk_size!r}")
    n_chunks = max(1, -(-n_points // chunk_size))
    scratch = None if scratch_dir is None else str(scratch_dir)
    return _ground_dtm(
        _FileChunk(str(path), chunk_size, scratch), n_chunks, task_map=task_map,
        on_first_pass=on_first_pass, **csf_options,
    )  # fmt: skip


@dataclass(frozen=True)
class _FileChunk:
    """``read_chunk(k)`` of a file: its ``k``-th chunk of ``chunk_size`` points (picklable).

    With a ``scratch_dir``, the first read of a chunk also writes it there, raw, and later reads
    take that copy (bit for bit the same coordinates, without decompressing again).
    """

    path: str
    chunk_size: int
    scratch_dir: str | None = None

    def __call__(self, k: int) -> FloatArray:
        copy = None if self.scratch_dir is None else Path(self.scratch_dir) / f"chunk.{k:09d}.xyz"
        if copy is not None and copy.exists():
            return np.fromfile(copy, dtype="<f8").reshape(-1, 3)
        xyz = read_xyz_chunk(self.path, k, chunk_size=self.chunk_size)
        if copy is not None:
            with atomic_path(copy) as tmp:
                xyz.astype("<f8", copy=False).tofile(tmp)
        return xyz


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
    within ``2 * class_threshold_m`` of it (:func:`ground_dtm`), and every point within
    ``class_threshold_m`` of that DTM is ground.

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
    dtm = ground_dtm(
        xyz,
        cloth_resolution_m=cloth_resolution_m,
        class_threshold_m=class_threshold_m,
        rigidness=rigidness,
        slope_smooth=slope_smooth,
        iterations=iterations,
    )
    return np.abs(xyz[:, 2] - dtm.height_at(xyz[:, :2])) <= class_threshold_m  # type: ignore[no-any-return]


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
    # imported here: a pool worker that only fits stems does without scipy.spatial
    from scipy.spatial import cKDTree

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


def build_dtm(
    ground_xyz: npt.ArrayLike, *, resolution_m: float = 0.5, spike_m: float = SPIKE_M
) -> Dtm:
    """Raster of ground heights from ground points: median per cell, spikes removed, gaps filled.

    The points are first thinned to the lowest of every ``resolution_m / 10`` cell, so a dense
    vertical surface in the ground band (a stem's base) weighs no more than its footprint. Nodes
    sit at multiples of ``resolution_m`` in the points' frame; each takes the median height of
    the points within half a cell of it; a node more than ``spike_m`` away from the median of its
    5 x 5 neighbourhood is dropped; empty nodes are filled from a weighted plane through the 12
    nearest filled nodes.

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
    return _dtm_of_thinned(
        _lowest_per_cell(ground, resolution_m / THIN_CELLS_PER_NODE), resolution_m, spike_m
    )


def _dtm_of_thinned(ground: FloatArray, resolution_m: float, spike_m: float) -> Dtm:
    """:func:`build_dtm` of ground points already thinned to the lowest per thinning cell."""
    if len(ground) == 0:
        raise InvalidInputError("build_dtm needs at least one ground point, got none")
    ix, iy = _cell_ij(ground[:, :2] + 0.5 * resolution_m, resolution_m)  # the nearest node
    ix0, iy0 = int(ix.min()), int(iy.min())
    ix, iy = ix - ix0, iy - iy0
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
    return Dtm(ix0 * resolution_m, iy0 * resolution_m, resolution_m, grid)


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
        The terrain to use, in the frame of ``xyz``; by default :func:`build_dtm` of the
        ``ground_mask`` points when given, else :func:`ground_dtm` ``(xyz, **csf_options)``.
    ground_mask : array-like of shape (n_points,), bool, optional
        Known ground points.
    **csf_options
        Passed to :func:`ground_dtm` (``cloth_resolution_m`` also sets the DTM resolution).

    Returns
    -------
    hag : ndarray of shape (n_points,)
        Height above ground, metres.
    dtm : Dtm
        The terrain used.
    """
    xyz = check_xyz(xyz)
    if dtm is None and ground_mask is None:
        dtm = ground_dtm(xyz, **csf_options)
    elif dtm is None:
        mask = np.asarray(ground_mask, dtype=bool)
        if mask.shape != (len(xyz),):
            raise InvalidInputError(f"ground_mask must have shape ({len(xyz)},), got {mask.shape}")
        dtm = build_dtm(xyz[mask], resolution_m=csf_options.get("cloth_resolution_m", 0.5))
    return xyz[:, 2] - dtm.height_at(xyz[:, :2]), dtm
