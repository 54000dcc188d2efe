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

Coordinates are the input file's frame, metres; areas are hectares. The stand figures follow
the definitions of Husch, Beers & Kershaw, *Forest Mensuration* (4th ed., Wiley, 2003): basal
area ``g = pi d^2 / 4`` per tree, quadratic mean diameter ``sqrt(mean d^2)``, Lorey's height the
basal-area-weighted mean height ``sum(g h) / sum(g)``.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray
from .errors import InvalidInputError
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
    "stems_per_ha",
    "basal_area_m2_per_ha",
    "qmd_m",
    "mean_dbh_m",
    "mean_height_m",
    "lorey_height_m",
    "volume_m3_per_ha",
    "volume_method",
)
#: Columns of ``dbh_classes.csv`` (:func:`dbh_classes`).
DBH_CLASS_COLUMNS: tuple[str, ...] = (
    "class_low_m",
    "class_high_m",
    "n_trees",
    "stems_per_ha",
    "basal_area_m2_per_ha",
)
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
    cell_m: float = FOOTPRINT_CELL_M,
    band_m: float = GROUND_BAND_M,
) -> np.ndarray:
    """The cells of side ``cell_m`` holding a ground point (within ``band_m`` of the ground).

    Cells are indexed ``floor(x / cell_m), floor(y / cell_m)`` in the file frame, so the cells
    of the parts of a cloud (tiles) are those of the whole: their union
    (:func:`merge_cells`) is the whole cloud's.

    Returns
    -------
    ndarray of shape (n_cells, 2), int64
        Unique cell indices, sorted.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    hag = np.asarray(height_above_ground_m, dtype=np.float64).reshape(-1)
    ground = np.abs(hag) <= band_m
    cells = np.floor(xy[ground] / cell_m).astype(np.int64)
    return np.unique(cells, axis=0) if len(cells) else np.zeros((0, 2), np.int64)


def merge_cells(parts: Sequence[np.ndarray]) -> np.ndarray:
    """The union of several :func:`ground_cells` results."""
    parts = [p for p in parts if len(p)]
    return np.unique(np.concatenate(parts), axis=0) if parts else np.zeros((0, 2), np.int64)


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
    return _wkb_polygon_rings(bytes(geometries[0]), path)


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


def stand_table(
    trees: Table,
    area_ha: float,
    *,
    area_source: str,
    input_name: str = "",
    volume_method: str = VOLUME_METHOD,
) -> Table:
    """One row of stand figures per hectare over the trees in the plot (``in_plot``).

    Every tree in the plot counts in ``n_trees`` and ``stems_per_ha``, those without a DBH
    (``dbh_status == "failed"`` or no ``dbh_m``) too: they are counted, not dropped, and their
    number is ``n_trees_without_dbh``. The basal area, the quadratic mean diameter ``qmd_m``
    (``sqrt(mean d^2)``) and ``mean_dbh_m`` are over the trees with a DBH; ``mean_height_m``
    and ``lorey_height_m`` (``sum(g h) / sum(g)``, ``g = pi d^2 / 4``; Husch et al., *Forest
    Mensuration*) over those with a DBH and a height; ``volume_m3_per_ha`` sums the trees'
    ``volume_m3`` where it is known (``volume_method`` says how it was computed).

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``dbh_status``, ``height_m``, ``volume_m3``, ``in_plot``).
    area_ha : float
        The plot's area, hectares (:func:`plot_area`).
    area_source, input_name, volume_method : str
        Written in the row.

    Returns
    -------
    Table
        One row, :data:`STAND_COLUMNS`; per-hectare values are NaN for a zero area.
    """
    sel = _in_plot(trees)
    n = len(sel)
    has = _with_dbh(sel) if n else np.zeros(0, dtype=bool)
    d = np.asarray(sel["dbh_m"], dtype=np.float64)[has] if n else np.zeros(0)
    h = np.asarray(sel["height_m"], dtype=np.float64)[has] if n else np.zeros(0)
    v = np.asarray(sel["volume_m3"], dtype=np.float64) if n else np.zeros(0)
    g = math.pi * d**2 / 4
    tall = np.isfinite(h)
    per_ha = 1.0 / area_ha if area_ha > 0 else math.nan
    row = {
        "input": input_name,
        "area_ha": float(area_ha),
        "area_source": area_source,
        "n_trees": n,
        "n_trees_without_dbh": int(n - has.sum()),
        "stems_per_ha": n * per_ha,
        "basal_area_m2_per_ha": float(g.sum()) * per_ha,
        "qmd_m": math.sqrt(float(np.mean(d**2))) if len(d) else math.nan,
        "mean_dbh_m": float(np.mean(d)) if len(d) else math.nan,
        "mean_height_m": float(np.mean(h[tall])) if tall.any() else math.nan,
        "lorey_height_m": float(np.sum(g[tall] * h[tall]) / np.sum(g[tall])) if tall.any() else math.nan,
        "volume_m3_per_ha": float(np.nansum(v)) * per_ha,
        "volume_method": volume_method,
    }
    return Table.from_rows([row], columns=STAND_COLUMNS)


def dbh_classes(trees: Table, area_ha: float, *, class_width_m: float = 0.05) -> Table:
    """Stems and basal area per hectare by DBH class, over the trees in the plot with a DBH.

    Classes are half-open ``[k w, (k + 1) w)`` from 0 to the class of the largest DBH, empty
    classes included; a tree without a DBH is in no class (:func:`stand_table` counts it).

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``dbh_status``, ``in_plot``).
    area_ha : float
        The plot's area, hectares.
    class_width_m : float, default=0.05
        Class width, metres.

    Returns
    -------
    Table
        :data:`DBH_CLASS_COLUMNS`, one row per class (none when no tree has a DBH).
    """
    sel = _in_plot(trees)
    d = np.asarray(sel["dbh_m"], dtype=np.float64)[_with_dbh(sel)] if len(sel) else np.zeros(0)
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
            "stems_per_ha": counts * per_ha,
            "basal_area_m2_per_ha": basal * per_ha,
        }
    )
