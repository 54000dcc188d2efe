"""The main job: a plot's point cloud in, a tree table and stem profiles out.

``process_plot`` chains the stages — read, height above ground (above a DTM of CSF ground or a
given DTM, or an existing normalised-height field), stem detection and tree individualisation (or
an existing tree-id field), then :func:`macif.fit_stem` per tree — and returns a
:class:`PlotResult`. One tree that fails is recorded with its reason; the plot goes on.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ._arrays import column_max, column_min, stable_order
from ._interrupts import interrupted
from ._seeds import POSITION_CELL_M as POSITION_CELL_M  # the grid of position_key
from ._seeds import position_cell
from ._typing import FloatArray
from ._validation import check_choice, check_finite, check_positive, check_seed
from ._version import __version__
from .cloud import PointCloud
from .errors import InvalidInputError, NoTreesFoundError
from .fit import fit_circle
from .inventory import (
    TOP_BAND_M,
    PlotArea,
    ground_cells,
    height_status,
    mark_in_plot,
    model_heights,
    plot_area,
    read_plot_boundary,
)
from .io import check_projected_crs, read_cloud
from .isolation import ISOLATE_CHOICES
from .parallel import ProcessMap, release_free_memory
from .segmentation import Dtm, StemAxis, detect_stems, height_above_ground, individualize_trees
from .segmentation.stems import MIN_STRIPE_POINTS, stripe_mask
from .stem import GOOD_STATUSES, fit_stem, stem_method
from .table import Table

logger = logging.getLogger(__name__)

#: Columns of ``trees.csv`` in order: the tree table's contract (position, ground, DBH, height,
#: lean, taper, volume), whether the tree stands in the plot, plus quality and bookkeeping
#: columns (the outputs table of the README).
TREE_COLUMNS: tuple[str, ...] = (
    "tree_id",
    "x_m",
    "y_m",
    "z_ground_m",
    "dbh_m",
    "dbh_status",
    "dbh_quality",
    "dbh_ci_low_m",
    "dbh_ci_high_m",
    "height_m",
    "height_status",
    "height_measured_m",
    "lean_deg",
    "taper_m_per_m",
    "volume_m3",
    "in_plot",
    "n_points",
    "n_sections",
    "n_sections_ok",
    "method",
    "seed",
    "message",
)

ProgressCallback = Callable[[int, int], None]
#: ``segmented(cloud, tree_id, height_above_ground_m)`` of :func:`process_plot`.
SegmentedCallback = Callable[[PointCloud, np.ndarray, FloatArray], None]


@dataclass(frozen=True)
class PlotConfig:
    """Every setting of a plot run, recorded in ``run.json``.

    Attributes
    ----------
    method : str, default="macif"
        Section method: ``macif`` or a baseline (``lsq``, ``rht``, ``3dfin``, ``hyper_rlts``).
    seed : int, default=0
        Random seed; each tree's generator is derived from it and the tree id, so results do
        not depend on the order or the machine trees are processed on.
    breast_height_m : float, default=1.3
        Height of the DBH section above ground, metres.
    height_field, tree_id_field : str or None
        Use these attributes as height above ground / tree ids instead of computing them
        (default: detected by alias, see :data:`macif.cloud.HEIGHT_ALIASES`).
    stripe_m : (float, float), default=(0.7, 2.7)
        Height band for stem detection (the paper used a 2 m stripe), metres above ground.
    stem_radius_m : float, default=1.0
        Points within this horizontal distance of a stem axis are given to the circle fits.
    isolate : {"auto", "none"}, default="auto"
        Stem isolation of every tree's fit (:func:`macif.fit_stem`).
    cloth_resolution_m, class_threshold_m : float
        CSF ground-filter settings (class threshold 0.1 m as in the paper).
    max_height_m : float, default=60.0
        Points higher than this above ground are ignored as noise.
    plot_radius_m : float or None, default=None
        A circular plot of this radius, metres (:func:`macif.inventory.plot_area`); trees are in
        it by their stem position at breast height (``in_plot`` of the tree table).
    plot_center_m : (float, float) or None, default=None
        The circle's centre in the input's CRS (file frame), metres; default the centre of the
        cloud's x/y extent. Needs ``plot_radius_m``.
    plot_boundary : str or None, default=None
        A polygon plot from a file (GeoJSON; GeoPackage with pyogrio). Without a circle or a
        boundary, the plot is the ground's footprint.
    dbh_class_width_m : float, default=0.05
        Width of the DBH classes of ``dbh_classes.csv``, metres.
    """

    method: str = "macif"
    seed: int = 0
    breast_height_m: float = 1.3
    height_field: str | None = None
    tree_id_field: str | None = None
    stripe_m: tuple[float, float] = (0.7, 2.7)
    stem_radius_m: float = 1.0
    isolate: str = "auto"
    cloth_resolution_m: float = 0.5
    class_threshold_m: float = 0.1
    max_height_m: float = 60.0
    plot_radius_m: float | None = None
    plot_center_m: tuple[float, float] | None = None
    plot_boundary: str | None = None
    dbh_class_width_m: float = 0.05

    def __post_init__(self) -> None:
        """Check and normalise every setting (method name, numbers as floats): one-line errors."""
        values: dict[str, Any] = {"method": stem_method(self.method), "seed": check_seed(self.seed, allow_none=False)}
        values["isolate"] = check_choice(self.isolate, ISOLATE_CHOICES, "isolate")
        for name in ("breast_height_m", "stem_radius_m", "cloth_resolution_m",
                     "class_threshold_m", "max_height_m", "dbh_class_width_m"):  # fmt: skip
            values[name] = check_positive(_number(getattr(self, name), name), name)
        values.update(self._plot_settings())
        for name in ("height_field", "tree_id_field"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value):
                raise InvalidInputError(f"{name} must be an attribute name, got {value!r}")
        stripe = self.stripe_m
        if isinstance(stripe, str | bytes) or not hasattr(stripe, "__len__") or len(stripe) != 2:
            raise InvalidInputError(
                f"stripe_m must be two heights [low, high] in metres, got {stripe!r}"
            )
        low, high = (_number(v, "stripe_m") for v in stripe)
        if not (np.isfinite(low) and np.isfinite(high) and 0 <= low < high):
            raise InvalidInputError(
                f"stripe_m must be two finite heights with 0 <= low < high, got {list(stripe)}"
            )
        if not low <= values["breast_height_m"] <= high:
            raise InvalidInputError(
                f"stripe_m {[low, high]} must contain the breast height "
                f"{values['breast_height_m']:g} m; widen it or change breast_height_m"
            )
        values["stripe_m"] = (low, high)
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def _plot_settings(self) -> dict[str, Any]:
        """The plot's shape checked: a positive radius, a centre of two finite numbers that
        needs a radius, a boundary file that holds one polygon, not both a circle and a
        boundary."""
        values: dict[str, Any] = {}
        if self.plot_radius_m is not None:
            values["plot_radius_m"] = check_positive(
                _number(self.plot_radius_m, "plot_radius_m"), "plot_radius_m"
            )
        center = self.plot_center_m
        if center is not None:
            if self.plot_radius_m is None:
                raise InvalidInputError("plot_center_m needs plot_radius_m (the circle's radius)")
            if isinstance(center, str | bytes) or not hasattr(center, "__len__") or len(center) != 2:
                raise InvalidInputError(f"plot_center_m must be two coordinates [x, y], got {center!r}")
            values["plot_center_m"] = tuple(
                check_finite(_number(v, "plot_center_m"), "plot_center_m", "metres") for v in center
            )
        if self.plot_boundary is not None:
            if self.plot_radius_m is not None:
                raise InvalidInputError(
                    "give either plot_radius_m (a circle) or plot_boundary (a polygon), not both"
                )
            if not isinstance(self.plot_boundary, str | Path) or not Path(self.plot_boundary).is_file():
                raise InvalidInputError(
                    f"plot_boundary {self.plot_boundary!r} is not a file; give a GeoJSON or GeoPackage polygon"
                )
            read_plot_boundary(self.plot_boundary)  # a bad file fails here, before any work
            values["plot_boundary"] = str(self.plot_boundary)
        return values

    def ground_options(self) -> dict[str, float]:
        """The settings of the ground filter (:func:`macif.segmentation.ground_dtm`)."""
        return {
            "cloth_resolution_m": self.cloth_resolution_m,
            "class_threshold_m": self.class_threshold_m,
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary for JSON."""
        out = asdict(self)
        out["stripe_m"] = list(self.stripe_m)
        if self.plot_center_m is not None:
            out["plot_center_m"] = list(self.plot_center_m)
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PlotConfig:
        """Build from a mapping (a parsed config file); unknown keys and wrong types are errors."""
        if not isinstance(values, Mapping):
            raise InvalidInputError(
                f"settings must be a table of key = value pairs, got {type(values).__name__}"
            )
        known = set(cls.__dataclass_fields__)
        unknown = sorted(map(str, set(values) - known))
        if unknown:
            raise InvalidInputError(
                f"unknown configuration key(s) {', '.join(unknown)}; known keys: {', '.join(sorted(known))}"
            )
        return cls(**values)


@dataclass(frozen=True)
class TreeFailure:
    """A tree (or stage) that could not be measured, and why."""

    tree_id: int
    stage: str
    reason: str


@dataclass(frozen=True)
class PlotResult:
    """Everything a plot run produced.

    Attributes
    ----------
    trees : Table
        One row per tree (:data:`TREE_COLUMNS`); x/y in the input file's frame, metres.
    sections : Table
        Long table of every tree's sections (``tree_id`` first), x/y in the file's frame.
    cloud : PointCloud
        The input cloud.
    tree_id : ndarray of shape (n_points,)
        Tree id of every point (0 = none).
    height_above_ground_m : ndarray of shape (n_points,)
        Normalised height of every point, metres.
    ground_height_at : callable or None
        ``f(xy_local (n, 2)) -> z`` giving ground elevation (file frame z) under local x/y.
    failures : tuple of TreeFailure
    timings_s : mapping of stage name to seconds
    config : PlotConfig
    plot : PlotArea
        The plot (area, shape) the ``in_plot`` column and the stand table are about.
    height_curve : mapping
        The Näslund height curve fitted on the trees (:func:`macif.inventory.model_heights`).
    version : str
    """

    trees: Table
    sections: Table
    cloud: PointCloud
    tree_id: np.ndarray
    height_above_ground_m: FloatArray
    ground_height_at: Callable[[FloatArray], FloatArray] | None
    failures: tuple[TreeFailure, ...]
    timings_s: Mapping[str, float]
    config: PlotConfig
    plot: PlotArea
    height_curve: Mapping[str, Any]
    version: str = __version__
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_trees(self) -> int:
        """Number of trees in the table."""
        return len(self.trees)

    def run_record(self) -> dict[str, Any]:
        """The run record written as ``run.json``: configuration, seed, version, timings, failures."""
        return make_run_record(
            version=self.version,
            source=self.cloud.source,
            n_points=len(self.cloud),
            crs_wkt=self.cloud.crs_wkt,
            frame={"offset_m": [float(v) for v in self.cloud.offset]},
            config=self.config,
            trees=self.trees,
            timings_s=self.timings_s,
            failures=self.failures,
            extra=self.extra,
            plot=self.plot,
            height_curve=self.height_curve,
        )


def make_run_record(
    *,
    version: str,
    source: str | None,
    n_points: int,
    crs_wkt: str | None,
    config: PlotConfig,
    trees: Table,
    timings_s: Mapping[str, float],
    failures: tuple[TreeFailure, ...],
    extra: Mapping[str, Any],
    frame: Mapping[str, Any] | None = None,
    tiling: Mapping[str, Any] | None = None,
    resources: Mapping[str, Any] | None = None,
    plot: PlotArea | None = None,
    height_curve: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The run record (``run.json``) of a plot run, whole (:class:`PlotResult`) or tiled
    (:class:`macif.tiles.TiledResult`): input, configuration, seed, version, counts, timings
    and failures. ``frame`` (the local frame's offset), ``tiling`` and ``resources`` (memory,
    tiles) add the keys only one kind of run has; ``plot`` (the plot's area and shape, with any
    warning about it) adds ``plot``, ``height_curve`` the Näslund curve; ``extra`` comes last."""
    n_trees = len(trees)
    dbh = np.asarray(trees["dbh_m"], dtype=float) if n_trees else np.zeros(0)
    return {
        "macif_version": version,
        "input": source,
        "n_points": n_points,
        "crs_wkt": crs_wkt,
        **dict(frame or {}),
        "config": config.to_dict(),
        "seed": config.seed,
        **dict(tiling or {}),
        "n_trees": n_trees,
        "n_dbh_measured": int(np.isfinite(dbh).sum()),
        **({"plot": plot.to_dict()} if plot is not None else {}),
        **({"height_curve": dict(height_curve)} if height_curve is not None else {}),
        "timings_s": {k: round(v, 4) for k, v in timings_s.items()},
        **dict(resources or {}),
        "failures": [asdict(f) for f in failures],
        **dict(extra),
    }


def stated_plot(config: PlotConfig, extent_m: Any) -> PlotArea | None:
    """The circle or boundary plot of ``config`` (:func:`plot_area_of`), checked against the
    cloud's ``extent_m`` before any work: a plot wholly outside the cloud is an error there, not
    after the fits. None for a ground-footprint plot, known only after the ground filter."""
    if config.plot_radius_m is None and config.plot_boundary is None:
        return None
    return plot_area_of(config, extent_m, None)


def plot_area_of(config: PlotConfig, extent_m: Any, cells: np.ndarray | None) -> PlotArea:
    """The plot of a run's settings (:func:`macif.inventory.plot_area`): the circle or boundary
    of ``config``, else the footprint of the ground's ``cells``; ``extent_m`` is the cloud's
    ``(xmin, ymin, xmax, ymax)`` in the file frame (the centre of a circle by default)."""
    boundary = None if config.plot_boundary is None else read_plot_boundary(config.plot_boundary)
    return plot_area(
        extent_m=extent_m,
        radius_m=config.plot_radius_m,
        center_m=config.plot_center_m,
        boundary_m=boundary,
        boundary_name=Path(config.plot_boundary).name if config.plot_boundary else "",
        cells=cells,
    )


def _number(value: Any, name: str) -> float:
    """``value`` as a float when it is a real number (not a string or a boolean), else an error."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidInputError(f"{name} must be a number (metres), got {value!r}")
    return float(value)


def tree_seed(seed: int, tree_id: int) -> int:
    """The seed of one tree (a 63-bit integer): independent of processing order and machine.

    >>> tree_seed(0, 1) == tree_seed(0, 1) != tree_seed(0, 2)
    True
    """
    state = np.random.SeedSequence([int(seed), int(tree_id)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


def _check_projected(cloud: PointCloud) -> None:
    check_projected_crs(cloud.crs_wkt, cloud.source, cloud.las_header)
    if cloud.crs_wkt is None and len(cloud):
        # |x| is largest at an end of x's range: the bounds tell whether all are within 180
        lo, hi = column_min(cloud.xyz) + cloud.offset, column_max(cloud.xyz) + cloud.offset
        xy_extent = float((hi - lo)[:2].max())
        z_extent = float(hi[2] - lo[2])
        looks_like_degrees = (
            max(abs(lo[0]), abs(hi[0])) <= 180
            and max(abs(lo[1]), abs(hi[1])) <= 90
            and xy_extent < 0.05
            and z_extent > 10 * xy_extent
        )
        if looks_like_degrees:
            raise InvalidInputError(
                f"{cloud.source or 'cloud'}: x/y span {xy_extent:.5f} units against {z_extent:.1f} "
                "in z, so x/y look like degrees; reproject the cloud to a projected metric CRS"
            )


def _heights(
    cloud: PointCloud, config: PlotConfig, timings: dict[str, float], dtm: Dtm | None
) -> tuple[FloatArray, Dtm | None]:
    """Height above ground of every point (from a height field, else above ``dtm``, else above
    the cloud's own DTM) and the DTM used."""
    name = config.height_field or cloud.height_field
    if name is not None:
        if name not in cloud.attributes:
            raise InvalidInputError(f"{cloud.source}: no attribute named {name!r} for heights")
        logger.info("using the existing height field %r", name)
        return np.asarray(cloud.attributes[name], dtype=np.float64), None
    t0 = time.perf_counter()
    hag, dtm = height_above_ground(cloud.xyz, dtm=dtm, **config.ground_options())
    timings["ground"] = time.perf_counter() - t0
    return hag, dtm


def position_key(x_m: float, y_m: float) -> int:
    """A tree's seed key from where it stands (file-frame metres, 0.5 m cells).

    Detected trees are seeded by position, not by their id, so a tree gets the same random
    numbers whether the whole plot or one tile of it is processed (ids differ between the two).
    """
    ix, iy = (c % 2**31 for c in position_cell([x_m, y_m]))
    return ix * 2**31 + iy


def _segment(
    cloud: PointCloud,
    hag: FloatArray,
    config: PlotConfig,
    timings: dict[str, float],
    tree_map: Callable[..., list[Any]] | None,
) -> tuple[np.ndarray, dict[int, np.ndarray], dict[int, float], dict[int, int]]:
    """Tree id per point, stem point indices, height and random-seed key per tree."""
    id_field = config.tree_id_field or cloud.tree_id_field
    if id_field is not None:
        if id_field not in cloud.attributes:
            raise InvalidInputError(f"{cloud.source}: no attribute named {id_field!r} for tree ids")
        ids = np.asarray(cloud.attributes[id_field]).astype(np.int64)
        logger.info("using the existing tree-id field %r", id_field)
        stems, heights = {}, {}
        for t in np.unique(ids[ids > 0]):
            members = np.flatnonzero(ids == t)
            stems[int(t)] = members[_near_stem_axis(cloud.xyz[members], hag[members], config)]
            heights[int(t)] = float(np.max(hag[members]))
        return ids, stems, heights, {t: t for t in stems}
    t0 = time.perf_counter()
    axes = _stem_axes(cloud.xyz, hag, config, tree_map)
    timings["stem_detection"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg = individualize_trees(cloud.xyz, hag, axes, stem_radius_m=config.stem_radius_m)
    timings["individualisation"] = time.perf_counter() - t0
    stems = {int(a.stem_id): seg.stem_points(a.stem_id) for a in seg.stems}
    heights = {int(a.stem_id): float(h) for a, h in zip(seg.stems, seg.height_m)}
    keys = {
        int(a.stem_id): position_key(a.x_m + cloud.offset[0], a.y_m + cloud.offset[1])
        for a in seg.stems
    }
    return seg.tree_id, stems, heights, keys


def _stem_axes(
    xyz: FloatArray, hag: FloatArray, config: PlotConfig, tree_map: Callable[..., list[Any]] | None
) -> list[StemAxis]:
    """:func:`macif.segmentation.detect_stems` of the plot; with a running
    :class:`macif.parallel.ProcessMap`, in one of its workers (its kernels loaded while this
    process read the cloud and filtered the ground), on the stripe's points alone, while this
    process loads its own kernels for the stem fits (:meth:`~macif.parallel.ProcessMap.warm_up_caller`).
    The axes are the same either way.

    On the 30 m TLS plot of ``benchmarks/bench_plot.py``, alternating ``macif run --workers 2``
    runs (10 rounds each): 4.40 s median against 4.82 s with the detection in this process,
    after its warm-up (which then came before the reading).
    """
    detect = partial(detect_stems, stripe_m=config.stripe_m, rng=config.seed)
    if not (isinstance(tree_map, ProcessMap) and tree_map.running):
        return detect(xyz, hag)
    in_stripe = stripe_mask(hag, config.stripe_m)
    if in_stripe.sum() < MIN_STRIPE_POINTS:  # its error message gives the heights of every point
        return detect(xyz, hag)
    axes = tree_map.submit(detect, xyz[in_stripe], hag[in_stripe])
    tree_map.warm_up_caller()
    return axes.result()  # type: ignore[no-any-return]


def _near_stem_axis(xyz: FloatArray, hag: FloatArray, config: PlotConfig) -> np.ndarray:
    """Mask of a pre-segmented tree's points within ``stem_radius_m`` of its stem at breast height,
    above the ground (``class_threshold_m``).

    The stem centre is a HyperRLTS circle through the points 1.0-1.6 m above ground (within
    1.5 m of their median); a tree without such points keeps all its points.
    """
    band = (hag > config.breast_height_m - 0.3) & (hag < config.breast_height_m + 0.3)
    if band.sum() < 10:
        return np.ones(len(xyz), dtype=bool)
    xy = xyz[band, :2]
    near = np.hypot(*(xy - np.median(xy, axis=0)).T) < 1.5
    fit = fit_circle(xy[near], "hyper_rlts", seed=config.seed) if near.sum() >= 10 else None
    centre = np.array([fit.x_m, fit.y_m]) if fit else np.median(xy, axis=0)
    near = np.hypot(*(xyz[:, :2] - centre).T) <= config.stem_radius_m
    return near & (hag >= config.class_threshold_m)  # ground points under the tree are not stem


def measure_tree(
    xyz_local: FloatArray,
    hag: FloatArray,
    tree_id: int,
    config: PlotConfig,
    seed_key: int | None = None,
) -> Any:
    """Fit one tree's stem: its points in the local frame with z replaced by height above ground.

    Returns the :class:`macif.stem.StemResult`. This is the unit of work the parallel map ships
    to workers; it depends only on its arguments. The tree's seed comes from ``config.seed`` and
    ``seed_key`` (default: the tree id).
    """
    pts = np.column_stack([xyz_local[:, 0], xyz_local[:, 1], hag])
    return fit_stem(
        pts,
        method=config.method,
        seed=tree_seed(config.seed, tree_id if seed_key is None else seed_key),
        breast_height=config.breast_height_m,
        isolate=config.isolate,  # type: ignore[arg-type]
    )


def _tree_position(stem: Any, xyz: FloatArray, hag: FloatArray, breast_height_m: float) -> FloatArray:
    """A tree's position at breast height (local frame, metres): its DBH circle's centre; for a
    failed DBH the isolated stem's centre there, else the median of its points within 0.3 m of
    breast height (a tree without a DBH still stands somewhere: it is counted and mapped)."""
    if np.isfinite(stem.x_m):
        return np.array([stem.x_m, stem.y_m])
    iso = stem.isolation
    if iso is not None and iso.found:
        cx, cy, _ = iso.circle_at(np.array([breast_height_m]))
        return np.array([cx[0], cy[0]])
    near = np.abs(hag - breast_height_m) <= 0.3
    return np.median(xyz[near, :2], axis=0) if near.any() else np.full(2, np.nan)  # type: ignore[no-any-return]


def _tree_tops(
    cloud: PointCloud, hag: FloatArray, ids: np.ndarray, heights: Mapping[int, float]
) -> dict[int, tuple[int, FloatArray]]:
    """Per tree: its points at most ``TOP_BAND_M`` below its height, and their median position
    (file frame), for :func:`macif.inventory.height_status`."""
    order = stable_order(ids)
    found, start = np.unique(ids[order], return_index=True)
    tops: dict[int, tuple[int, FloatArray]] = {}
    for t, a, b in zip(found.tolist(), start, [*start[1:], len(order)]):
        if t not in heights:
            continue
        members = order[a:b]
        top = members[hag[members] >= heights[t] - TOP_BAND_M]
        xy = np.median(cloud.xyz[top, :2], axis=0) + cloud.offset[:2] if len(top) else np.full(2, np.nan)
        tops[t] = (len(top), xy)
    return tops


def _tree_row(
    tree_id: int,
    stem: Any,
    xy: FloatArray,
    offset: FloatArray,
    height: tuple[float, str],
    n_points: int,
    z_ground: float,
    config: PlotConfig,
) -> dict[str, Any]:
    status = np.asarray(stem.sections["status"]) if len(stem.sections) else np.array([])
    ok = np.isin(status, GOOD_STATUSES)
    return {
        "tree_id": tree_id,
        "x_m": xy[0] + offset[0],
        "y_m": xy[1] + offset[1],
        "z_ground_m": z_ground,
        "dbh_m": stem.dbh_m,
        "dbh_status": stem.dbh_status,
        "dbh_quality": stem.dbh_quality,
        "dbh_ci_low_m": stem.dbh_ci_low_m,
        "dbh_ci_high_m": stem.dbh_ci_high_m,
        "height_m": height[0],  # (measured height in metres, its status)
        "height_status": height[1],
        "height_measured_m": height[0],  # height_m may be modelled (inventory.model_heights)
        "lean_deg": stem.lean_deg,
        "taper_m_per_m": stem.taper_m_per_m,
        "volume_m3": stem.volume_m3,
        "n_points": n_points,
        "n_sections": len(stem.sections),
        "n_sections_ok": int(ok.sum()),
        "method": config.method,
        "seed": config.seed,
        "message": stem.message,
    }


def process_plot(
    path_or_cloud: str | Path | PointCloud,
    *,
    method: str | None = None,
    seed: int | None = None,
    breast_height: float | None = None,
    config: PlotConfig | None = None,
    progress: ProgressCallback | None = None,
    tree_map: Callable[..., list[Any]] | None = None,
    dtm: Dtm | None = None,
    segmented: SegmentedCallback | None = None,
) -> PlotResult:
    """Measure every tree of a plot cloud.

    Parameters
    ----------
    path_or_cloud : str, Path or PointCloud
        A point-cloud file (any format :func:`macif.read_cloud` reads) or a cloud.
    method : str, optional
        Section method (``macif``, ``lsq``, ``rht``, ``3dfin``, ``hyper_rlts``); default macif.
    seed : int, optional
        Random seed, recorded in every output; default 0.
    breast_height : float, optional
        Breast height above ground, metres; default 1.3.
    config : PlotConfig, optional
        Full settings; ``method``, ``seed`` and ``breast_height`` override its fields when given.
    progress : callable ``(done, total)``, optional
        Called after each tree.
    tree_map : callable, optional
        ``tree_map(function, list_of_argument_tuples) -> list`` used to run the per-tree fits
        (see :mod:`macif.parallel`); default: a plain loop in this process.
    dtm : Dtm, optional
        The terrain, in the cloud's local frame (e.g. :func:`macif.segmentation.dtm_from_file`
        of the plot a tile is cut from); default :func:`macif.segmentation.ground_dtm` of the
        cloud. Unused when heights come from a height field.
    segmented : callable ``(cloud, tree_id, height_above_ground_m)``, optional
        Called once the trees are found, before their stems are fitted, with the tree id and the
        height (metres) of every point: e.g. :class:`macif.outputs.TreeCloudWriter`, which writes
        the tree cloud meanwhile.

    Returns
    -------
    PlotResult

    Raises
    ------
    InvalidInputError
        Unreadable input, geographic coordinates, no usable heights.
    NoTreesFoundError
        No stem found; the message says what was measured and which setting to change.
    """
    overrides: dict[str, Any] = {}
    if method is not None:
        overrides["method"] = method  # PlotConfig normalises and checks it
    if seed is not None:
        overrides["seed"] = int(seed)
    if breast_height is not None:
        overrides["breast_height_m"] = float(breast_height)
    cfg = replace(config or PlotConfig(), **overrides)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    start = getattr(tree_map, "start", None)
    if start is not None:  # workers start up while this process filters the ground
        start()
    try:
        return _process(path_or_cloud, cfg, timings, t_start, tree_map, progress, dtm, segmented)
    finally:
        close = getattr(tree_map, "close", None)
        if close is not None:
            close()


def _process(
    path_or_cloud: str | Path | PointCloud,
    cfg: PlotConfig,
    timings: dict[str, float],
    t_start: float,
    tree_map: Callable[..., list[Any]] | None,
    progress: ProgressCallback | None,
    dtm: Dtm | None,
    segmented: SegmentedCallback | None = None,
) -> PlotResult:
    """The stages of :func:`process_plot` after the settings are resolved."""
    if isinstance(path_or_cloud, PointCloud):
        cloud = path_or_cloud
    else:
        t0 = time.perf_counter()
        cloud = read_cloud(path_or_cloud)
        timings["read"] = time.perf_counter() - t0
    if len(cloud) < 100:
        raise InvalidInputError(
            f"{cloud.source or 'cloud'}: only {len(cloud)} points; a plot needs thousands"
        )
    _check_projected(cloud)
    xy_local, offset_xy = cloud.xyz[:, :2], cloud.offset[:2]  # no shifted copy of the cloud
    extent = (*(column_min(xy_local) + offset_xy), *(column_max(xy_local) + offset_xy))
    plot = stated_plot(cfg, extent)
    hag, dtm = _heights(cloud, cfg, timings, dtm)
    ids, stems, heights, seed_keys = _segment(cloud, hag, cfg, timings, tree_map)
    if not stems:
        raise NoTreesFoundError(f"{cloud.source or 'cloud'}: no trees in the tree-id field")
    if segmented is not None:
        segmented(cloud, np.asarray(ids), hag)
    # before the fits, not after: a pool worker is still importing matplotlib now, but would
    # wait for the figures then (0.1 s less on the 30 m TLS plot's run, --workers 2)
    tops = _tree_tops(cloud, hag, np.asarray(ids), heights)
    top_status = dict(zip(tops, height_status([n for n, _ in tops.values()],
                                              [xy for _, xy in tops.values()], extent)))  # fmt: skip
    plot = plot or plot_area_of(cfg, extent, ground_cells(xy_local, hag, offset_m=offset_xy))

    tree_ids = sorted(stems)
    tasks = [(cloud.xyz[stems[t]], hag[stems[t]], t, cfg, seed_keys[t]) for t in tree_ids]
    t0 = time.perf_counter()
    results = _run_trees(tasks, tree_map, progress)
    timings["stem_fitting"] = time.perf_counter() - t0
    del tasks  # the trees' point copies
    release_free_memory()

    rows: list[dict[str, Any]] = []
    section_tables: list[Table] = []
    failures: list[TreeFailure] = []
    ground_at = dtm.height_at if dtm is not None else None
    for t, outcome in zip(tree_ids, results):
        if isinstance(outcome, BaseException):
            failures.append(TreeFailure(t, "stem_fitting", f"{type(outcome).__name__}: {outcome}"))
            continue
        stem = outcome
        xy = _tree_position(stem, cloud.xyz[stems[t]], hag[stems[t]], cfg.breast_height_m)
        if ground_at is not None and np.isfinite(xy).all():
            z_ground = float(ground_at(xy[None, :])[0])
        else:  # heights came from a field: the ground is where z - height is
            idx = stems[t]
            z_ground = float(np.median(cloud.xyz[idx, 2] - hag[idx])) if len(idx) else float("nan")
        height = (heights.get(t, float("nan")), top_status.get(t, "short"))
        rows.append(_tree_row(t, stem, xy, cloud.offset, height, len(stems[t]), z_ground, cfg))
        if stem.dbh_status == "failed":
            failures.append(TreeFailure(t, "dbh", stem.message or "no DBH"))
        if len(stem.sections):
            sec = stem.sections
            section_tables.append(
                Table(
                    {"tree_id": np.full(len(sec), t), **{c: sec[c] for c in sec.columns}}
                ).with_columns(
                    x_m=np.asarray(sec["x_m"]) + cloud.offset[0],
                    y_m=np.asarray(sec["y_m"]) + cloud.offset[1],
                    initial_x_m=np.asarray(sec["initial_x_m"]) + cloud.offset[0],
                    initial_y_m=np.asarray(sec["initial_y_m"]) + cloud.offset[1],
                )
            )
    timings["total"] = time.perf_counter() - t_start
    # in_plot, a placeholder of from_rows, is set from the trees' positions
    trees, curve = model_heights(mark_in_plot(Table.from_rows(rows, columns=TREE_COLUMNS), plot))
    logger.info("%s: %d trees, %d failures", cloud.name, len(trees), len(failures))
    return PlotResult(
        trees=trees,
        sections=Table.concat(section_tables),
        cloud=cloud,
        tree_id=np.asarray(ids),
        height_above_ground_m=hag,
        ground_height_at=ground_at,
        failures=tuple(failures),
        timings_s=timings,
        config=cfg,
        plot=plot,
        height_curve=curve,
    )


def _run_trees(
    tasks: list[tuple[Any, ...]],
    tree_map: Callable[..., list[Any]] | None,
    progress: ProgressCallback | None,
) -> list[Any]:
    """Run :func:`measure_tree` over the tasks; a failing tree yields its exception, not a crash."""
    if tree_map is not None:
        return tree_map(safe_measure_tree, tasks)
    out = []
    for i, task in enumerate(tasks, 1):
        out.append(safe_measure_tree(*task))
        if progress is not None:
            progress(i, len(tasks))
    return out


def safe_measure_tree(*args: Any) -> Any:
    """:func:`measure_tree` that returns the exception of a failing tree instead of raising
    (a Ctrl-C raises: numba reports one during a kernel as a ``SystemError``, a tree failed)."""
    try:
        return measure_tree(*args)
    except Exception as exc:  # one bad tree never stops a plot; a Ctrl-C does
        if interrupted():
            raise KeyboardInterrupt from exc
        logger.warning("tree %s failed: %s", args[2], exc)
        return exc
