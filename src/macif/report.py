"""Plot-level figures and the HTML report a forester opens after a run."""

from __future__ import annotations

import html
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_path, atomic_write_text

# import_matplotlib re-exported: it was public here before the one matplotlib set-up (_plotting)
from ._plotting import import_matplotlib as import_matplotlib
from ._plotting import new_figure

#: Trees per profile sheet (a grid of small diameter-over-height panels).
PROFILES_PER_SHEET = 30


def plot_map(trees: Any, *, ax: Any = None, offset_m: tuple[float, float] = (0.0, 0.0)) -> Any:
    """Tree positions as circles scaled by DBH (x10 for visibility), labelled with id and DBH.

    Returns the matplotlib Axes.
    """
    from matplotlib.patches import Circle

    if ax is None:
        ax = new_figure(7, 7).add_subplot()
    x = np.asarray(trees["x_m"], dtype=float) - offset_m[0]
    y = np.asarray(trees["y_m"], dtype=float) - offset_m[1]
    dbh = np.asarray(trees["dbh_m"], dtype=float)
    status = np.asarray(trees["dbh_status"]).astype(str)
    colours = {"measured": "tab:green", "corrected": "tab:blue", "interpolated": "tab:orange"}
    for xi, yi, d, s, t in zip(x, y, dbh, status, trees["tree_id"]):
        if not (np.isfinite(xi) and np.isfinite(yi)):
            continue
        radius = 5 * d if np.isfinite(d) else 0.1
        ax.add_patch(
            Circle((xi, yi), radius, fill=False, lw=1.5, color=colours.get(s, "tab:red"))
        )
        label = f"{int(t)}\n{100 * d:.1f} cm" if np.isfinite(d) else f"{int(t)}\n–"
        ax.annotate(label, (xi, yi), ha="center", va="center", fontsize=6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    if np.isfinite(x).any():
        pad = 0.5 + 5 * float(np.nanmax(dbh)) if np.isfinite(dbh).any() else 1.0
        ax.set_xlim(np.nanmin(x) - pad, np.nanmax(x) + pad)
        ax.set_ylim(np.nanmin(y) - pad, np.nanmax(y) + pad)
    ax.set_xlabel(f"x - {offset_m[0]:.0f} (m)")
    ax.set_ylabel(f"y - {offset_m[1]:.0f} (m)")
    ax.set_title(
        "Trees (circle = 10 x DBH; green measured, blue corrected, orange interpolated)", fontsize=8
    )
    return ax


def plot_profiles(sections: Any, tree_ids: Any, *, fig: Any = None) -> Any:
    """A grid of stem profiles (diameter against height above ground), initial and final."""
    tree_ids = list(tree_ids)
    n = max(len(tree_ids), 1)
    cols = min(6, n)
    rows = math.ceil(n / cols)
    if fig is None:
        fig = new_figure(2.2 * cols, 2.4 * rows)
    sec_tree = np.asarray(sections["tree_id"]) if len(sections) else np.array([])
    for k, t in enumerate(tree_ids):
        ax = fig.add_subplot(rows, cols, k + 1)
        m = sec_tree == t
        z = np.asarray(sections["z_m"], dtype=float)[m]
        d = np.asarray(sections["diameter_m"], dtype=float)[m]
        d0 = 2 * np.asarray(sections["initial_radius_m"], dtype=float)[m]
        ax.plot(100 * np.clip(d0, 0, 2), z, ".", ms=1.5, color="0.7", label="initial")
        ax.plot(100 * d, z, "-", lw=1.0, color="tab:blue", label="final")
        if np.isfinite(d).any():  # initial fits far off (branches) would squash the profile
            ax.set_xlim(0, 150 * np.nanpercentile(d, 90))
        # a fixed y: placing the title automatically measures every tick label of the panel
        ax.set_title(f"tree {int(t)}", fontsize=7, y=1.0)
        ax.locator_params(nbins=3)  # few ticks: tick layout is most of a sheet's drawing time
        ax.tick_params(labelsize=6)
        if k % cols == 0:
            ax.set_ylabel("height (m)", fontsize=6)
        ax.set_xlabel("diameter (cm)", fontsize=6)
    # fixed margins: tight_layout measures every tick label and costs seconds on a full sheet
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.07, top=0.95, wspace=0.35, hspace=0.6)
    return fig


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        # fastest zlib level: a third less encoding time than the default for ~20% more bytes
        fig.savefig(tmp, dpi=110, pil_kwargs={"compress_level": 1})
    return path


def write_figures(
    trees: Any, sections: Any, folder: str | Path, offset_m: tuple[float, float] = (0.0, 0.0)
) -> dict[str, Path]:
    """The plot map and the profile sheets of a run's tables; returns ``{"fig_...": path}``.

    ``offset_m`` is subtracted from the map's x and y (the cloud's local origin).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    fig = new_figure(7, 7)
    ax = fig.add_subplot()
    plot_map(trees, ax=ax, offset_m=offset_m)
    out["fig_plot_map"] = _save(fig, folder / "plot_map.png")
    ids = [int(t) for t in trees["tree_id"]] if len(trees) else []
    for sheet, start in enumerate(range(0, len(ids), PROFILES_PER_SHEET), 1):
        fig = plot_profiles(sections, ids[start : start + PROFILES_PER_SHEET])
        out[f"fig_profiles_{sheet}"] = _save(fig, folder / f"profiles_{sheet}.png")
    return out


def _cell(value: Any, column: str) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if column == "dbh_m":
            return f"{100 * value:.1f} cm"
        return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.2f}"
    return html.escape(str(value))


_REPORT_COLUMNS = (
    "tree_id",
    "x_m",
    "y_m",
    "dbh_m",
    "dbh_status",
    "dbh_quality",
    "height_m",
    "height_status",
    "lean_deg",
    "volume_m3",
    "in_plot",
    "n_sections_ok",
    "message",
)

_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#eef}td.s{text-align:left}.fail{color:#a00}img{max-width:100%;border:1px solid #ddd}
.kv td{text-align:left}
.bar{background:#6a9;height:11px}td.h{text-align:left;width:320px}
"""


def _fmt(value: Any, spec: str, scale: float = 1.0, unit: str = "") -> str:
    """A stand value (None when undefined) as text."""
    return "–" if value is None else f"{scale * value:{spec}}{unit}"


def _stand_html(stand: Mapping[str, Any], classes: Any) -> str:
    """The stand per hectare (``stand.csv``'s row) and a DBH histogram of ``dbh_classes.csv``
    as bars (stems per hectare by class)."""
    a, b = stand["naslund_a"], stand["naslund_b"]
    curve = "no height curve: too few measured trees" if a is None else (
        f"Näslund curve h = 1.3 + d² / ({a:.4f} + {b:.4f} d)², d in m"
    )
    rows = [
        ("Plot area", f"{_fmt(stand['area_ha'], '.4f', unit=' ha')} ({stand['area_source']})"),
        ("Trees in the plot", f"{stand['n_trees']} ({stand['n_trees_without_dbh']} without a DBH)"),
        ("Stems", _fmt(stand["stems_per_ha"], ".0f", unit=" /ha")),
        ("Basal area", _fmt(stand["basal_area_m2_per_ha"], ".2f", unit=" m²/ha")),
        ("Quadratic mean DBH", _fmt(stand["qmd_m"], ".1f", 100, " cm")),
        ("Mean DBH", _fmt(stand["mean_dbh_m"], ".1f", 100, " cm")),
        ("Mean height", _fmt(stand["mean_height_m"], ".1f", unit=" m")),
        ("Lorey height", _fmt(stand["lorey_height_m"], ".1f", unit=" m")),
        ("Stem volume", f"{_fmt(stand['volume_m3_per_ha'], '.1f', unit=' m³/ha')} ({stand['volume_method']})"),
        ("Heights modelled", f"{stand['n_heights_modelled']} ({curve})"),
    ]
    kv = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    per_ha = np.asarray(classes["stems_per_ha"], dtype=float) if len(classes) else np.zeros(0)
    top = float(np.nanmax(per_ha)) if len(per_ha) and np.nanmax(per_ha) > 0 else 1.0
    bars = "".join(
        f"<tr><td>{100 * lo:.0f}–{100 * hi:.0f}</td><td>{n}</td><td>{_fmt(f, '.0f')}</td>"
        f'<td class=h><div class=bar style="width:{100 * np.nan_to_num(f) / top:.1f}%"></div></td></tr>'
        for lo, hi, n, f in zip(classes["class_low_m"], classes["class_high_m"], classes["n_trees"], per_ha)
    ) if len(classes) else ""
    return (
        f'<h2>Stand per hectare</h2><table class="kv">{kv}</table>'
        "<h3>DBH classes</h3><table><tr><th>DBH (cm)</th><th>trees</th><th>stems/ha</th><th></th>"
        f"</tr>{bars or '<tr><td colspan=4>no tree with a DBH in the plot</td></tr>'}</table>"
    )


def write_report(
    result: Any,
    path: str | Path,
    *,
    figures: dict[str, Path],
    stand: Mapping[str, Any] | None = None,
    classes: Any = None,
) -> None:
    """A self-contained HTML page: summary, the stand per hectare and its DBH classes (the row
    of ``stand.csv`` and the table of ``dbh_classes.csv``, when given), tree table, figures
    (linked), failures."""
    path = Path(path)
    trees = result.trees
    dbh = np.asarray(trees["dbh_m"], dtype=float) if len(trees) else np.array([])
    measured = np.isfinite(dbh)
    record = result.run_record()
    summary = [
        ("Input", result.cloud.source or "in-memory cloud"),
        ("Points", f"{len(result.cloud):,}"),
        ("Trees", str(len(trees))),
        ("Trees with DBH", str(int(measured.sum()))),
        ("Mean DBH", f"{100 * dbh[measured].mean():.1f} cm" if measured.any() else "–"),
        ("Basal area in the table", f"{(np.pi / 4 * dbh[measured] ** 2).sum():.3f} m²"),
        ("Method", result.config.method),
        ("Seed", str(result.config.seed)),
        ("macif version", result.version),
        ("Time", ", ".join(f"{k} {v:.1f} s" for k, v in result.timings_s.items())),
    ]
    rows_html = []
    for row in trees.rows():
        cells = "".join(
            f'<td class="{"s" if c in ("dbh_status", "message") else ""}">{_cell(row.get(c), c)}</td>'
            for c in _REPORT_COLUMNS
        )
        rows_html.append(f"<tr>{cells}</tr>")
    failures = (
        "".join(
            f"<li class=fail>tree {f.tree_id} ({html.escape(f.stage)}): {html.escape(f.reason)}</li>"
            for f in result.failures
        )
        or "<li>none</li>"
    )
    imgs = "".join(
        f"<h3>{html.escape(k.removeprefix('fig_').replace('_', ' '))}</h3>"
        f'<img src="{html.escape(str(p.relative_to(path.parent)))}" alt="{html.escape(k)}">'
        for k, p in figures.items()
    )
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>macif report – {html.escape(result.cloud.name)}</title>
<style>{_STYLE}</style></head><body>
<h1>macif report: {html.escape(result.cloud.name)}</h1>
<table class="kv">{"".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in summary)}</table>
{_stand_html(stand, classes) if stand is not None else ""}
<h2>Trees</h2>
<p>Positions in the input's coordinate frame (metres); DBH at {result.config.breast_height_m} m above ground.</p>
<table><tr>{"".join(f"<th>{html.escape(c)}</th>" for c in _REPORT_COLUMNS)}</tr>{"".join(rows_html)}</table>
<h2>Failures</h2><ul>{failures}</ul>
<h2>Figures</h2>{imgs}
<p style="font-size:11px;color:#777">Files: trees.csv, sections.csv, stand.csv, dbh_classes.csv, trees.geojson, LAZ clouds, run.json
(config and timings). Seed {record["seed"]}.</p>
</body></html>
"""
    atomic_write_text(path, page)
