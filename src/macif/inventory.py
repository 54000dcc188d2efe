"""A forest inventory of a plot: its area, the trees that stand in it, the stand per hectare.

Pure functions on :class:`macif.table.Table` (the tree table of :data:`macif.pipeline.TREE_COLUMNS`):

* :func:`plot_area` — the plot: a circle (exact area ``pi R^2``), a polygon read by
  :func:`read_plot_boundary` (GeoJSON; GeoPackage with ``pyogrio``), or the ground's footprint
  (the area of the :data:`FOOTPRINT_CELL_M` cells that hold a ground point,
  :func:`ground_cells`). :meth:`PlotArea.contains` says which trees stand in it, by their stem
  position at breast height (``x_m, y_m``); :func:`mark_in_plot` writes it as ``in_plot``.
* :func:`stand_table` — stems, basal area, quadratic mean diameter, mean and Lorey height and
  stem volume per hectare of the trees in the plot.
* :func:`dbh_classes` — stems and basal area per hectare by DBH class.
* :func:`height_status` and :func:`model_heights` — heights that are probably short (a sparse
  top, a top at the cloud's edge) and a Näslund height-diameter curve fitted on the others
  (:func:`fit_naslund`) that replaces them.

Coordinates are the input file's frame, metres; areas are hectares. The stand figures follow
the definitions of Husch, Beers & Kershaw, *Forest Mensuration* (4th ed., Wiley, 2003): basal
area ``g = pi d^2 / 4`` per tree, quadratic mean diameter ``sqrt(mean d^2)``, Lorey's height the
basal-area-weighted mean height ``sum(g h) / sum(g)``. The rules are described in
``docs/algorithms.md`` §9.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray
from .errors import InvalidInputError
from .stem import GOOD_STATUSES
from .table import Table

logger = logging.getLogger(__name__)

#: Side of the cells of the ground footprint, metres.
FOOTPRINT_CELL_M = 1.0
#: A point within this height of the ground (above or below it) is a ground point of the
#: footprint, metres.
GROUND_BAND_M = 0.3
#: Square metres in a hectare.
M2_PER_HA = 10_000.0
#: How ``volume_m3`` of the tree table is computed (:func:`macif.fit_stem`).
VOLUME_METHOD = "sum of section discs over the measured stem"
#: Columns of ``stand.csv`` (:func:`stand_table`).
STAND_COLUMNS: tuple[str, ...] = (
    "input",
    "area_ha",
    "area_source",
    "n_trees",
    "n_trees_without_dbh",
    "n_dbh_imputed",
    "basal_area_method",
    "stems_per_ha",
    "basal_area_m2_per_ha",
    "qmd_m",
    "mean_dbh_m",
    "mean_height_m",
    "lorey_height_m",
    "volume_m3_per_ha",
    "volume_method",
    "n_heights_modelled",
    "naslund_a",
    "naslund_b",
)
#: Columns of ``dbh_classes.csv`` (:func:`dbh_classes`).
DBH_CLASS_COLUMNS: tuple[str, ...] = (
    "class_low_m",
    "class_high_m",
    "n_trees",
    "n_dbh_imputed",
    "stems_per_ha",
    "basal_area_m2_per_ha",
)
#: A tree without a DBH gets the median diameter of its good sections from this far below
#: breast height (above the stump's flare) ...
PROFILE_BELOW_M = 0.5
#: ... to this far above it, metres ...
PROFILE_ABOVE_M = 1.5
#: ... when it has at least this many of them.
PROFILE_MIN_SECTIONS = 3
#: How a tree without a DBH gets a diameter for the stand (:func:`stand_diameters`), in order.
IMPUTATION_METHODS: tuple[str, ...] = ("stem profile", "height curve", "plot qmd")
#: A tree's top is judged on its points this far below its highest point, metres ...
TOP_BAND_M = 1.0
#: ... and is sparse (the top probably not seen: the height probably short) with fewer points.
MIN_TOP_POINTS = 10
#: A top closer than this to the cloud's x/y extent may be cut by it (the crown goes on
#: outside the cloud), metres.
TOP_EDGE_M = 1.0
#: Trees with a DBH and a measured height needed to fit the Näslund curve (two parameters).
MIN_NASLUND_TREES = 5
#: Slack of the DBH class limits, metres: a DBH of exactly 0.25 m falls in [0.25, 0.30).
_CLASS_SLACK_M = 1e-9


@dataclass(frozen=True)
class PlotArea:
    """The plot a stand table is about.

    Attributes
    ----------
    area_ha : float
        Area, hectares.
    area_source : str
        ``"circle"``, ``"boundary <file name>"`` or ``"ground footprint"``.
    center_m : (float, float) or None
        Centre of a circular plot, file frame, metres.
    radius_m : float or None
        Radius of a circular plot, metres.
    boundary_m : ndarray of shape (n, 2) or None
        Vertices of a polygon plot (not closed), file frame, metres.
    warnings : tuple of str
        Problems found (a plot partly outside the cloud's extent).
    """

    area_ha: float
    area_source: str
    center_m: tuple[float, float] | None = None
    radius_m: float | None = None
    boundary_m: FloatArray | None = None
    warnings: tuple[str, ...] = ()

    def contains(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> np.ndarray:
        """Boolean mask of the positions (file frame, metres) inside the plot.

        A circle holds the positions within ``radius_m`` of its centre (edge included), a
        polygon those inside it (even-odd rule); the ground footprint holds every position (the
        plot is the cloud). A NaN position is outside a circle or polygon.
        """
        x = np.asarray(x_m, dtype=np.float64).reshape(-1)
        y = np.asarray(y_m, dtype=np.float64).reshape(-1)
        if self.radius_m is not None and self.center_m is not None:
            with np.errstate(invalid="ignore"):
                return np.hypot(x - self.center_m[0], y - self.center_m[1]) <= self.radius_m  # type: ignore[no-any-return]
        if self.boundary_m is not None:
            return _in_polygon(x, y, self.boundary_m)
        return np.ones(len(x), dtype=bool)

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary for ``run.json``."""
        return {
            "area_ha": self.area_ha,
            "area_source": self.area_source,
            "center_m": None if self.center_m is None else list(self.center_m),
            "radius_m": self.radius_m,
            "n_boundary_vertices": None if self.boundary_m is None else len(self.boundary_m),
            "warnings": list(self.warnings),
        }


def _in_polygon(x: FloatArray, y: FloatArray, ring: FloatArray) -> np.ndarray:
    """Even-odd point-in-polygon test of every point against the ring's edges."""
    inside = np.zeros(len(x), dtype=bool)
    x0, y0 = ring[:, 0], ring[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        for a, b, c, d in zip(x0, y0, x1, y1):
            crosses = (b > y) != (d > y)
            x_cross = a + (y - b) * (c - a) / (d - b)
            inside ^= crosses & (x < x_cross)
    return inside


def polygon_area_m2(ring: npt.ArrayLike) -> float:
    """Area of a simple polygon (shoelace formula), square metres; vertices in either order."""
    xy = np.asarray(ring, dtype=np.float64)
    x, y = xy[:, 0] - xy[:, 0].mean(), xy[:, 1] - xy[:, 1].mean()
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def ground_cells(
    xy_m: npt.ArrayLike,
    height_above_ground_m: npt.ArrayLike,
    *,
    offset_m: npt.ArrayLike = (0.0, 0.0),
    cell_m: float = FOOTPRINT_CELL_M,
    band_m: float = GROUND_BAND_M,
) -> np.ndarray:
    """The cells of side ``cell_m`` holding a ground point (within ``band_m`` of the ground).

    Cells are indexed ``floor(x / cell_m), floor(y / cell_m)`` in the file frame
    (``xy_m + offset_m``: a cloud's local coordinates and its offset, so that only the ground
    points are shifted), so the cells of the parts of a cloud (tiles) are those of the whole:
    their union (:func:`merge_cells`) is the whole cloud's.

    Returns
    -------
    ndarray of shape (n_cells, 2), int64
        Unique cell indices, sorted.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    hag = np.asarray(height_above_ground_m, dtype=np.float64).reshape(-1)
    ground = np.abs(hag) <= band_m
    offset = np.asarray(offset_m, dtype=np.float64).reshape(2)
    return _unique_cells(np.floor((xy[ground] + offset) / cell_m).astype(np.int64))


def _unique_cells(cells: np.ndarray) -> np.ndarray:
    """The distinct rows of the ``(n, 2)`` int64 cell indices, sorted by column then row (as
    ``np.unique(axis=0)``, through one 1-D key: ten times faster on a plot's ground)."""
    if not len(cells):
        return np.zeros((0, 2), np.int64)
    low = cells.min(axis=0)
    rows = int(cells[:, 1].max() - low[1]) + 1
    key = np.unique((cells[:, 0] - low[0]) * rows + (cells[:, 1] - low[1]))
    return np.stack([key // rows + low[0], key % rows + low[1]], axis=1)


def merge_cells(parts: Sequence[np.ndarray]) -> np.ndarray:
    """The union of several :func:`ground_cells` results."""
    parts = [p for p in parts if len(p)]
    return _unique_cells(np.concatenate(parts)) if parts else np.zeros((0, 2), np.int64)


def plot_area(
    *,
    extent_m: Sequence[float],
    radius_m: float | None = None,
    center_m: Sequence[float] | None = None,
    boundary_m: npt.ArrayLike | None = None,
    boundary_name: str = "",
    cells: np.ndarray | None = None,
    cell_m: float = FOOTPRINT_CELL_M,
) -> PlotArea:
    """The plot: a circle, else a polygon, else the ground's footprint.

    Parameters
    ----------
    extent_m : (xmin, ymin, xmax, ymax)
        The cloud's x/y extent, file frame, metres.
    radius_m : float, optional
        A circular plot of this radius, metres; area ``pi R^2``.
    center_m : (float, float), optional
        Its centre, file frame, metres; default the centre of ``extent_m``.
    boundary_m : array-like of shape (n, 2), optional
        A polygon plot's vertices (:func:`read_plot_boundary`), file frame, metres.
    boundary_name : str
        Named in ``area_source`` (``"boundary <name>"``).
    cells : ndarray of shape (n_cells, 2), optional
        The ground's cells (:func:`ground_cells`): the plot when neither a circle nor a polygon
        is given; its area is their number times ``cell_m^2``.

    Returns
    -------
    PlotArea
        With a warning (also logged) when the circle or polygon reaches past ``extent_m``: its
        area is still the stated one, though part of it holds no points.

    Raises
    ------
    InvalidInputError
        When the circle or polygon lies wholly outside ``extent_m`` (e.g. a centre given in
        local coordinates for a cloud in UTM).
    """
    xmin, ymin, xmax, ymax = (float(v) for v in extent_m)
    if radius_m is not None:
        cx, cy = ((xmin + xmax) / 2, (ymin + ymax) / 2) if center_m is None else center_m
        lo, hi = (cx - radius_m, cy - radius_m), (cx + radius_m, cy + radius_m)
        plot = PlotArea(math.pi * radius_m**2 / M2_PER_HA, "circle", (float(cx), float(cy)),
                        float(radius_m))  # fmt: skip
        what = f"the plot circle (centre {cx:.2f} {cy:.2f}, radius {radius_m:g} m)"
    elif boundary_m is not None:
        ring = np.asarray(boundary_m, dtype=np.float64)
        lo, hi = tuple(ring.min(axis=0)), tuple(ring.max(axis=0))
        source = f"boundary {boundary_name}".strip()
        plot = PlotArea(polygon_area_m2(ring) / M2_PER_HA, source, boundary_m=ring)
        what = f"the plot boundary {boundary_name}".rstrip()
    else:
        if cells is None:
            raise InvalidInputError("the ground footprint needs the ground's cells")
        return PlotArea(len(cells) * cell_m**2 / M2_PER_HA, "ground footprint")
    if hi[0] < xmin or lo[0] > xmax or hi[1] < ymin or lo[1] > ymax:
        raise InvalidInputError(
            f"{what} lies outside the cloud's extent x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}.."
            f"{ymax:.2f}: no tree can stand in it; give it in the cloud's coordinates"
        )
    if lo[0] < xmin or lo[1] < ymin or hi[0] > xmax or hi[1] > ymax:
        message = (
            f"{what} reaches past the cloud's extent x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}.."
            f"{ymax:.2f}: the stand is per its full area {plot.area_ha:.4f} ha"
        )
        logger.warning("%s", message)
        plot = PlotArea(plot.area_ha, plot.area_source, plot.center_m, plot.radius_m,
                        plot.boundary_m, (message,))  # fmt: skip
    return plot


def read_plot_boundary(path: str | Path) -> FloatArray:
    """The vertices of a plot's polygon from a GeoJSON file (``.geojson``, ``.json``) or a
    GeoPackage (``.gpkg``, needs ``pyogrio``: ``pip install 'macif[gis]'``).

    The file holds one polygon (a Polygon, or a MultiPolygon of one part, as a geometry, a
    Feature or the one feature of a FeatureCollection) without holes, in the cloud's CRS.

    Returns
    -------
    ndarray of shape (n, 2)
        The exterior ring's vertices (the closing vertex dropped), metres.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".geojson", ".json"):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InvalidInputError(f"plot boundary {path}: {exc}") from None
        rings = _geojson_rings(doc, path)
    elif suffix == ".gpkg":
        rings = _gpkg_rings(path)
    else:
        raise InvalidInputError(
            f"plot boundary {path}: unknown format {suffix!r}; give a .geojson or .gpkg file"
        )
    if len(rings) != 1:
        raise InvalidInputError(
            f"plot boundary {path}: a polygon with {len(rings) - 1} hole(s); holes are not "
            "supported, give the outer boundary only"
        )
    ring = np.asarray(rings[0], dtype=np.float64)[:, :2]
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    if len(ring) < 3 or not np.isfinite(ring).all() or polygon_area_m2(ring) <= 0:
        raise InvalidInputError(f"plot boundary {path}: the polygon has no area")
    return ring


def _geojson_rings(doc: Any, path: Path) -> list[Any]:
    """The rings of the one polygon of a GeoJSON document."""
    if isinstance(doc, dict) and doc.get("type") == "FeatureCollection":
        features = doc.get("features") or []
        if len(features) != 1:
            raise InvalidInputError(
                f"plot boundary {path}: {len(features)} features; give a file with one polygon"
            )
        doc = features[0]
    if isinstance(doc, dict) and doc.get("type") == "Feature":
        doc = doc.get("geometry")
    kind = doc.get("type") if isinstance(doc, dict) else None
    coords = doc.get("coordinates") if isinstance(doc, dict) else None
    if kind == "MultiPolygon" and isinstance(coords, list) and len(coords) == 1:
        kind, coords = "Polygon", coords[0]
    if kind != "Polygon" or not isinstance(coords, list) or not coords:
        raise InvalidInputError(
            f"plot boundary {path}: expected one Polygon, got {kind or type(doc).__name__}"
        )
    return coords


def _gpkg_rings(path: Path) -> list[Any]:
    """The rings of the one polygon of a GeoPackage's first layer (pyogrio, imported here:
    an optional dependency)."""
    try:
        from pyogrio.raw import read as ogr_read
    except ImportError:
        raise InvalidInputError(
            f"plot boundary {path}: reading a GeoPackage needs pyogrio (pip install "
            "'macif[gis]'); or give the boundary as GeoJSON"
        ) from None
    try:
        geometries = ogr_read(str(path), read_geometry=True)[2]
    except Exception as exc:  # pyogrio's errors (DataSourceError, ...) have no common base here
        raise InvalidInputError(f"plot boundary {path}: {str(exc).splitlines()[0]}") from None
    if geometries is None or len(geometries) != 1:
        n = 0 if geometries is None else len(geometries)
        raise InvalidInputError(
            f"plot boundary {path}: {n} features; give a file with one polygon"
        )
    try:
        return _wkb_polygon_rings(bytes(geometries[0]), path)
    except struct.error:
        raise InvalidInputError(f"plot boundary {path}: a truncated polygon geometry") from None


def _wkb_polygon_rings(wkb: bytes, path: Path) -> list[list[tuple[float, ...]]]:
    """The rings of a WKB Polygon (or MultiPolygon of one part), 2-D or with z (ISO or EWKB)."""
    order = "<" if wkb[:1] == b"\x01" else ">"
    kind = struct.unpack_from(order + "I", wkb, 1)[0]
    iso, base = divmod(kind & 0x0FFFFFFF, 1000)  # ISO: 1000 z, 2000 m, 3000 zm; EWKB: flags
    dims = 2 + (bool(kind & 0x80000000) or iso in (1, 3)) + (bool(kind & 0x40000000) or iso in (2, 3))
    if base == 6:  # MultiPolygon: its one part
        if struct.unpack_from(order + "I", wkb, 5)[0] != 1:
            raise InvalidInputError(f"plot boundary {path}: a MultiPolygon of several parts")
        return _wkb_polygon_rings(wkb[9:], path)
    if base != 3:
        raise InvalidInputError(f"plot boundary {path}: expected a Polygon, got WKB type {kind}")
    n_rings = struct.unpack_from(order + "I", wkb, 5)[0]
    pos, rings = 9, []
    for _ in range(n_rings):
        n = struct.unpack_from(order + "I", wkb, pos)[0]
        values = struct.unpack_from(order + f"{n * dims}d", wkb, pos + 4)
        rings.append([tuple(values[i : i + 2]) for i in range(0, n * dims, dims)])
        pos += 4 + 8 * n * dims
    return rings


def height_status(
    n_top_points: npt.ArrayLike, top_xy_m: npt.ArrayLike, extent_m: Sequence[float]
) -> np.ndarray:
    """``"measured"``, or ``"short"`` where a tree's height (the top of its points above ground)
    is probably short.

    A height is probably short when the tree's top is sparse — fewer than
    :data:`MIN_TOP_POINTS` of its points at most :data:`TOP_BAND_M` below its height, so the
    top was probably not seen (occluded by crowns below it, beyond the scanner's range) — or
    when its top (the median position of those points) is within :data:`TOP_EDGE_M` of the
    cloud's x/y extent, where the crown may go on outside the cloud. A crown cut by a
    neighbour's is not detected by these rules. A tiled run judges the edge by the tile's
    buffered window, which a buffer wider than the crowns keeps away from its core trees' tops.

    Parameters
    ----------
    n_top_points : array-like of shape (n_trees,)
        Points of each tree at most :data:`TOP_BAND_M` below its height.
    top_xy_m : array-like of shape (n_trees, 2)
        Position of each tree's top, file frame, metres (NaN: no points, short).
    extent_m : (xmin, ymin, xmax, ymax)
        The cloud's x/y extent, file frame, metres.
    """
    n = np.asarray(n_top_points, dtype=np.float64).reshape(-1)
    xy = np.asarray(top_xy_m, dtype=np.float64).reshape(-1, 2)
    xmin, ymin, xmax, ymax = (float(v) for v in extent_m)
    with np.errstate(invalid="ignore"):
        inside = (
            (xy[:, 0] >= xmin + TOP_EDGE_M) & (xy[:, 0] <= xmax - TOP_EDGE_M)
            & (xy[:, 1] >= ymin + TOP_EDGE_M) & (xy[:, 1] <= ymax - TOP_EDGE_M)
        )  # fmt: skip
    return np.where(inside & (n >= MIN_TOP_POINTS), "measured", "short").astype(object)


def naslund_height(dbh_m: npt.ArrayLike, a: float, b: float) -> FloatArray:
    """Näslund's height curve ``h = 1.3 + d^2 / (a + b d)^2`` (Näslund 1936), metres.

    Parameters
    ----------
    dbh_m : array-like
        Diameters at breast height, metres.
    a, b : float
        The curve's parameters (:func:`fit_naslund`), for ``d`` in metres.

    Examples
    --------
    >>> round(float(naslund_height(0.3, 0.02, 0.2)[0]), 2)  # 1.3 + 0.09 / 0.08^2
    15.36
    """
    d = np.asarray(dbh_m, dtype=np.float64).reshape(-1)
    return 1.3 + d**2 / (a + b * d) ** 2  # type: ignore[no-any-return]


def fit_naslund(dbh_m: npt.ArrayLike, height_m: npt.ArrayLike) -> tuple[float, float] | None:
    """Fit Näslund's curve (:func:`naslund_height`) by least squares on its linear form
    ``d / sqrt(h - 1.3) = a + b d`` (Näslund 1936; ``docs/algorithms.md`` §9).

    Only trees with a finite positive DBH and a height above 1.3 m are used; with fewer than
    :data:`MIN_NASLUND_TREES`, or a fit whose curve is not increasing (``b <= 0``) or has a
    pole (``a + b d <= 0`` at some fitted DBH), there is no curve (``None``).

    Returns
    -------
    (a, b) or None
    """
    d = np.asarray(dbh_m, dtype=np.float64).reshape(-1)
    h = np.asarray(height_m, dtype=np.float64).reshape(-1)
    ok = np.isfinite(d) & np.isfinite(h) & (d > 0) & (h > 1.3)
    if ok.sum() < MIN_NASLUND_TREES or np.ptp(d[ok]) <= 0:
        return None
    y = d[ok] / np.sqrt(h[ok] - 1.3)
    design = np.c_[np.ones(ok.sum()), d[ok]]
    (a, b), *_ = np.linalg.lstsq(design, y, rcond=None)
    if b <= 0 or np.any(a + b * d[ok] <= 0):
        return None
    return float(a), float(b)


def model_heights(trees: Table) -> tuple[Table, dict[str, Any]]:
    """Heights modelled where they are missing or probably short.

    The Näslund curve (:func:`fit_naslund`) is fitted on the trees with a DBH whose
    ``height_status`` is ``"measured"``; a tree with a DBH whose height is missing or
    ``"short"`` gets the curve's height (``height_status = "modelled"``), unless its measured
    height, a lower bound, is higher (it stays ``"short"``). Without a curve nothing changes.
    The measured heights are read from ``height_measured_m`` and stay there; the result
    depends only on them and on which trees are ``"measured"``, so modelling a modelled table
    again (a tiled run's merged trees) gives the same heights.

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``dbh_status``, ``height_measured_m``, ``height_status``).

    Returns
    -------
    (Table, dict)
        The tree table with ``height_m`` and ``height_status`` set, and the curve: ``{"model": "naslund", "a", "b", "n_trees", "rmse_m", "n_modelled"}`` (``a``, ``b``
        None without a curve).
    """
    if not len(trees):
        return trees, _curve(None, 0, math.nan, 0)
    measured = np.asarray(trees["height_measured_m"], dtype=np.float64)
    status = np.asarray(trees["height_status"]).astype(str)
    reliable = (status == "measured") & np.isfinite(measured)
    has = _with_dbh(trees)
    d = np.asarray(trees["dbh_m"], dtype=np.float64)
    curve = fit_naslund(d[has & reliable], measured[has & reliable])
    height, new_status = measured.copy(), np.where(reliable, "measured", "short").astype(object)
    n_modelled, rmse = 0, math.nan
    if curve is not None:
        fitted = naslund_height(d, *curve)
        rmse = float(np.sqrt(np.mean((fitted - measured)[has & reliable] ** 2)))
        use = has & ~reliable & ~(measured > fitted)
        height[use], new_status[use] = fitted[use], "modelled"
        n_modelled = int(use.sum())
    return trees.with_columns(height_m=height, height_status=new_status), _curve(curve, int((has & reliable).sum()), rmse, n_modelled)


def _curve(curve: tuple[float, float] | None, n: int, rmse: float, n_modelled: int) -> dict[str, Any]:
    """The height curve's record (``run.json``)."""
    a, b = curve if curve is not None else (None, None)
    return {"model": "naslund", "a": a, "b": b, "n_trees": n, "rmse_m": rmse, "n_modelled": n_modelled}


def mark_in_plot(trees: Table, plot: PlotArea) -> Table:
    """The tree table with its ``in_plot`` column (bool) set from the trees' ``x_m, y_m``."""
    if not len(trees):
        return trees.with_columns(in_plot=np.zeros(0, dtype=bool))
    return trees.with_columns(in_plot=plot.contains(trees["x_m"], trees["y_m"]))


def _with_dbh(trees: Table) -> np.ndarray:
    """Mask of the trees that have a DBH (a finite ``dbh_m``, ``dbh_status`` not ``failed``)."""
    dbh = np.asarray(trees["dbh_m"], dtype=np.float64)
    status = np.asarray(trees["dbh_status"]).astype(str) if "dbh_status" in trees else None
    ok = np.isfinite(dbh) & (dbh > 0)
    return ok if status is None else ok & (status != "failed")


def _in_plot(trees: Table) -> Table:
    """The trees marked ``in_plot`` (all of them when the table has no such column)."""
    if "in_plot" not in trees or not len(trees):
        return trees
    return trees.select(np.asarray(trees["in_plot"]).astype(bool))


def stand_diameters(
    trees: Table,
    *,
    sections: Table | None = None,
    height_curve: Mapping[str, Any] | None = None,
    breast_height_m: float = 1.3,
) -> tuple[FloatArray, np.ndarray]:
    """Every tree's diameter for the stand: its DBH, else an imputed one.

    A tree without a DBH (:func:`stand_table`) is not left out of the basal area: it gets, in
    the order of :data:`IMPUTATION_METHODS`,

    * ``"stem profile"``: the median diameter of its good sections (``macif.stem.GOOD_STATUSES``)
      from :data:`PROFILE_BELOW_M` below to :data:`PROFILE_ABOVE_M` above breast height, when
      it has at least :data:`PROFILE_MIN_SECTIONS` of them;
    * ``"height curve"``: the Näslund curve inverted at its height,
      ``d = a s / (1 - b s)``, ``s = sqrt(h - 1.3)``, when the height is above 1.3 m and
      below the curve's asymptote, and the diameter within the measured DBHs of ``trees`` (the
      curve is known only there: on the TreeLS pine plot a tree 0.5 m taller than the tallest
      measured one inverted to 99 cm among DBHs of 12-29 cm);
    * ``"plot qmd"``: the quadratic mean diameter of the trees with a DBH in ``trees``.

    Parameters
    ----------
    trees : Table
        The tree table (``tree_id``, ``dbh_m``, ``dbh_status``, ``height_m``).
    sections : Table, optional
        The section table (``tree_id``, ``z_m`` above ground, ``diameter_m``, ``status``).
    height_curve : mapping, optional
        The Näslund curve of :func:`model_heights` (its ``a`` and ``b``).
    breast_height_m : float, default=1.3
        Breast height, metres.

    Returns
    -------
    (ndarray, ndarray)
        Diameters, metres (NaN where none could be imputed), and their source per tree:
        ``"measured"``, one of :data:`IMPUTATION_METHODS`, or ``"none"``.
    """
    n = len(trees)
    has = _with_dbh(trees) if n else np.zeros(0, dtype=bool)
    d = np.where(has, np.asarray(trees["dbh_m"], dtype=np.float64), np.nan) if n else np.zeros(0)
    source = np.where(has, "measured", "none").astype(object)
    missing = np.flatnonzero(~has)
    if not len(missing):
        return d, source
    filled = _profile_diameters(trees, missing, sections, breast_height_m)
    source[missing[np.isfinite(filled)]] = "stem profile"
    curve = height_curve or {}
    if curve.get("a") is not None and curve.get("b") is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.sqrt(np.asarray(trees["height_m"], dtype=np.float64)[missing] - 1.3)
            inverted = curve["a"] * s / (1 - curve["b"] * s)
        use = np.isnan(filled) & (inverted > 0) & np.isfinite(inverted)
        if has.any():  # no extrapolation: near the asymptote a metre of height is decimetres of d
            use &= (inverted >= d[has].min()) & (inverted <= d[has].max())
        filled[use] = inverted[use]
        source[missing[use]] = "height curve"
    if has.any():
        use = np.isnan(filled)
        filled[use] = math.sqrt(float(np.mean(d[has] ** 2)))
        source[missing[use]] = "plot qmd"
    d[missing] = filled
    return d, source


def _profile_diameters(
    trees: Table, rows: np.ndarray, sections: Table | None, breast_height_m: float
) -> FloatArray:
    """The stem profile's diameter of the trees ``rows`` near breast height (NaN: too few good
    sections; :func:`stand_diameters`), metres."""
    out = np.full(len(rows), np.nan)
    if sections is None or not len(sections):
        return out
    z = np.asarray(sections["z_m"], dtype=np.float64)
    diameter = np.asarray(sections["diameter_m"], dtype=np.float64)
    good = np.isin(np.asarray(sections["status"]).astype(str), GOOD_STATUSES) & np.isfinite(diameter)
    good &= (z >= breast_height_m - PROFILE_BELOW_M) & (z <= breast_height_m + PROFILE_ABOVE_M)
    owner = np.asarray(sections["tree_id"])
    ids = np.asarray(trees["tree_id"])
    for k, row in enumerate(rows):
        mine = good & (owner == ids[row])
        if mine.sum() >= PROFILE_MIN_SECTIONS:
            out[k] = float(np.median(diameter[mine]))
    return out


def _volume_method(method: str, n_with_volume: int, n_trees: int) -> str:
    """``method``, and the trees the volume leaves out when some have none (a failed DBH)."""
    if n_with_volume == n_trees:
        return method
    return f"{method}; {n_trees - n_with_volume} of {n_trees} trees without a volume left out"


def stand_table(
    trees: Table,
    area_ha: float,
    *,
    area_source: str,
    input_name: str = "",
    volume_method: str = VOLUME_METHOD,
    height_curve: Mapping[str, Any] | None = None,
    sections: Table | None = None,
    breast_height_m: float = 1.3,
) -> Table:
    """One row of stand figures per hectare over the trees in the plot (``in_plot``).

    Every tree in the plot counts in ``n_trees`` and ``stems_per_ha``, those without a DBH
    (``dbh_status == "failed"`` or no ``dbh_m``) too: their number is ``n_trees_without_dbh``.
    They are not dropped from the basal area either: :func:`stand_diameters` imputes their
    diameter (``n_dbh_imputed`` of them; ``basal_area_method`` says how many by which rule).
    The basal area, the quadratic mean diameter ``qmd_m`` (``sqrt(mean d^2)``) and
    ``mean_dbh_m`` are over the measured and imputed diameters; ``mean_height_m`` and
    ``lorey_height_m`` (``sum(g h) / sum(g)``, ``g = pi d^2 / 4``; Husch et al., *Forest
    Mensuration*) over the trees with a diameter and a height (modelled heights included:
    ``n_heights_modelled`` of them, from the Näslund curve ``naslund_a``, ``naslund_b`` of
    :func:`model_heights`); ``volume_m3_per_ha`` sums the trees' ``volume_m3`` where it is
    known (``volume_method`` says how it was computed, and how many trees lack a volume: the
    stand's volume leaves them out, an underestimate by their share).

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``dbh_status``, ``height_m``, ``volume_m3``, ``in_plot``).
    area_ha : float
        The plot's area, hectares (:func:`plot_area`).
    area_source, input_name, volume_method : str
        Written in the row.
    height_curve : mapping, optional
        The height curve of :func:`model_heights` (its ``a`` and ``b``).
    sections, breast_height_m
        The section table and breast height (metres) the stem profile imputation reads.

    Returns
    -------
    Table
        One row, :data:`STAND_COLUMNS`; per-hectare values are NaN for a zero area.
    """
    sel = _in_plot(trees)
    n = len(sel)
    d, source = stand_diameters(sel, sections=sections, height_curve=height_curve,
                                breast_height_m=breast_height_m)  # fmt: skip
    has = np.isfinite(d)
    h = np.asarray(sel["height_m"], dtype=np.float64)[has] if n else np.zeros(0)
    v = np.asarray(sel["volume_m3"], dtype=np.float64) if n else np.zeros(0)
    d = d[has]
    g = math.pi * d**2 / 4
    tall = np.isfinite(h)
    per_ha = 1.0 / area_ha if area_ha > 0 else math.nan
    row = {
        "input": input_name,
        "area_ha": float(area_ha),
        "area_source": area_source,
        "n_trees": n,
        "n_trees_without_dbh": int(np.sum(source != "measured")),
        "n_dbh_imputed": int(np.sum((source != "measured") & (source != "none"))),
        "basal_area_method": basal_area_method(source),
        "stems_per_ha": n * per_ha,
        "basal_area_m2_per_ha": float(g.sum()) * per_ha,
        "qmd_m": math.sqrt(float(np.mean(d**2))) if len(d) else math.nan,
        "mean_dbh_m": float(np.mean(d)) if len(d) else math.nan,
        "mean_height_m": float(np.mean(h[tall])) if tall.any() else math.nan,
        "lorey_height_m": float(np.sum(g[tall] * h[tall]) / np.sum(g[tall])) if tall.any() else math.nan,
        "volume_m3_per_ha": float(np.nansum(v)) * per_ha,
        "volume_method": _volume_method(volume_method, int(np.isfinite(v).sum()), n),
        "n_heights_modelled": int(np.sum(np.asarray(sel["height_status"]).astype(str) == "modelled"))
        if n and "height_status" in sel else 0,
        "naslund_a": (height_curve or {}).get("a"),
        "naslund_b": (height_curve or {}).get("b"),
    }
    return Table.from_rows([row], columns=STAND_COLUMNS)


def basal_area_method(source: npt.ArrayLike) -> str:
    """How the basal area was made, from :func:`stand_diameters`' sources.

    Examples
    --------
    >>> basal_area_method(["measured", "measured", "stem profile", "none"])
    'measured DBH of 2 trees; imputed for 1: stem profile 1; no diameter for 1'
    """
    src = np.asarray(source).astype(str)
    text = f"measured DBH of {int(np.sum(src == 'measured'))} trees"
    imputed = [f"{m} {int(np.sum(src == m))}" for m in IMPUTATION_METHODS if np.any(src == m)]
    if imputed:
        text += f"; imputed for {int(np.isin(src, IMPUTATION_METHODS).sum())}: " + ", ".join(imputed)
    if np.any(src == "none"):
        text += f"; no diameter for {int(np.sum(src == 'none'))}"
    return text


def dbh_classes(
    trees: Table,
    area_ha: float,
    *,
    class_width_m: float = 0.05,
    sections: Table | None = None,
    height_curve: Mapping[str, Any] | None = None,
    breast_height_m: float = 1.3,
) -> Table:
    """Stems and basal area per hectare by DBH class, over the trees in the plot.

    Classes are half-open ``[k w, (k + 1) w)`` from 0 to the class of the largest DBH, empty
    classes included. A tree without a DBH is in the class of its imputed diameter
    (:func:`stand_diameters`, as :func:`stand_table`; ``n_dbh_imputed`` per class), so the
    classes add up to the stand table; one without any diameter is in no class.

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``dbh_status``, ``in_plot``).
    area_ha : float
        The plot's area, hectares.
    class_width_m : float, default=0.05
        Class width, metres.
    sections, height_curve, breast_height_m
        What the imputation reads (:func:`stand_diameters`).

    Returns
    -------
    Table
        :data:`DBH_CLASS_COLUMNS`, one row per class (none when no tree has a diameter).
    """
    sel = _in_plot(trees)
    d, source = stand_diameters(sel, sections=sections, height_curve=height_curve,
                                breast_height_m=breast_height_m)  # fmt: skip
    keep = np.isfinite(d)
    d, imputed = d[keep], (source[keep] != "measured")
    k = np.floor(d / class_width_m + _CLASS_SLACK_M).astype(np.int64)
    n_classes = int(k.max()) + 1 if len(k) else 0
    counts = np.bincount(k, minlength=n_classes)
    basal = np.bincount(k, weights=math.pi * d**2 / 4, minlength=n_classes)
    per_ha = 1.0 / area_ha if area_ha > 0 else math.nan
    low = np.arange(n_classes) * class_width_m
    return Table(
        {
            "class_low_m": low,
            "class_high_m": low + class_width_m,
            "n_trees": counts.astype(np.int64),
            "n_dbh_imputed": np.bincount(k[imputed], minlength=n_classes).astype(np.int64),
            "stems_per_ha": counts * per_ha,
            "basal_area_m2_per_ha": basal * per_ha,
        }
    )
