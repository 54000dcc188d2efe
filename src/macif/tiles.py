"""Plots larger than memory: square tiles with a buffer, merged without losing or doubling trees.

The semantics are lidR's LAScatalog: the area is cut into square *cores* of ``tile_size_m``;
each tile holds ``buffer_m`` of extra points on every side (a worker holds one buffered tile,
never the file), is processed as a plot, and keeps only the trees whose base — the stem centre
at breast height — lies in its core. Cores are half-open boxes ``[xmin, xmax) x [ymin, ymax)``
that tile the plane, so every tree belongs to exactly one tile.

The terrain is the plot's, not the tile's: before the tiles, the DTM of the whole file is
computed once (:func:`macif.segmentation.dtm_from_file`: two passes over chunks of the file,
each chunk read, decompressed and reduced by a worker, merged in file order) and every tile
measures heights above that DTM. It is, bit for bit, the DTM an untiled run builds in memory, so
a tree's heights above ground, sections and DBH are the same tiled and untiled (a tile that
filtered its own ground would move them by millimetres). The first pass also cuts every chunk
into the tiles' windows (raw files in a scratch folder, removed at the end), so the input is
decompressed twice in all, not once per tile, and a tile reads exactly the points, in file
order, that reading its window of the input would give.

Tree ids of a tiled run are ``tile.index * TILE_ID_STRIDE + local id`` (the local id is the one
the plot pipeline gave the tree inside its buffered tile, and seeds its random choices): unique,
deterministic for a given tiling, and known to the worker without any coordination, so per-tile
outputs are final as soon as the tile is done. A tiled and an untiled run of one plot number
their trees differently; match them by position (:func:`pair_trees_by_position`).

Tiles, not trees, are the unit of parallel work: stem detection and tree individualisation take
much of a plot's time and run inside one tile, so only a map over tiles keeps every core busy, and
the memory of a worker is that of one buffered tile whatever the input's size. Trees inside a
tile are fitted serially (nesting a second pool would only oversubscribe the cores), and only
those standing in or next to its core: the buffer's trees are segmented, as the context of the
core's, but fitted by the tile that owns them, so the fitting work follows the plot's trees, not
its buffered area.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ._arrays import stable_order
from ._atomic import atomic_path, atomic_write_text
from ._interrupts import interrupted
from ._typing import FloatArray
from ._validation import check_nonnegative, check_positive
from ._version import __version__
from .cloud import PointCloud
from .errors import InvalidInputError, NoTreesFoundError
from .figures import write_figures
from .inventory import PlotArea, ground_cells, mark_in_plot, merge_cells, model_heights
from .io import check_projected_crs, in_window, read_bounds, read_cloud
from .outputs import dumps_json, write_geojson, write_geopackage, write_inventory
from .parallel import DaskMap, ProcessMap, make_map, peak_memory_mb
from .pipeline import (
    TREE_COLUMNS,
    PlotConfig,
    PlotResult,
    TreeFailure,
    make_run_record,
    plot_area_of,
    process_plot,
    stated_plot,
)
from .report import write_run_report
from .segmentation import Dtm, dtm_from_file
from .table import Table

logger = logging.getLogger(__name__)

Bounds = tuple[float, float, float, float]

#: Default core side of a tile, metres: a 70 m buffered tile of a dense TLS plot (~5 million
#: points) stays near 2 GiB in one worker.
DEFAULT_TILE_SIZE_M = 50.0
#: Default buffer, metres: at least the largest crown radius plus the stem search radius (1 m),
#: so stem detection and tree individualisation see around every core tree as in the whole plot.
DEFAULT_BUFFER_M = 10.0
#: Tree ids of tile ``i`` are ``i * TILE_ID_STRIDE + local id``.
TILE_ID_STRIDE = 100_000
#: Half-height of the band around breast height whose points place a tree with no fitted centre.
_BASE_BAND_M = 0.25
#: A tile fits the trees whose stem points at breast height lie within this of its core, metres:
#: a fitted centre stays within a stem radius (< 0.5 m) of those points, so a tree the core owns
#: is never left unfitted.
_FIT_MARGIN_M = 1.0


@dataclass(frozen=True)
class Tile:
    """One tile of a plan: its half-open core and its buffered read window, file frame, metres.

    Attributes
    ----------
    index : int
        Position in the plan (row-major from the south-west corner).
    row, col : int
        Grid position (row along y, col along x).
    core : (xmin, ymin, xmax, ymax)
        Trees whose base lies in ``[xmin, xmax) x [ymin, ymax)`` belong to this tile.
    buffered : (xmin, ymin, xmax, ymax)
        The core grown by the buffer on every side: the points the tile is processed with.
    """

    index: int
    row: int
    col: int
    core: Bounds
    buffered: Bounds

    @property
    def name(self) -> str:
        """``tile_<row>_<col>``, used for per-tile output folders."""
        return f"tile_{self.row:03d}_{self.col:03d}"

    def in_core(self, x_m: Any, y_m: Any) -> np.ndarray:
        """Boolean mask of the file-frame positions inside the half-open core."""
        x, y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
        xmin, ymin, xmax, ymax = self.core
        return (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)


def plan_tiles(bounds: Sequence[float], *, tile_size_m: float, buffer_m: float) -> list[Tile]:
    """Square tiles covering ``bounds``, cores half-open, each with its buffered window.

    Parameters
    ----------
    bounds : (xmin, ymin, xmax, ymax)
        Extent to cover, file coordinates, metres (e.g. the first four values of
        :func:`macif.io.read_bounds`).
    tile_size_m : float
        Core side, metres.
    buffer_m : float
        Margin read around every core, metres.

    Returns
    -------
    list of Tile
        Row-major from ``(xmin, ymin)``; the cores of the last row and column end just past
        ``ymax`` / ``xmax``, so points on the far edges are covered too. A last strip narrower
        than the buffer joins the one before it (whose buffered window holds all its points
        anyway), so a plot a few metres wider than whole tiles is not cut into slivers that
        cost a whole buffered tile each.

    Examples
    --------
    >>> tiles = plan_tiles((0.0, 0.0, 100.0, 60.0), tile_size_m=50.0, buffer_m=10.0)
    >>> len(tiles), tiles[1].core[:2], tiles[1].buffered[:2]
    (4, (50.0, 0.0), (40.0, -10.0))
    >>> bool(tiles[3].in_core(100.0, 60.0)), bool(tiles[0].in_core(50.0, 10.0))
    (True, False)
    >>> [t.core for t in plan_tiles((0.0, 0.0, 103.0, 40.0), tile_size_m=50.0, buffer_m=10.0)]
    [(0.0, 0.0, 50.0, 40.00000000000001), (50.0, 0.0, 103.00000000000001, 40.00000000000001)]
    """
    try:
        xmin, ymin, xmax, ymax = (float(v) for v in bounds[:4])
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"bounds must be (xmin, ymin, xmax, ymax) in metres, got {bounds!r}"
        ) from None
    if not (np.isfinite([xmin, ymin, xmax, ymax]).all() and xmin <= xmax and ymin <= ymax):
        raise InvalidInputError(f"bounds must be finite with min <= max, got {bounds!r}")
    tile_size_m = check_positive(tile_size_m, "tile_size_m")
    buffer_m = check_nonnegative(buffer_m, "buffer_m")
    n_cols = _strips(xmax - xmin, tile_size_m, buffer_m)
    n_rows = _strips(ymax - ymin, tile_size_m, buffer_m)
    tiles = []
    for row in range(n_rows):
        y0 = ymin + row * tile_size_m
        y1 = np.nextafter(ymax, np.inf) if row == n_rows - 1 else y0 + tile_size_m
        for col in range(n_cols):
            x0 = xmin + col * tile_size_m
            x1 = np.nextafter(xmax, np.inf) if col == n_cols - 1 else x0 + tile_size_m
            core = (x0, y0, float(x1), float(y1))
            buffered = (x0 - buffer_m, y0 - buffer_m, float(x1) + buffer_m, float(y1) + buffer_m)
            tiles.append(Tile(len(tiles), row, col, core, buffered))
    return tiles


def _strips(extent_m: float, tile_size_m: float, buffer_m: float) -> int:
    """Number of ``tile_size_m`` strips covering ``extent_m``, a last one narrower than the
    buffer joined to the one before."""
    n = max(1, int(np.ceil(extent_m / tile_size_m)))
    if n > 1 and extent_m - (n - 1) * tile_size_m < buffer_m:
        n -= 1
    return n


@dataclass(frozen=True)
class TileOutcome:
    """What one tile produced: its core trees and sections (global ids), or why it failed."""

    tile: Tile
    trees: Table
    sections: Table
    failures: tuple[TreeFailure, ...]
    n_points: int
    timings_s: dict[str, float]
    peak_memory_mb: float
    crs_wkt: str | None = None
    error: str = ""
    ground_cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def _core_ground_cells(result: PlotResult, tile: Tile) -> np.ndarray:
    """The ground's footprint cells (:func:`macif.inventory.ground_cells`) of the tile's core
    points: the cores tile the plane, so the tiles' cells together are the whole plot's."""
    xy = result.cloud.xyz[:, :2] + result.cloud.offset[:2]
    core = tile.in_core(xy[:, 0], xy[:, 1])
    return ground_cells(xy[core], result.height_above_ground_m[core])


def _base_xy(result: PlotResult) -> dict[int, tuple[float, float]]:
    """File-frame base of every tree: its fitted centre, else its points around breast height."""
    trees = result.trees
    base = {
        int(t): (float(x), float(y))
        for t, x, y in zip(trees["tree_id"], trees["x_m"], trees["y_m"])
        if np.isfinite(x) and np.isfinite(y)
    }
    missing = {f.tree_id for f in result.failures} | {
        int(t) for t in trees["tree_id"] if int(t) not in base
    }
    ids = np.asarray(result.tree_id)
    rows = np.flatnonzero(np.isin(ids, sorted(missing - set(base))))
    rows = rows[stable_order(ids[rows])]  # the points of each tree together
    found, starts = np.unique(ids[rows], return_index=True)
    for t, sel in zip(found.tolist(), np.split(rows, starts[1:])):
        hag = result.height_above_ground_m[sel]
        xy = _points_base(result.cloud.xyz[sel], hag, result.config.breast_height_m)
        xy = xy + result.cloud.offset[:2]
        base[int(t)] = (float(xy[0]), float(xy[1]))
    return base


def _points_base(xyz: FloatArray, hag: FloatArray, breast_height_m: float) -> FloatArray:
    """Base of a tree from its points ``(n, 3)`` and their heights above ground, same frame: the
    median x, y of those within ``_BASE_BAND_M`` of breast height, else of them all, metres."""
    near = np.abs(hag - breast_height_m) <= _BASE_BAND_M
    return np.median(xyz[near, :2] if near.any() else xyz[:, :2], axis=0)


class _OutsideCoreError(Exception):
    """A tree a tile did not fit: its stem stands outside the tile's core (another tile's)."""


def _core_tree_map(tile: Tile, offset: FloatArray, breast_height_m: float) -> Callable[..., list]:
    """A ``tree_map`` for :func:`macif.process_plot` that fits only the trees the tile may own.

    A task is :func:`macif.pipeline.measure_tree`'s arguments (stem points in the local frame
    at ``offset``, their heights, ...). A stem whose points at breast height
    (:func:`_points_base`) lie more than ``_FIT_MARGIN_M`` outside the core belongs to another
    tile: it gets an exception instead of a fit, and :func:`_core_only` drops it, its base (the
    median of all its points at breast height, mostly these stem points) being outside the core
    too. The buffer's trees are segmented, as context for the core's, but not fitted.
    """
    xmin, ymin, xmax, ymax = tile.core
    m = _FIT_MARGIN_M

    def tree_map(function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> list:
        out: list[Any] = []
        for task in tasks:
            x, y = _points_base(task[0], task[1], breast_height_m) + offset[:2]
            if xmin - m <= x < xmax + m and ymin - m <= y < ymax + m:
                out.append(function(*task))
            else:
                out.append(_OutsideCoreError(f"tree {task[2]} stands outside {tile.name}'s core"))
        return out

    return tree_map


def _core_only(result: PlotResult, tile: Tile) -> tuple[Table, Table, tuple[TreeFailure, ...]]:
    """The trees, sections and failures of ``result`` whose base is in the core, ids made global."""
    base = _base_xy(result)
    keep = {t for t, (x, y) in base.items() if tile.in_core(x, y)}
    shift = tile.index * TILE_ID_STRIDE

    def relabel(table: Table) -> Table:
        if not len(table):
            return table
        ids = np.asarray(table["tree_id"], dtype=np.int64)
        sel = np.isin(ids, list(keep))
        return table.select(sel).with_columns(tree_id=ids[sel] + shift)

    failures = tuple(
        replace(f, tree_id=f.tree_id + shift) for f in result.failures if f.tree_id in keep
    )
    return relabel(result.trees), relabel(result.sections), failures


def process_tile(
    path: str | Path,
    tile: Tile,
    config: PlotConfig,
    outdir: str | Path | None = None,
    dtm: Dtm | None = None,
    points: CutPoints | None = None,
) -> TileOutcome:
    """Read one buffered tile, process it as a plot and keep its core trees.

    The unit of work of :func:`process_tiled`; it depends only on its arguments. The tile's
    points are read from ``points`` (the file :func:`process_tiled` cut for it) if given, else
    from its window of ``path``. Heights are measured above ``dtm`` (the plot's, in the file's
    local frame), else above the tile's own DTM. Only the trees standing within
    ``_FIT_MARGIN_M`` of the core are fitted (:func:`_core_tree_map`). A tile without trees
    gives empty tables; any other failure is returned in ``error``, never raised. With
    ``outdir``, the tile's ``trees.csv`` and ``sections.csv`` go to
    ``outdir/tiles/<tile.name>/``.
    """
    timings: dict[str, float] = {}
    empty = Table.from_rows([], columns=TREE_COLUMNS)
    n_points, crs_wkt, cells = 0, None, np.zeros((0, 2), np.int64)
    # the plot's shape is the whole plot's, applied to the merged trees (process_tiled)
    tile_config = replace(config, plot_radius_m=None, plot_center_m=None, plot_boundary=None)
    try:
        t0 = time.perf_counter()
        cloud = read_cloud(path, bounds=tile.buffered) if points is None else points.read(path)
        timings["read"] = time.perf_counter() - t0
        n_points, crs_wkt = len(cloud), cloud.crs_wkt
        try:
            fit_map = _core_tree_map(tile, cloud.offset, config.breast_height_m)
            result = process_plot(cloud, config=tile_config, dtm=dtm, tree_map=fit_map)
        except (NoTreesFoundError, InvalidInputError) as exc:
            if n_points >= 100 and not isinstance(exc, NoTreesFoundError):
                raise
            logger.info("%s: no trees (%s)", tile.name, exc)
            trees, sections, failures = empty, Table(), ()
        else:
            timings.update(result.timings_s)
            trees, sections, failures = _core_only(result, tile)
            cells = _core_ground_cells(result, tile)
            del result
        del cloud
        if outdir is not None:
            folder = Path(outdir) / "tiles" / tile.name
            folder.mkdir(parents=True, exist_ok=True)
            trees.to_csv(folder / "trees.csv")
            sections.to_csv(folder / "sections.csv")
    except Exception as exc:  # one bad tile never stops a run; a Ctrl-C does
        if interrupted():  # one that compiled code turned into its own error
            raise KeyboardInterrupt from exc
        logger.warning("%s failed: %s", tile.name, exc)
        return TileOutcome(
            tile, empty, Table(), (), n_points, timings, peak_memory_mb(), crs_wkt,
            f"{type(exc).__name__}: {exc}",
        )  # fmt: skip
    logger.info("%s: %d points, %d core trees", tile.name, n_points, len(trees))
    return TileOutcome(
        tile, trees, sections, failures, n_points, timings, peak_memory_mb(), crs_wkt,
        ground_cells=cells,
    )  # fmt: skip


@dataclass(frozen=True)
class TiledResult:
    """The merged result of a tiled run.

    Attributes
    ----------
    trees, sections : Table
        Every tile's core trees and their sections, ids ``tile * TILE_ID_STRIDE + local id``.
    tiles : tuple of TileOutcome
        Per-tile tables, point counts, timings and peak memory.
    failures : tuple of TreeFailure
        Failed trees (global ids) and failed tiles (``stage="tile"``, ``tree_id = -tile index-1``).
    timings_s : mapping of stage name to seconds
        Stage times summed over tiles, plus ``total`` (wall clock); ``ground`` includes the
        plot's DTM and the cutting of the tiles, before them (wall clock).
    config : PlotConfig
    source : str
    tile_size_m, buffer_m : float
    plot : PlotArea
        The plot of the whole file (its extent, the tiles' ground cells together), as an
        untiled run's; ``trees`` carry ``in_plot`` from it.
    height_curve : dict
        The Näslund height curve fitted on the merged trees (:func:`macif.inventory.model_heights`).
    """

    trees: Table
    sections: Table
    tiles: tuple[TileOutcome, ...]
    failures: tuple[TreeFailure, ...]
    timings_s: dict[str, float]
    config: PlotConfig
    source: str
    tile_size_m: float
    buffer_m: float
    plot: PlotArea
    height_curve: dict[str, Any]
    crs_wkt: str | None = None
    version: str = __version__
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_trees(self) -> int:
        """Number of trees in the merged table."""
        return len(self.trees)

    def run_record(self) -> dict[str, Any]:
        """The run record (``run.json``): config, tiling, per-stage time, peak memory, failures."""
        resources = {
            "peak_memory_mb": {
                "main": round(peak_memory_mb(), 1),
                "worker_max": round(max((t.peak_memory_mb for t in self.tiles), default=0.0), 1),
            },
            "tiles": [
                {
                    "name": t.tile.name,
                    "core": list(t.tile.core),
                    "n_points": t.n_points,
                    "n_trees": len(t.trees),
                    "peak_memory_mb": round(t.peak_memory_mb, 1),
                    "seconds": round(sum(v for k, v in t.timings_s.items() if k != "total"), 3),
                    "error": t.error,
                }
                for t in self.tiles
            ],
        }
        return make_run_record(
            version=self.version,
            source=self.source,
            n_points=int(sum(t.n_points for t in self.tiles)),
            crs_wkt=self.crs_wkt,
            config=self.config,
            trees=self.trees,
            timings_s=self.timings_s,
            failures=self.failures,
            extra=self.extra,
            tiling={"tiling": {"tile_size_m": self.tile_size_m, "buffer_m": self.buffer_m}},
            resources=resources,
            plot=self.plot,
            height_curve=self.height_curve,
        )


#: Tiles whose buffered windows cover the plot more than this many times over: a warning.
MAX_TILE_OVERLAP = 10.0


def _warn_of_overlap(
    tiles: Sequence[Tile], bounds: Bounds, tile_size_m: float, buffer_m: float
) -> None:
    """Warn when the buffered windows of ``tiles`` (clipped to ``bounds``) cover the plot more
    than :data:`MAX_TILE_OVERLAP` times: every point is then read and processed that many times
    (e.g. 1 m tiles with the 10 m buffer on a 30 m plot), which a larger tile avoids."""
    xmin, ymin, xmax, ymax = (float(v) for v in bounds[:4])
    area = (xmax - xmin) * (ymax - ymin)
    if area <= 0:
        return
    covered = sum(
        max(0.0, min(t.buffered[2], xmax) - max(t.buffered[0], xmin))
        * max(0.0, min(t.buffered[3], ymax) - max(t.buffered[1], ymin))
        for t in tiles
    )
    if covered > MAX_TILE_OVERLAP * area:
        logger.warning(
            "%d tiles of %g m with a %g m buffer process every point about %.0f times; use tiles "
            "larger than the buffer (the default is %g m)", len(tiles), tile_size_m, buffer_m,
            covered / area, DEFAULT_TILE_SIZE_M,
        )  # fmt: skip


def process_tiled(
    path: str | Path,
    *,
    tile_size_m: float = DEFAULT_TILE_SIZE_M,
    buffer_m: float = DEFAULT_BUFFER_M,
    config: PlotConfig | None = None,
    workers: int = 1,
    scheduler: Any = None,
    tile_map: Callable[..., list[Any]] | None = None,
    outdir: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    scratch_dir: str | Path | None = None,
) -> TiledResult:
    """Measure every tree of a large plot file tile by tile, in bounded memory.

    The plot's DTM is computed first (:func:`macif.segmentation.dtm_from_file`, its chunks read
    by the workers; unless heights come from a height field), its first pass cutting the file
    into the tiles, and shared by every tile, so trees are measured as by
    :func:`macif.process_plot` on the whole file.

    Parameters
    ----------
    path : str or Path
        A point-cloud file; LAS/LAZ are read in chunks (other formats whole, by each pass).
    tile_size_m : float, default=50.0
        Core side of a tile, metres (:data:`DEFAULT_TILE_SIZE_M`).
    buffer_m : float, default=10.0
        Margin read around each core, metres; at least the largest crown radius plus 1 m
        (:data:`DEFAULT_BUFFER_M`), so a tree near a core edge is measured as in the whole plot.
    config : PlotConfig, optional
        Plot settings, the same for every tile.
    workers : int, default=1
        Local processes working on the DTM's chunks, then on tiles (peak memory about
        ``workers`` tiles).
    scheduler : str or dask.distributed.Client, optional
        Run the tiles on this Dask cluster instead (its workers must see ``path`` and ``outdir``).
    tile_map : callable, optional
        ``tile_map(function, tasks) -> list`` overriding ``workers`` and ``scheduler``, for the
        DTM's chunks and the tiles.
    outdir : str or Path, optional
        Write each tile's ``trees.csv`` and ``sections.csv`` to ``outdir/tiles/<name>/``.
    progress : callable ``(done, total)``, optional
        Called as tiles finish.
    scratch_dir : str or Path, optional
        Where the DTM's first pass writes a raw copy of the file for its second pass, and the
        tiles' points (24 bytes a point per tile holding it: about three times the file's
        points in all with the default buffer), in a temporary folder removed at the end.
        Default: in ``outdir`` if given (which Dask workers must see anyway), else the
        system's temporary folder (then a cluster's workers must run on this machine).

    Returns
    -------
    TiledResult
    """
    config = config or PlotConfig()
    t_start = time.perf_counter()
    bounds = read_bounds(path)
    plot = stated_plot(config, bounds[:4])
    tiles = plan_tiles(bounds, tile_size_m=tile_size_m, buffer_m=buffer_m)
    logger.info("%s: %d tiles of %g m, buffer %g m", path, len(tiles), tile_size_m, buffer_m)
    _warn_of_overlap(tiles, bounds, tile_size_m, buffer_m)
    timings: dict[str, float] = {}
    # one map for the DTM's chunks and the tiles; progress is reported for the tiles
    mapper = tile_map or make_map(workers=workers, scheduler=scheduler)
    fields = _fields_of(path, bounds)
    check_projected_crs(fields.crs_wkt, str(path), fields.las_header)  # before any tile
    with contextlib.ExitStack() as stack:
        if isinstance(mapper, (ProcessMap, DaskMap)):
            stack.enter_context(mapper)  # workers (connection) kept from the DTM to the tiles
        scratch = stack.enter_context(
            _scratch_folder(scratch_dir if scratch_dir is not None else outdir)
        )
        if config.height_field is not None or fields.height_field is not None:
            # heights from a field of the file: no DTM; each tile reads its window, every field
            tasks = [(str(path), tile, config, outdir, None, None) for tile in tiles]
        else:
            # the DTM's first pass cuts the file into tiles; both passes read chunks in parallel
            t0 = time.perf_counter()
            _check_scratch_space(scratch, tiles, bounds)
            cutter = _TileCutter(tiles, fields, scratch)
            dtm = dtm_from_file(
                path, task_map=mapper, on_first_pass=cutter, scratch_dir=scratch,
                **config.ground_options(),
            )  # fmt: skip
            timings["ground"] = time.perf_counter() - t0
            cutter.check_complete(int(bounds[4]))
            cut = [cutter.points(tile) for tile in tiles]
            # largest first, so the last worker does not start a big tile when the others are done
            order = np.argsort([-c.n_points for c in cut], kind="stable")
            tasks = [(str(path), tiles[i], config, outdir, dtm, cut[i]) for i in order]
        if tile_map is None:
            mapper.progress = progress  # type: ignore[attr-defined]
        outcomes: list[TileOutcome] = sorted(
            mapper(process_tile, tasks), key=lambda o: o.tile.index
        )
    failures: list[TreeFailure] = []
    for o in outcomes:
        failures.extend(o.failures)
        if o.error:
            failures.append(TreeFailure(-o.tile.index - 1, "tile", f"{o.tile.name}: {o.error}"))
        for k, v in o.timings_s.items():
            if k != "total":
                timings[k] = timings.get(k, 0.0) + v
    trees = Table.concat([o.trees for o in outcomes if len(o.trees)])
    plot = plot or plot_area_of(config, bounds[:4], merge_cells([o.ground_cells for o in outcomes]))
    # the plot and the height curve of the whole plot, as untiled: on the merged trees
    trees, curve = model_heights(
        mark_in_plot(trees if len(trees) else Table.from_rows([], columns=TREE_COLUMNS), plot)
    )
    timings["total"] = time.perf_counter() - t_start
    return TiledResult(
        trees=trees,
        sections=Table.concat([o.sections for o in outcomes if len(o.sections)]),
        tiles=tuple(outcomes),
        failures=tuple(failures),
        timings_s=timings,
        config=config,
        source=str(path),
        tile_size_m=float(tile_size_m),
        buffer_m=float(buffer_m),
        plot=plot,
        height_curve=curve,
        crs_wkt=next((o.crs_wkt for o in outcomes if o.crs_wkt), None),
    )


def _fields_of(path: str | Path, bounds: Sequence[float]) -> PointCloud:
    """The file as an empty cloud: its frame, CRS and fields (LAS/LAZ: from the header alone).

    ``bounds`` are the file's (:func:`macif.io.read_bounds`): the window read lies beside them.
    """
    xmin, ymin = bounds[0] - 1.0, bounds[1] - 1.0
    return read_cloud(path, bounds=(xmin, ymin, xmin, ymin))


def _check_scratch_space(folder: Path, tiles: Sequence[Tile], bounds: Sequence[float]) -> None:
    """Refuse to start cutting tiles that would fill the disk of ``folder`` (24 bytes a point
    per tile holding it, points spread evenly over ``bounds``, and a raw copy of the file)."""
    xmin, ymin, xmax, ymax, n_points = bounds

    def area(box: Bounds) -> float:
        width = min(box[2], xmax) - max(box[0], xmin)
        height = min(box[3], ymax) - max(box[1], ymin)
        return max(width, 0.0) * max(height, 0.0)

    whole = (xmax - xmin) * (ymax - ymin)
    share = sum(area(t.buffered) for t in tiles) / whole if whole > 0 else len(tiles)
    needed = _ROW_BYTES * n_points * (share + 1)
    free = shutil.disk_usage(folder).free
    if needed > free:
        raise InvalidInputError(
            f"cutting {n_points} points into {len(tiles)} tiles needs about {needed / 1e9:.1f} GB "
            f"in {folder.parent}, which has {free / 1e9:.1f} GB free; write the outputs (or "
            "scratch_dir) to a larger disk"
        )


#: Prefix of the scratch folders of tiled runs.
_SCRATCH_PREFIX = ".macif-tiles-"


@contextlib.contextmanager
def _scratch_folder(parent: str | Path | None) -> Iterator[Path]:
    """A new temporary folder (in ``parent`` if given), removed with its files afterwards.

    In a ``parent`` of its own (the output folder), the scratch folders an interrupted run left
    are removed first; in the system's temporary folder, which other runs share, they are not.
    """
    if parent is not None:
        Path(parent).mkdir(parents=True, exist_ok=True)
        for stale in Path(parent).glob(f"{_SCRATCH_PREFIX}*"):
            logger.info("removing %s, left by an interrupted tiled run", stale)
            shutil.rmtree(stale, ignore_errors=True)
    folder = Path(tempfile.mkdtemp(prefix=_SCRATCH_PREFIX, dir=parent))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@dataclass(frozen=True)
class CutPoints:
    """One tile's points as cut from the input by :func:`process_tiled`, and their frame.

    Attributes
    ----------
    paths : tuple of str
        Files of raw ``float64`` local x, y, z rows, one per chunk of the input holding some of
        the tile's points, in file order.
    offset : (x, y, z)
        The input's local frame, metres.
    scale : (x, y, z) or None
        The input's coordinate quantum, metres (LAS/LAZ).
    crs_wkt : str or None
        The input's coordinate reference system.
    """

    paths: tuple[str, ...]
    offset: tuple[float, float, float]
    scale: tuple[float, float, float] | None
    crs_wkt: str | None

    @property
    def n_points(self) -> int:
        """Number of points of the tile."""
        return sum(Path(p).stat().st_size for p in self.paths) // _ROW_BYTES

    def read(self, source: str | Path) -> PointCloud:
        """The tile's cloud: the points ``read_cloud(source, bounds=tile.buffered)`` reads."""
        xyz = np.empty((self.n_points, 3), dtype="<f8")
        row = 0
        for path in self.paths:
            with open(path, "rb") as fh:
                part = xyz[row : row + Path(path).stat().st_size // _ROW_BYTES]
                fh.readinto(memoryview(part).cast("B"))
            row += len(part)
        return PointCloud(
            xyz, offset=self.offset, scale=self.scale, crs_wkt=self.crs_wkt, source=str(source)
        )


#: Bytes of one point in a tile's cut files (x, y, z as float64).
_ROW_BYTES = 24


class _TileCutter:
    """Cuts the chunks of a file into one file of points per (buffered tile, chunk).

    Called by the DTM's first pass with every chunk, in whichever process read it. A tile's
    files, in chunk order, hold its window's points in file order: exactly the points
    ``read_cloud(path, bounds=tile.buffered)`` reads, without decompressing the whole input once
    per tile. Each row of tiles first takes the band of points its buffered windows span, so a
    tile tests only the points of its band (work grows with points x rows, not x tiles).
    """

    def __init__(self, tiles: Sequence[Tile], fields: PointCloud, folder: Path) -> None:
        self.folder = folder
        self.offset = fields.offset
        self.scale = None if fields.scale is None else tuple(float(v) for v in fields.scale)
        self.crs_wkt = fields.crs_wkt
        self.rows: dict[int, list[Tile]] = {}
        for tile in tiles:
            self.rows.setdefault(tile.row, []).append(tile)

    def points(self, tile: Tile) -> CutPoints:
        """``tile``'s points, once the first pass is done."""
        paths = sorted(self.folder.glob(f"{tile.name}.*.xyz"))  # chunk numbers are zero-padded
        offset = tuple(float(v) for v in self.offset)
        return CutPoints(tuple(map(str, paths)), offset, self.scale, self.crs_wkt)  # type: ignore[arg-type]

    def __call__(self, xyz: FloatArray, k: int) -> None:
        """Write the points of chunk ``k`` ``(n, 3)``, local frame, to their tiles' files."""
        xy = xyz[:, :2]
        for row in self.rows.values():
            _, ymin, _, ymax = row[0].buffered
            band = np.flatnonzero(in_window(xy, self.offset, (-np.inf, ymin, np.inf, ymax)))
            band_xy = xy[band]
            for tile in row:
                keep = band[in_window(band_xy, self.offset, tile.buffered)]
                if len(keep):
                    path = self.folder / f"{tile.name}.{k:09d}.xyz"
                    with atomic_path(path) as tmp:
                        xyz[keep].astype("<f8", copy=False).tofile(tmp)
        (self.folder / f"seen.{k:09d}").write_text(str(len(xyz)))

    def check_complete(self, n_points: int) -> None:
        """Refuse to go on unless this process sees every chunk cut (the folder is shared)."""
        seen = sum(int(p.read_text()) for p in self.folder.glob("seen.*"))
        if seen != n_points:
            raise InvalidInputError(
                f"the tiles' scratch folder {self.folder} holds {seen} of the {n_points} points "
                "the workers cut: they do not share it with this process; give an outdir (or "
                "scratch_dir) that every worker sees"
            )


def write_tiled_outputs(result: TiledResult, outdir: str | Path, *, figures: bool = True) -> dict[str, Path]:
    """Merged ``trees.csv``, ``sections.csv``, ``stand.csv``, ``dbh_classes.csv``,
    ``trees.geojson`` (+ ``.gpkg``), with ``figures`` the figures and ``report.html`` of an
    untiled run (:func:`macif.report.write_run_report`), and ``run.json``.

    Per-tile tables are written by the workers (``outdir`` of :func:`process_tiled`);
    ``run.json`` is written last, so its presence means the run is complete.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    written = {"trees_csv": out / "trees.csv", "sections_csv": out / "sections.csv"}
    result.trees.to_csv(written["trees_csv"])
    result.sections.to_csv(written["sections_csv"])
    files, stand, classes = write_inventory(
        result.trees, result.plot, out, input_name=Path(result.source).name,
        class_width_m=result.config.dbh_class_width_m, height_curve=result.height_curve,
        sections=result.sections, breast_height_m=result.config.breast_height_m,
    )  # fmt: skip
    written.update(files)
    written["geojson"] = out / "trees.geojson"
    write_geojson(result.trees, written["geojson"], crs_wkt=result.crs_wkt)
    if write_geopackage(result.trees, out / "trees.gpkg", crs_wkt=result.crs_wkt):
        written["gpkg"] = out / "trees.gpkg"
    if figures:  # the map's origin: the south-west corner of the tiles, as a cloud's offset
        origin = tuple(float(np.floor(min((t.tile.core[k] for t in result.tiles), default=0.0))) for k in (0, 1))
        written.update(write_figures(result.trees, result.sections, out / "figures", origin, result.plot,
                                     result.height_curve, result.config.dbh_class_width_m,
                                     result.config.breast_height_m))  # fmt: skip
        written["report"] = write_run_report(result, out, written, stand=stand, classes=classes)
    written["run_json"] = out / "run.json"
    record = result.run_record()
    record["stand"] = stand
    record["outputs"] = {k: str(v.relative_to(out)) for k, v in written.items()}
    atomic_write_text(written["run_json"], dumps_json(record))
    return written


def pair_trees_by_position(
    a: Table, b: Table, *, max_distance_m: float = 0.5
) -> tuple[np.ndarray, np.ndarray, FloatArray]:
    """Pair the trees of two tables by nearest position (file frame), one to one, greedily.

    Each tree of ``a`` takes its nearest tree of ``b``; a tree of ``b`` claimed twice goes to the
    nearer claimant (for the optimal one-to-one assignment see :func:`macif.evaluate.match_trees`).

    Returns
    -------
    (index_a, index_b, distance_m)
        Row indices of matched pairs and their horizontal distances, metres; a tree with no
        partner within ``max_distance_m`` is left out.
    """
    from scipy.spatial import cKDTree

    xy_a = np.c_[np.asarray(a["x_m"], dtype=float), np.asarray(a["y_m"], dtype=float)]
    xy_b = np.c_[np.asarray(b["x_m"], dtype=float), np.asarray(b["y_m"], dtype=float)]
    ok_a, ok_b = np.isfinite(xy_a).all(axis=1), np.isfinite(xy_b).all(axis=1)
    if not ok_a.any() or not ok_b.any():
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    idx_b = np.flatnonzero(ok_b)
    dist, j = cKDTree(xy_b[ok_b]).query(xy_a[ok_a], distance_upper_bound=max_distance_m)
    ia = np.flatnonzero(ok_a)[np.isfinite(dist)]
    jb = idx_b[j[np.isfinite(dist)]]
    dist = dist[np.isfinite(dist)]
    order = np.argsort(dist, kind="stable")  # a partner claimed twice goes to the nearest
    keep = np.sort(order[np.unique(jb[order], return_index=True)[1]])
    return ia[keep], jb[keep], dist[keep]
