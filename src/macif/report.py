"""The HTML report a forester opens after a run: one self-contained page.

Its figures (drawn once by :func:`macif.figures.write_figures` into ``figures/``) are embedded as
PNG data URIs, so ``report.html`` reads the same when copied alone; the other outputs are
linked by relative paths.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_text

# import_matplotlib re-exported: it was public here before the one matplotlib set-up (_plotting)
from ._plotting import import_matplotlib as import_matplotlib
from .inventory import stand_diameters
from .table import Table

#: A DBH's 95 % interval wider than this makes the tree doubtful, metres.
DOUBTFUL_CI_WIDTH_M = 0.03

#: What a ``dbh_quality`` other than "good" means, in the doubtful list.
_QUALITY_NOTES = {
    "one_sided": "less than 60 % of the stem's round seen at breast height",
    "few_sections": "few consistent sections around breast height",
    "low_support": "less than a quarter of the stem's round seen at breast height",
}

#: What each linked output holds, by its key in ``write_outputs``' files.
_FILE_NOTES = {
    "trees_csv": "one row per tree (metres, full precision)",
    "sections_csv": "every section's circle",
    "stand_csv": "the stand per hectare",
    "dbh_classes_csv": "stems and basal area per hectare by DBH class",
    "geojson": "tree positions for GIS",
    "gpkg": "tree positions for GIS (GeoPackage)",
    "trees_laz": "the input points with tree ids and heights above ground",
    "circles_laz": "every fitted circle as points, for CloudCompare",
    "run_json": "settings, seed, version, timings, failures, height curve",
}

_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1150px;color:#222}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#eef}td.s{text-align:left}.fail{color:#a00}img{max-width:100%;border:1px solid #ddd}
.kv td,.kv th{text-align:left}tr.out td{color:#888}
"""


def _num(value: Any, spec: str, scale: float = 1.0, unit: str = "") -> str:
    """A number (``None`` or NaN: undefined, a dash) as text."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{scale * value:{spec}}{unit}"


def doubtful_trees(
    trees: Table, imputed: Mapping[int, tuple[float, str]] | None = None
) -> list[tuple[int, list[str]]]:
    """The trees a forester should look at, with the reasons.

    A tree is doubtful when its DBH failed (with the fit's message, and the diameter the stand
    counts it with when ``imputed`` has it), its ``dbh_quality`` is not ``"good"`` (a
    ``"wide_interval"`` one is given with its interval), its DBH's 95 % interval is wider than
    :data:`DOUBTFUL_CI_WIDTH_M`, its DBH was interpolated from the
    sections around breast height, or its height is ``"short"`` (a lower bound) or
    ``"modelled"`` (from the Näslund curve).

    Parameters
    ----------
    trees : Table
        The tree table.
    imputed : mapping of tree id to (diameter_m, method), optional
        The stand's imputed diameters (:func:`macif.inventory.stand_diameters`).

    Returns
    -------
    list of (tree_id, reasons)
        In the table's order; trees without a reason are left out.
    """
    out = []
    for row in trees.rows():
        reasons = []
        if row.get("dbh_status") == "failed":
            reasons.append(f"DBH failed: {row.get('message') or 'no reason recorded'}")
            if int(row["tree_id"]) in (imputed or {}):
                d, method = (imputed or {})[int(row["tree_id"])]
                reasons.append(f"the stand counts it with an imputed diameter of {100 * d:.1f} cm ({method})")
        elif row.get("dbh_status") == "interpolated":
            reasons.append("DBH interpolated from the sections around breast height")
        quality = row.get("dbh_quality")
        low, high = row.get("dbh_ci_low_m"), row.get("dbh_ci_high_m")
        interval = f"{100 * low:.1f}-{100 * high:.1f} cm" if low is not None and high is not None else ""
        if quality == "wide_interval":
            reasons.append(f"DBH quality wide_interval (95 % interval {interval}, more than "
                           "10 % of the DBH on either side)")  # fmt: skip
        elif quality not in ("good", None) and row.get("dbh_status") != "failed":
            note = _QUALITY_NOTES.get(str(quality))
            reasons.append(f"DBH quality {quality}" + (f" ({note})" if note else ""))
        if quality != "wide_interval" and interval and high - low > DOUBTFUL_CI_WIDTH_M:
            reasons.append(f"wide DBH interval: {interval}")
        if row.get("height_status") == "short":
            reasons.append("height probably short (top not seen or at the cloud's edge)")
        elif row.get("height_status") == "modelled":
            reasons.append("height modelled from the Näslund curve")
        if reasons:
            out.append((int(row["tree_id"]), reasons))
    return out


def _imputed(result: Any) -> dict[int, tuple[float, str]]:
    """The diameters the stand imputes to the run's trees in the plot without a DBH."""
    trees = result.trees
    if not len(trees):
        return {}
    inside = np.asarray(trees["in_plot"], dtype=bool) if "in_plot" in trees else np.ones(len(trees), bool)
    sel = trees.select(inside)
    d, source = stand_diameters(sel, sections=result.sections, height_curve=result.height_curve,
                                breast_height_m=result.config.breast_height_m)  # fmt: skip
    return {int(t): (float(v), str(m)) for t, v, m in zip(sel["tree_id"], d, source)
            if m not in ("measured", "none")}  # fmt: skip


def _doubtful_html(result: Any) -> str:
    items = "".join(
        f"<li><b>tree {t}</b>: {html.escape('; '.join(reasons))}</li>"
        for t, reasons in doubtful_trees(result.trees, _imputed(result))
    )
    return (
        '<h2 id="doubtful">Doubtful trees</h2><p>Check these in the cloud or in the field.</p>'
        f'<ul class="doubtful">{items or "<li>none</li>"}</ul>'
    )


#: The tree table's columns: header (with unit), value -> text.
_TREE_COLUMNS: tuple[tuple[str, Any], ...] = (
    ("Tree", lambda r: str(r["tree_id"])),
    ("x (m)", lambda r: _num(r.get("x_m"), ".2f")),
    ("y (m)", lambda r: _num(r.get("y_m"), ".2f")),
    ("DBH (cm)", lambda r: _num(r.get("dbh_m"), ".1f", 100)),
    ("DBH 95 % interval (cm)", lambda r: "–" if r.get("dbh_ci_low_m") is None or r.get("dbh_ci_high_m") is None
     else f"{100 * r['dbh_ci_low_m']:.1f}-{100 * r['dbh_ci_high_m']:.1f}"),
    ("DBH status", lambda r: str(r.get("dbh_status") or "–")),
    ("DBH quality", lambda r: str(r.get("dbh_quality") or "–")),
    ("Height (m)", lambda r: _num(r.get("height_m"), ".1f")),
    ("Height status", lambda r: str(r.get("height_status") or "–")),
    ("Lean (°)", lambda r: _num(r.get("lean_deg"), ".1f")),
    ("Volume (m³)", lambda r: _num(r.get("volume_m3"), ".3f")),
    ("In plot", lambda r: "yes" if r.get("in_plot") else "no"),
    ("Sections ok", lambda r: str(r.get("n_sections_ok", "–"))),
    ("Message", lambda r: str(r.get("message") or "")),
)  # fmt: skip
_TEXT_COLUMNS = {"DBH status", "DBH quality", "Height status", "Message"}


def _trees_html(trees: Table, breast_height_m: float) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h, _ in _TREE_COLUMNS)
    rows = []
    for row in trees.rows():
        cells = "".join(
            f'<td{" class=s" if h in _TEXT_COLUMNS else ""}>{html.escape(cell(row))}</td>'
            for h, cell in _TREE_COLUMNS
        )
        rows.append(f'<tr{" class=out" if row.get("in_plot") is False else ""}>{cells}</tr>')
    return (
        '<h2 id="trees">Trees</h2><p>Positions in the input\'s coordinate frame; DBH at '
        f"{breast_height_m:g} m above ground; trees outside the plot in grey. Full precision "
        f'in trees.csv.</p><table class="trees"><tr>{head}</tr>{"".join(rows)}</table>'
    )


def _stand_html(stand: Mapping[str, Any], classes: Table) -> str:
    """The stand per hectare (``stand.csv``'s row) and the DBH classes (``dbh_classes.csv``)."""
    a, b = stand["naslund_a"], stand["naslund_b"]
    curve = "no height curve: too few measured trees" if a is None else (
        f"Näslund curve h = 1.3 + d² / ({100 * a:.2f} + {b:.3f} d)², d in cm"
    )  # fmt: skip
    area = stand["area_ha"]
    rows = [
        ("Plot area", f"{_num(area, '.3f', unit=' ha')} ({_num(area, '.0f', 1e4, ' m²')}, {stand['area_source']})"),
        ("Trees in the plot", f"{stand['n_trees']} ({stand['n_trees_without_dbh']} without a DBH, "
                              f"{stand['n_dbh_imputed']} of them imputed)"),
        ("Stems", _num(stand["stems_per_ha"], ".0f", unit=" /ha")),
        ("Basal area", f"{_num(stand['basal_area_m2_per_ha'], '.2f', unit=' m²/ha')} ({stand['basal_area_method']})"),
        ("Quadratic mean DBH", _num(stand["qmd_m"], ".1f", 100, " cm")),
        ("Mean DBH", _num(stand["mean_dbh_m"], ".1f", 100, " cm")),
        ("Mean height", _num(stand["mean_height_m"], ".1f", unit=" m")),
        ("Lorey height", _num(stand["lorey_height_m"], ".1f", unit=" m")),
        ("Stem volume", f"{_num(stand['volume_m3_per_ha'], '.1f', unit=' m³/ha')} ({stand['volume_method']})"),
        ("Heights modelled", f"{stand['n_heights_modelled']} ({curve})"),
    ]  # fmt: skip
    kv = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    bars = "".join(
        f"<tr><td>{100 * lo:.0f}-{100 * hi:.0f}</td><td>{n}</td><td>{m}</td><td>{_num(f, '.0f')}</td>"
        f"<td>{_num(g, '.2f')}</td></tr>"
        for lo, hi, n, m, f, g in zip(classes["class_low_m"], classes["class_high_m"], classes["n_trees"],
                                      classes["n_dbh_imputed"], classes["stems_per_ha"],
                                      classes["basal_area_m2_per_ha"])
    )  # fmt: skip
    return (
        f'<h2 id="stand">Stand per hectare</h2><table class="kv stand">{kv}</table>'
        "<h3>DBH classes</h3><p>A tree without a measured DBH is in the class of its imputed "
        "diameter (the basal area's method above).</p><table class=classes><tr><th>DBH (cm)</th>"
        "<th>trees</th><th>of them imputed</th><th>stems/ha</th><th>basal area (m²/ha)</th></tr>"
        f"{bars or '<tr><td colspan=5>no tree with a diameter in the plot</td></tr>'}</table>"
    )


def _image(path: Path, alt: str, folder: Path) -> str:
    """A PNG embedded as a data URI, with a link to its file."""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    href = html.escape(path.relative_to(folder).as_posix())
    return (
        f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(alt)}">'
        f'<figcaption>{html.escape(alt)} (<a href="{href}">{href}</a>)</figcaption></figure>'
    )


#: Figure keys -> (section heading, caption) in the order the page shows them.
_FIGURES = {
    "fig_dbh_histogram": ("DBH histogram", "Stems per hectare by DBH class"),
    "fig_height_curve": ("Heights", "Height over DBH with the Näslund curve"),
    "fig_plot_map": ("Map", "The trees and the plot"),
}


def _figures_html(figures: Mapping[str, Path], folder: Path) -> str:
    """The histogram, the height chart and the map."""
    return "".join(
        f"<h2>{html.escape(title)}</h2>{_image(figures[k], caption, folder)}"
        for k, (title, caption) in _FIGURES.items()
        if k in figures
    )


def _profiles_html(figures: Mapping[str, Path], folder: Path) -> str:
    """The profile sheets."""
    sheets = [k for k in figures if k.startswith("fig_profiles_")]
    images = "".join(
        _image(figures[k], f"Stem profiles, sheet {k.rsplit('_', 1)[1]}", folder) for k in sheets
    )
    return f'<h2 id="profiles">Stem profiles</h2>{images}' if sheets else ""


def _links_html(files: Mapping[str, Path], folder: Path) -> str:
    items = "".join(
        f'<li><a href="{html.escape(p.relative_to(folder).as_posix())}">'
        f"{html.escape(p.relative_to(folder).as_posix())}</a>: {html.escape(_FILE_NOTES.get(k, k))}</li>"
        for k, p in files.items()
    )
    return f'<h2 id="files">Files of this run</h2><ul class="files">{items}</ul>'


def _input_of(result: Any) -> tuple[str, str, int]:
    """The name, source and number of points of a run: a ``PlotResult``'s cloud, or a
    ``TiledResult``'s file and tiles."""
    cloud = getattr(result, "cloud", None)
    if cloud is not None:
        return cloud.name, cloud.source or "in-memory cloud", len(cloud)
    return Path(result.source).stem, str(result.source), int(sum(t.n_points for t in result.tiles))


def _summary_html(result: Any) -> str:
    trees = result.trees
    dbh = np.asarray(trees["dbh_m"], dtype=float) if len(trees) else np.zeros(0)
    _, source, n_points = _input_of(result)
    summary = [
        ("Input", source),
        ("Points", f"{n_points:,}"),
        ("Trees found", f"{len(trees)} ({int(np.isfinite(dbh).sum())} with a DBH)"),
        ("Method", result.config.method),
        ("Seed", str(result.config.seed)),
        ("macif version", result.version),
        ("Time", ", ".join(f"{k} {v:.1f} s" for k, v in result.timings_s.items())),
    ]
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in summary)
    notes = "".join(f"<p class=fail>{html.escape(w)}</p>" for w in result.plot.warnings)
    return f'<table class="kv">{rows}</table>{notes}'


def write_report(
    result: Any,
    path: str | Path,
    *,
    figures: Mapping[str, Path],
    stand: Mapping[str, Any] | None = None,
    classes: Table | None = None,
    files: Mapping[str, Path] | None = None,
) -> None:
    """Write the run's report, one self-contained HTML page.

    Parameters
    ----------
    result : PlotResult or TiledResult
        The run (a tiled run's merged trees).
    path : str or Path
        The page, written atomically.
    figures : mapping of key to Path
        The PNG figures of :func:`macif.figures.write_figures`, embedded as data URIs.
    stand : mapping, optional
        ``stand.csv``'s row: the stand per hectare is shown when given.
    classes : Table, optional
        ``dbh_classes.csv``'s table (with ``stand``).
    files : mapping of key to Path, optional
        The run's other outputs, linked relative to the page's folder.
    """
    path = Path(path)
    folder = path.parent
    name = html.escape(_input_of(result)[0])
    has_stand = stand is not None and classes is not None
    stand_part = _stand_html(stand, classes) if has_stand else ""  # type: ignore[arg-type]
    failures = "".join(
        f"<li class=fail>tree {f.tree_id} ({html.escape(f.stage)}): {html.escape(f.reason)}</li>"
        for f in result.failures
    ) or "<li>none</li>"  # fmt: skip
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>macif report – {name}</title>
<style>{_STYLE}</style></head><body>
<h1>macif report: {name}</h1>
{_summary_html(result)}
{_links_html(files or {}, folder)}
{stand_part}
{_doubtful_html(result)}
{_figures_html(figures, folder)}
{_trees_html(result.trees, result.config.breast_height_m)}
{_profiles_html(figures, folder)}
<h2>Failures by stage</h2><ul>{failures}</ul>
</body></html>
"""
    atomic_write_text(path, page)


def write_run_report(
    result: Any, outdir: str | Path, written: Mapping[str, Path], *, stand: Mapping[str, Any],
    classes: Table,
) -> Path:  # fmt: skip
    """``report.html`` of a run in ``outdir`` (:func:`write_report`), whole or tiled.

    ``written`` are the run's outputs by kind: the figures (keys ``fig_...``) are embedded, the
    other files and ``run.json`` linked. Returns the page's path.
    """
    out = Path(outdir)
    figures = {k: v for k, v in written.items() if k.startswith("fig_")}
    files = {k: v for k, v in written.items() if not k.startswith("fig_")}
    path = out / "report.html"
    write_report(result, path, figures=figures, stand=stand, classes=classes,
                 files={**files, "run_json": out / "run.json"})  # fmt: skip
    return path


__all__ = ["DOUBTFUL_CI_WIDTH_M", "doubtful_trees", "write_report", "write_run_report"]
