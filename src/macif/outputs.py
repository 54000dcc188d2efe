"""Writing a plot run's outputs: tables, GIS layer, point clouds, figures, report, run record.

Every file is written under a temporary name and renamed when complete (:mod:`macif._atomic`),
so an interrupted run never leaves a half-written file under a final name.

Files in ``OUTDIR`` (``<name>`` is the input's file stem):

``trees.csv``, ``sections.csv``
    The tree table and the long section table (UTF-8 CSV, metres).
``stand.csv``, ``dbh_classes.csv``
    The stand per hectare of the trees in the plot and its DBH classes
    (:mod:`macif.inventory`).
``trees.geojson`` (always) and ``trees.gpkg`` (when ``pyogrio`` is installed: ``macif[gis]``)
    Tree positions with DBH; the GeoJSON carries the input's CRS as a ``crs`` member (the
    EPSG code of an ``EPSG:n`` string or of the WKT's identifier) or else its WKT as ``crs_wkt``.
``<name>_trees.laz``
    The input points with ``treeID`` and ``HeightAboveGround`` extra dimensions, in the input's
    CRS, scale and offset.
``<name>_circles.laz``
    Every fitted circle as a ring of points, with its quality values, for CloudCompare.
``figures/plot_map.png``, ``dbh_histogram.png``, ``height_curve.png``, ``profiles_<n>.png``
    The map with the plot, the DBH histogram per hectare, heights over DBH with the Näslund
    curve, sheets of stem profiles (:func:`macif.figures.write_figures`).
``report.html``
    One self-contained page a forester can keep (:mod:`macif.report`): the stand per hectare,
    the figures (embedded), the doubtful trees and why, the tree table, links to the files.
``run.json``
    Configuration, seed, version, time per stage, failures with reasons.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import struct
import threading
import warnings
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_path, atomic_write_text
from ._plotting import import_matplotlib
from .cloud import PointCloud
from .figures import write_figures
from .inventory import PlotArea, dbh_classes, stand_table
from .io import epsg_code, write_cloud
from .parallel import nice_this_thread, release_free_memory
from .report import write_run_report
from .table import Table

logger = logging.getLogger(__name__)

#: Section status -> integer code in ``<name>_circles.laz`` (documented in its VLR description).
STATUS_CODES: dict[str, int] = {
    "reference": 1,
    "accepted": 2,
    "corrected": 3,
    "carried": 4,
    "fitted": 5,
    "failed": 8,
    "empty": 9,
}
#: Points per circle ring in ``<name>_circles.laz``.
RING_POINTS = 64


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")


def dumps_json(obj: Any) -> str:
    """JSON text with numpy values converted and NaN/inf written as null."""

    def clean(v: Any) -> Any:
        if isinstance(v, float | np.floating):
            return float(v) if np.isfinite(v) else None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(obj), indent=2, default=_json_default, allow_nan=False)


def write_inventory(
    trees: Table,
    plot: PlotArea,
    outdir: str | Path,
    *,
    input_name: str,
    class_width_m: float,
    height_curve: Mapping[str, Any],
    sections: Table | None = None,
    breast_height_m: float = 1.3,
) -> tuple[dict[str, Path], dict[str, Any], Table]:
    """``stand.csv`` and ``dbh_classes.csv`` of the trees in ``plot`` (:mod:`macif.inventory`),
    with the Näslund ``height_curve`` of the run; the diameters of trees without a DBH are
    imputed from their ``sections`` (:func:`macif.inventory.stand_diameters`).

    Returns the written files by kind, the stand row (for ``run.json``) and the DBH classes
    (for the report).
    """
    out = Path(outdir)
    imputation = {"sections": sections, "height_curve": height_curve, "breast_height_m": breast_height_m}
    stand = stand_table(trees, plot.area_ha, area_source=plot.area_source, input_name=input_name,
                        **imputation)  # fmt: skip
    written = {"stand_csv": out / "stand.csv", "dbh_classes_csv": out / "dbh_classes.csv"}
    stand.to_csv(written["stand_csv"])
    classes = dbh_classes(trees, plot.area_ha, class_width_m=class_width_m, **imputation)
    classes.to_csv(written["dbh_classes_csv"])
    return written, stand.rows()[0], classes


def write_geojson(trees: Table, path: str | Path, *, crs_wkt: str | None) -> None:
    """Tree positions as a GeoJSON FeatureCollection (file-frame x/y; ``crs`` member if known)."""
    features = []
    for row in trees.rows():
        x, y = row.get("x_m"), row.get("y_m")
        if x is None or y is None:
            continue
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [x, y]},
                "properties": {k: v for k, v in row.items() if k not in ("x_m", "y_m")},
            }
        )
    doc: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    epsg = _crs_epsg(crs_wkt)
    if epsg is not None:
        doc["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{epsg}"}}
    elif crs_wkt:
        doc["crs_wkt"] = crs_wkt
    atomic_write_text(path, dumps_json(doc))


def _crs_epsg(crs_wkt: str | None) -> int | None:
    """The EPSG code of a CRS: an ``EPSG:n`` string (:func:`macif.io.epsg_code`, the one parser
    of such strings), else the code of the last ``ID``/``AUTHORITY["EPSG", n]`` of a WKT (in
    WKT1 and WKT2 the top-level CRS's own identifier comes last)."""
    code = epsg_code(crs_wkt)
    if code is not None or not crs_wkt:
        return code
    ids = re.findall(r'(?:AUTHORITY|ID)\["EPSG",\s*"?(\d+)"?\]', crs_wkt)
    return int(ids[-1]) if ids else None


def import_output_libraries(figures: bool = True) -> None:
    """Import what a worker's share of :func:`write_outputs` needs, ahead of it: pyogrio for
    ``trees.gpkg`` (when installed) and, with ``figures``, matplotlib. A pool worker does it
    while it waits for its first task, off the run's last stage (pyogrio: 0.03-0.04 s)."""
    with contextlib.suppress(ImportError):  # write_geopackage says so
        import pyogrio.raw  # noqa: F401
    if figures:
        import_matplotlib()


def write_geopackage(trees: Table, path: str | Path, *, crs_wkt: str | None) -> bool:
    """Tree positions as a GeoPackage point layer through pyogrio (GDAL); False if unavailable."""
    try:
        from pyogrio.raw import write as ogr_write
    except ImportError:
        logger.info("pyogrio not installed: skipping trees.gpkg (pip install 'macif[gis]')")
        return False
    ok = np.isfinite(np.asarray(trees["x_m"], dtype=float)) if len(trees) else np.zeros(0, bool)
    sel = trees.select(ok)
    geometry = np.array(
        [struct.pack("<BIdd", 1, 1, float(x), float(y)) for x, y in zip(sel["x_m"], sel["y_m"])],
        dtype=object,
    )
    names = [c for c in sel.columns if c not in ("x_m", "y_m")]
    field_data = [
        np.asarray(sel[c], dtype=object).astype(str)
        if sel[c].dtype == object
        else np.asarray(sel[c])
        for c in names
    ]
    epsg = _crs_epsg(crs_wkt)
    crs = f"EPSG:{epsg}" if epsg else crs_wkt
    with atomic_path(path) as tmp, warnings.catch_warnings():
        # a cloud without a CRS gives a layer without one: say nothing, as for the other outputs
        warnings.filterwarnings("ignore", message=".*'crs' was not provided", category=UserWarning)
        tmp.unlink()
        ogr_write(
            str(tmp),
            geometry,
            field_data,
            names,
            driver="GPKG",
            geometry_type="Point",
            crs=crs,
            layer="trees",
        )
    return True


def write_tree_cloud(result: Any, path: str | Path) -> None:
    """The input points with ``treeID`` and ``HeightAboveGround`` extra dimensions."""
    _write_tree_cloud(result.cloud, result.tree_id, result.height_above_ground_m, path)


def _write_tree_cloud(cloud: PointCloud, tree_id: Any, hag: Any, path: str | Path) -> None:
    extra = {
        "treeID": np.asarray(tree_id, dtype=np.int32),
        "HeightAboveGround": np.asarray(hag, dtype=np.float32),
    }
    write_cloud(cloud, path, attributes=extra, parallel=False)  # written beside the fits


class TreeCloudWriter:
    """``<name>_trees.laz`` written in a thread while the stems are fitted (a niced one:
    :func:`macif.parallel.nice_this_thread`, the fits come first).

    Give it as ``segmented`` to :func:`macif.process_plot`: it then writes the tree cloud under a
    hidden temporary name in ``outdir`` as soon as the trees are found, and
    :func:`write_outputs` (``tree_cloud=``) waits for it and renames it into place. Used as a
    context manager it deletes the temporary file of a run that did not get that far.
    """

    def __init__(self, outdir: str | Path) -> None:
        self.outdir = Path(outdir)
        self._thread: threading.Thread | None = None
        self._staged: Path | None = None
        self._error: BaseException | None = None

    def __call__(self, cloud: PointCloud, tree_id: Any, hag: Any) -> None:
        self.outdir.mkdir(parents=True, exist_ok=True)
        self._staged = self.outdir / f".{cloud.name}_trees.staged.laz"

        def write() -> None:
            nice_this_thread()  # the fits are what the run waits for
            try:
                _write_tree_cloud(cloud, tree_id, hag, self._staged)  # type: ignore[arg-type]
            except BaseException as exc:  # re-raised by finish
                self._error = exc

        self._thread = threading.Thread(target=write, name="macif-tree-cloud", daemon=True)
        self._thread.start()

    def finish(self, path: Path) -> bool:
        """Wait for the tree cloud and move it to ``path``; False when it was never started."""
        if self._thread is None or self._staged is None:
            return False
        self._thread.join()
        self._thread = None
        if self._error is not None:
            raise self._error
        os.replace(self._staged, path)
        self._staged = None
        return True

    def __enter__(self) -> TreeCloudWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._thread is not None:
            self._thread.join()
        if self._staged is not None:
            self._staged.unlink(missing_ok=True)


def circle_cloud(result: Any) -> PointCloud | None:
    """Every fitted section circle as a ring of points (file-frame z), with quality attributes."""
    sec = result.sections
    if not len(sec):
        return None
    r = np.asarray(sec["radius_m"], dtype=float)
    ok = np.isfinite(r) & (r > 0)
    if not ok.any():
        return None
    sec = sec.select(ok)
    r = r[ok]
    offset = result.cloud.offset
    xc = np.asarray(sec["x_m"], dtype=float) - offset[0]
    yc = np.asarray(sec["y_m"], dtype=float) - offset[1]
    zc = np.asarray(sec["z_m"], dtype=float)
    trees = result.trees
    z_ground = dict(
        zip(np.asarray(trees["tree_id"]).tolist(), np.asarray(trees["z_ground_m"], dtype=float))
    )
    ground = np.array([z_ground.get(int(t), 0.0) for t in sec["tree_id"]])
    ground = np.where(np.isfinite(ground), ground, 0.0)
    t = np.linspace(0, 2 * np.pi, RING_POINTS, endpoint=False)
    xyz = np.stack(
        [
            (xc[:, None] + r[:, None] * np.cos(t)).ravel(),
            (yc[:, None] + r[:, None] * np.sin(t)).ravel(),
            np.repeat(zc + ground, RING_POINTS),
        ],
        axis=1,
    )

    def per_point(values: Any, dtype: Any) -> np.ndarray:
        return np.repeat(np.asarray(values, dtype=float), RING_POINTS).astype(dtype)

    status = np.array([STATUS_CODES.get(str(s), 0) for s in sec["status"]])
    attributes = {
        "treeID": per_point(sec["tree_id"], np.int32),
        "Z0": per_point(zc, np.float32),
        "diameter_m": per_point(2 * r, np.float32),
        "status_code": per_point(status, np.uint8),
    }
    for name in ("rmse_m", "iou_ref", "sector_occupancy_pct", "arc_coverage", "inner_points"):
        if name in sec.columns:
            attributes[name] = per_point(
                np.nan_to_num(np.asarray(sec[name], dtype=float), nan=-1), np.float32
            )
    return PointCloud(
        xyz,
        offset=offset,
        attributes=attributes,
        scale=result.cloud.scale,
        crs_wkt=result.cloud.crs_wkt,
        source=None,
    )


def write_outputs(
    result: Any,
    outdir: str | Path,
    *,
    figures: bool = True,
    executor: Any = None,
    tree_cloud: TreeCloudWriter | None = None,
) -> dict[str, Path]:
    """Write every output of a :class:`macif.pipeline.PlotResult` into ``outdir``.

    With an ``executor`` (``submit(function, *args)`` returning a Future, e.g. a started
    :class:`macif.parallel.ProcessMap`), the figures are drawn there while this process writes
    the tables and point clouds. A ``tree_cloud`` writer that the run fed (the ``segmented``
    hook of :func:`macif.process_plot`) supplies ``<name>_trees.laz``. ``run.json`` comes last.
    Returns the written files by kind.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    name = result.cloud.name
    written: dict[str, Path] = {}
    figure_args = (
        result.trees,
        result.sections,
        out / "figures",
        (float(result.cloud.offset[0]), float(result.cloud.offset[1])),
        result.plot,
        result.height_curve,
        result.config.dbh_class_width_m,
        result.config.breast_height_m,
    )
    drawing = layer = None
    if executor is not None:  # GDAL (pyogrio) then loads in a worker, not in this process
        layer = executor.submit(
            partial(write_geopackage, crs_wkt=result.cloud.crs_wkt), result.trees, out / "trees.gpkg"
        )
        if figures:
            drawing = executor.submit(write_figures, *figure_args)

    written["trees_csv"] = out / "trees.csv"
    result.trees.to_csv(written["trees_csv"])
    written["sections_csv"] = out / "sections.csv"
    result.sections.to_csv(written["sections_csv"])
    files, stand, classes = write_inventory(
        result.trees, result.plot, out, input_name=Path(result.cloud.source or name).name,
        class_width_m=result.config.dbh_class_width_m, height_curve=result.height_curve,
        sections=result.sections, breast_height_m=result.config.breast_height_m,
    )  # fmt: skip
    written.update(files)
    written["geojson"] = out / "trees.geojson"
    write_geojson(result.trees, written["geojson"], crs_wkt=result.cloud.crs_wkt)
    written["trees_laz"] = out / f"{name}_trees.laz"
    if tree_cloud is None or not tree_cloud.finish(written["trees_laz"]):
        write_tree_cloud(result, written["trees_laz"])
    release_free_memory()
    circles = circle_cloud(result)
    if circles is not None:
        written["circles_laz"] = out / f"{name}_circles.laz"
        write_cloud(circles, written["circles_laz"], parallel=False)  # beside the figures
    if layer.result() if layer is not None else write_geopackage(
        result.trees, out / "trees.gpkg", crs_wkt=result.cloud.crs_wkt
    ):
        written["gpkg"] = out / "trees.gpkg"
    if figures:
        written.update(drawing.result() if drawing is not None else write_figures(*figure_args))
        written["report"] = write_run_report(result, out, written, stand=stand, classes=classes)
    written["run_json"] = out / "run.json"
    record = result.run_record()
    record["stand"] = stand
    record["outputs"] = {k: str(v.relative_to(out)) for k, v in written.items()}
    atomic_write_text(written["run_json"], dumps_json(record))
    return written
