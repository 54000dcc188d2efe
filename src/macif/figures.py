"""Figures of a stem fit (section points with the circles before and after correction, and the
diameter profile over height, like the MACiF paper's Figures 7-8) and of a plot run (the map
with the plot's boundary, the DBH histogram per hectare, the height-diameter chart with the
Näslund curve, the trees' stem profiles).

matplotlib is imported only when a figure is drawn (:mod:`macif._plotting`: a plain Figure
rendered by Agg, without pyplot); nothing here calls ``plt.show``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._atomic import atomic_path
from ._plotting import circle_patch, legend_handle, new_figure, nice_ticks, patch_collection
from ._validation import check_choice
from .cloud import PointCloud
from .inventory import PlotArea, dbh_classes, naslund_height
from .stem import StemResult, input_points
from .table import Table

#: Section heights drawn in the circle panels, metres (the nearest sections with points).
PANEL_HEIGHTS_M = (0.5, 1.3, 3.0, 6.0, 9.0, 12.0)


def _circle(ax: Any, x: float, y: float, r: float, **style: Any) -> None:
    if np.isfinite([x, y, r]).all() and r > 0:
        t = np.linspace(0, 2 * np.pi, 181)
        ax.plot(x + r * np.cos(t), y + r * np.sin(t), **style)


def plot_stem(
    cloud_or_xyz: PointCloud | npt.ArrayLike, result: StemResult, *, path: str | Path | None = None
) -> Any:
    """Draw the stem figure; write it to ``path`` (atomically) when given.

    Parameters
    ----------
    cloud_or_xyz : PointCloud or array-like of shape (n_points, 3)
        What was given to :func:`macif.fit_stem`, metres.
    result : StemResult
    path : str or Path, optional
        Output image; the format follows the suffix.

    Returns
    -------
    matplotlib.figure.Figure
    """
    local, offset = input_points(cloud_or_xyz)
    pts = local + offset  # the frame of the result's x_m, y_m
    z_pts = result.axis.forward(local)[:, 2]
    sec = result.sections
    half = float(result.params.get("thickness_m", 0.07)) / 2
    fig = new_figure(13, 6.5, layout="constrained")
    grid = fig.add_gridspec(2, 4)
    z = np.asarray(sec["z_m"], dtype=float)
    has_points = np.asarray(sec["n_points"]) > 0
    panels = []
    for h in PANEL_HEIGHTS_M:
        if has_points.any():
            k = int(np.flatnonzero(has_points)[np.argmin(np.abs(z[has_points] - h))])
            if k not in panels:
                panels.append(k)
    for i, k in enumerate(panels[:6]):
        ax = fig.add_subplot(grid[i // 3, i % 3])
        sel = (z_pts >= z[k] - half) & (z_pts < z[k] + half)
        ax.scatter(pts[sel, 0], pts[sel, 1], s=2, c="0.4", linewidths=0)
        _circle(ax, sec["initial_x_m"][k], sec["initial_y_m"][k], sec["initial_radius_m"][k],
                color="tab:red", ls="--", lw=1, label="initial")
        _circle(ax, sec["x_m"][k], sec["y_m"][k], sec["radius_m"][k], color="tab:blue", lw=1.5,
                label=str(sec["status"][k]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"z = {z[k]:.2f} m", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, loc="upper right")
    prof = fig.add_subplot(grid[:, 3])
    prof.plot(2 * np.asarray(sec["initial_radius_m"], dtype=float), z, ".", ms=2, color="tab:red",
              label="initial fit")
    prof.plot(np.asarray(sec["diameter_m"], dtype=float), z, "-", color="tab:blue", label=result.method)
    d = np.asarray(sec["diameter_m"], dtype=float)
    finite = np.isfinite(d)
    if finite.any():
        prof.set_xlim(0, 1.5 * float(np.nanmax(d)))
    prof.set_xlabel("diameter (m)")
    prof.set_ylabel("height (m)")
    prof.set_title(f"DBH {100 * result.dbh_m:.1f} cm ({result.dbh_status})", fontsize=9)
    prof.legend(fontsize=7)
    if path is not None:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    return fig


#: Trees per profile sheet (a grid of small diameter-over-height panels).
PROFILES_PER_SHEET = 30
#: The figures of a plot run (:func:`write_figures`' ``kinds``).
FIGURE_KINDS = ("plot_map", "dbh_histogram", "height_curve", "profiles")
#: Resolution of the plot run's figures, dots per inch (small files, readable in a browser).
PLOT_DPI = 90
#: Colour of a tree on the map by ``dbh_status`` (any other status, ``failed``: red).
DBH_STATUS_COLOURS = {"measured": "tab:green", "corrected": "tab:blue", "interpolated": "tab:orange"}
#: Colour of a section on the profile sheets by its ``status`` (``empty`` sections are not drawn).
SECTION_STATUS_COLOURS = {
    "reference": "darkgreen",
    "accepted": "tab:green",
    "corrected": "tab:blue",
    "carried": "tab:orange",
    "fitted": "tab:purple",
    "failed": "tab:red",
}
#: Marker of a tree on the height-diameter chart by ``height_status``: (marker, filled, label).
HEIGHT_MARKERS = {
    "measured": ("o", True, "measured height"),
    "short": ("v", False, "short (a lower bound)"),
    "modelled": ("s", False, "modelled (Näslund curve)"),
}


def _draw_boundary(ax: Any, plot: PlotArea | None, offset_m: tuple[float, float]) -> bool:
    """The plot's circle or polygon on ``ax`` (nothing for the ground's footprint)."""
    if plot is not None and plot.center_m is not None and plot.radius_m is not None:
        t = np.linspace(0, 2 * np.pi, 361)
        x = plot.center_m[0] - offset_m[0] + plot.radius_m * np.cos(t)
        y = plot.center_m[1] - offset_m[1] + plot.radius_m * np.sin(t)
    elif plot is not None and plot.boundary_m is not None:
        ring = np.vstack([plot.boundary_m, plot.boundary_m[:1]])
        x, y = ring[:, 0] - offset_m[0], ring[:, 1] - offset_m[1]
    else:
        return False
    ax.plot(x, y, "-", color="k", lw=1.2)
    return True


def plot_map(
    trees: Table, *, ax: Any = None, offset_m: tuple[float, float] = (0.0, 0.0),
    plot: PlotArea | None = None,
) -> Any:  # fmt: skip
    """Tree positions as circles scaled by DBH (x10), labelled with their ids, and the plot.

    Parameters
    ----------
    trees : Table
        The tree table (``tree_id``, ``x_m``, ``y_m``, ``dbh_m``, ``dbh_status``, ``in_plot``).
    ax : matplotlib Axes, optional
        Where to draw (a new figure's by default).
    offset_m : (float, float)
        Subtracted from x and y (the cloud's local origin).
    plot : PlotArea, optional
        Its circle or polygon is drawn (a ground footprint is named in the legend); trees
        outside it (``in_plot`` false) are grey, dashed. A tree without a DBH is a cross.

    Returns
    -------
    matplotlib Axes
    """
    if ax is None:
        ax = new_figure(7, 7).add_subplot()
    x = np.asarray(trees["x_m"], dtype=float) - offset_m[0]
    y = np.asarray(trees["y_m"], dtype=float) - offset_m[1]
    dbh = np.asarray(trees["dbh_m"], dtype=float)
    status = np.asarray(trees["dbh_status"]).astype(str)
    inside = np.asarray(trees["in_plot"]).astype(bool) if "in_plot" in trees else np.ones(len(x), bool)
    circles, crosses = [], {}
    for xi, yi, d, s, t, k in zip(x, y, dbh, status, trees["tree_id"], inside):
        if not (np.isfinite(xi) and np.isfinite(yi)):
            continue
        colour = DBH_STATUS_COLOURS.get(s, "tab:red") if k else "0.55"
        if not np.isfinite(d):  # no DBH: a cross, its id beside it
            crosses.setdefault(colour, []).append((xi, yi))
            ax.annotate(str(int(t)), (xi, yi), xytext=(5, 5), textcoords="offset points", fontsize=7)
            continue
        circles.append(circle_patch((xi, yi), 5 * d, fill=False, lw=1.5, color=colour,
                                    ls="-" if k else "--"))  # fmt: skip
        ax.text(xi, yi, str(int(t)), ha="center", va="center", fontsize=7)
    if circles:  # one artist: thousands of patches, each added alone, take seconds
        ax.add_collection(patch_collection(circles))
    for colour, points in crosses.items():
        ax.plot(*np.transpose(points), "x", ms=7, mew=1.5, color=colour)
    drawn = _draw_boundary(ax, plot, offset_m)
    ax.set_aspect("equal")
    ax.autoscale_view()
    if np.isfinite(x).any() and not drawn:
        pad = 0.5 + 5 * float(np.nanmax(dbh)) if np.isfinite(dbh).any() else 1.0
        ax.set_xlim(np.nanmin(x) - pad, np.nanmax(x) + pad)
        ax.set_ylim(np.nanmin(y) - pad, np.nanmax(y) + pad)
    ax.set_xlabel(f"x - {offset_m[0]:.0f} (m)")
    ax.set_ylabel(f"y - {offset_m[1]:.0f} (m)")
    handles = [legend_handle(color=c, lw=2, label=f"DBH {s}") for s, c in DBH_STATUS_COLOURS.items()]
    handles.append(legend_handle(color="tab:red", marker="x", mew=1.5, ls="none", label="no DBH (failed)"))
    if not inside.all():
        handles.append(legend_handle(color="0.55", lw=1.5, ls="--", label="outside the plot"))
    if plot is not None:
        label = f"plot ({plot.area_source})" if drawn else "plot: the whole cloud"
        handles.append(legend_handle(color="k" if drawn else "none", lw=1.2, label=label))
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    # a fixed y: placing a title automatically measures the tick labels (a second layout)
    ax.set_title("Trees: circle = 10 x DBH, number = tree id", fontsize=9, y=1.0)
    return ax


def plot_dbh_histogram(classes: Table, *, ax: Any = None) -> Any:
    """Stems per hectare by DBH class (a table of :func:`macif.inventory.dbh_classes`).

    Returns the matplotlib Axes; each bar is labelled with its number of trees, the share of
    trees whose diameter was imputed (``n_dbh_imputed``) is hatched.
    """
    if ax is None:
        ax = new_figure(6, 3.5).add_subplot()
    low = 100 * np.asarray(classes["class_low_m"], dtype=float)
    high = 100 * np.asarray(classes["class_high_m"], dtype=float)
    per_ha = np.nan_to_num(np.asarray(classes["stems_per_ha"], dtype=float))
    bars = ax.bar(low, per_ha, width=high - low, align="edge", color="#6a9", edgecolor="k", lw=0.6)
    ax.bar_label(bars, labels=[str(int(n)) if n else "" for n in classes["n_trees"]], fontsize=7)
    if "n_dbh_imputed" in classes and np.any(np.asarray(classes["n_dbh_imputed"]) > 0):
        share = np.asarray(classes["n_dbh_imputed"], dtype=float) / np.maximum(classes["n_trees"], 1)
        ax.bar(low, per_ha * share, width=high - low, align="edge", fill=False, hatch="//",
               edgecolor="k", lw=0.6, label="diameter imputed (no DBH measured)")  # fmt: skip
        ax.legend(fontsize=7, loc="upper right")
    if len(low):
        ax.set_xticks(np.r_[low, high[-1:]])
    ax.set_xlabel("DBH class (cm)")
    ax.set_ylabel("stems per hectare")
    ax.set_title("DBH classes of the trees in the plot (number on a bar: trees)", fontsize=9, y=1.0)
    ax.margins(y=0.12)
    return ax


def plot_height_curve(trees: Table, height_curve: Mapping[str, Any], *, ax: Any = None) -> Any:
    """Heights against DBH by ``height_status``, and the Näslund curve when there is one.

    Parameters
    ----------
    trees : Table
        The tree table (``dbh_m``, ``height_m``, ``height_status``).
    height_curve : mapping
        The run's curve (:func:`macif.inventory.model_heights`: ``a``, ``b``, ``rmse_m``).
    ax : matplotlib Axes, optional

    Returns
    -------
    matplotlib Axes
    """
    if ax is None:
        ax = new_figure(6, 4).add_subplot()
    d = 100 * np.asarray(trees["dbh_m"], dtype=float)
    h = np.asarray(trees["height_m"], dtype=float)
    status = np.asarray(trees["height_status"]).astype(str)
    for name, (marker, filled, label) in HEIGHT_MARKERS.items():
        m = (status == name) & np.isfinite(d) & np.isfinite(h)
        ax.plot(d[m], h[m], marker, ls="none", ms=5, color="tab:blue",
                mfc="tab:blue" if filled else "none", label=f"{label} ({int(m.sum())})")  # fmt: skip
    a, b = height_curve.get("a"), height_curve.get("b")
    if a is not None and b is not None and np.isfinite(d).any():
        grid = np.linspace(max(np.nanmin(d) - 5, 1.0), np.nanmax(d) + 5, 100)
        ax.plot(grid, naslund_height(grid / 100, a, b), "-", color="k", lw=1,
                label=f"Näslund curve (RMSE {height_curve.get('rmse_m', np.nan):.1f} m)")  # fmt: skip
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("DBH (cm)")
    ax.set_ylabel("height (m)")
    ax.set_title("Height over diameter", fontsize=9, y=1.0)
    ax.legend(fontsize=7, loc="lower right")
    return ax


#: Lengths on the profile sheets, points (matplotlib's defaults): a tick mark, the gap from a
#: tick to its label, the title's gap above a panel, an axis label's gap from the tick labels.
_TICK_PT, _TICK_PAD_PT, _TITLE_PAD_PT, _LABEL_PAD_PT = 3.5, 3.5, 6.0, 4.0


def _panel_data(sections: Table, height_m: float, dbh_m: float) -> dict[str, Any]:
    """One tree's profile in centimetres and metres, and its panel's axis limits."""
    z = np.asarray(sections["z_m"], dtype=float)
    d = 100 * np.asarray(sections["diameter_m"], dtype=float)
    return {
        "z": z,
        "d": d,
        "d0": 200 * np.asarray(sections["initial_radius_m"], dtype=float),
        "status": np.asarray(sections["status"]).astype(str),
        "dbh": np.array([100 * dbh_m]),
        # the final diameters, all of them (far-off initial fits cut), and the whole stem
        "x_max": 1.3 * float(np.nanmax(np.r_[d, 100 * dbh_m, 1.0])),
        "y_max": 1.03 * float(np.nanmax(np.r_[z, height_m, 2.0])),
    }


def _in_box(box: tuple[float, float, float, float], panel: Mapping[str, Any], x: Any, y: Any) -> np.ndarray:
    """Points (cm, m) of a panel as figure fractions of its ``box``; NaN outside the limits."""
    fx, fy = np.asarray(x, dtype=float) / panel["x_max"], np.asarray(y, dtype=float) / panel["y_max"]
    out = ~((fx >= 0) & (fx <= 1) & (fy >= 0) & (fy <= 1))
    xy = np.column_stack([box[0] + box[2] * fx, box[1] + box[3] * fy])
    xy[out] = np.nan
    return xy


def _panel_frame(ax: Any, box: tuple[float, float, float, float], panel: Mapping[str, Any],
                 title: str, pt: tuple[float, float], labels: tuple[bool, bool]) -> np.ndarray:  # fmt: skip
    """The frame, ticks, tick labels, title and axis labels of one panel of a profile sheet.

    ``ax`` spans the figure in figure fractions; ``pt`` is one point (x, y) in them; ``labels``
    says whether the x and the y axis are labelled. Texts are added to ``ax``; the frame and
    the tick marks are returned as a polyline (NaN rows between the pieces) to draw with the
    other panels'.
    """
    left, bottom, width, height = box
    x_ticks = nice_ticks(0.0, panel["x_max"], 3)
    x_ticks = x_ticks[(x_ticks >= 0) & (x_ticks <= panel["x_max"])]
    y_ticks = nice_ticks(0.0, panel["y_max"], 3)
    y_ticks = y_ticks[(y_ticks >= 0) & (y_ticks <= panel["y_max"])]
    xs, ys = left + width * x_ticks / panel["x_max"], bottom + height * y_ticks / panel["y_max"]
    gap_x, gap_y = (_TICK_PT + _TICK_PAD_PT) * pt[0], (_TICK_PT + _TICK_PAD_PT) * pt[1]
    for x, v in zip(xs, x_ticks):
        ax.text(x, bottom - gap_y, f"{v:g}", ha="center", va="top", fontsize=6)
    y_labels = [f"{v:g}" for v in y_ticks]
    for y, label in zip(ys, y_labels):
        ax.text(left - gap_x, y, label, ha="right", va="center", fontsize=6)
    ax.text(left + width / 2, bottom + height + _TITLE_PAD_PT * pt[1], title, ha="center", va="bottom",
            fontsize=7)  # fmt: skip
    if labels[0]:  # below the 6 pt tick labels
        label_y = bottom - gap_y - (7 + _LABEL_PAD_PT) * pt[1]
        ax.text(left + width / 2, label_y, "diameter (cm)", ha="center", va="top", fontsize=6)
    if labels[1]:  # 6 pt digits are about 3.5 pt wide
        label_x = left - gap_x - (3.5 * max(map(len, y_labels), default=1) + _LABEL_PAD_PT) * pt[0]
        ax.text(label_x, bottom + height / 2, "height (m)", ha="right", va="center", rotation=90,
                fontsize=6)  # fmt: skip
    right, top = left + width, bottom + height
    frame = [[left, bottom], [right, bottom], [right, top], [left, top], [left, bottom]]
    ticks = [[(x, bottom), (x, bottom - _TICK_PT * pt[1])] for x in xs]
    ticks += [[(left, y), (left - _TICK_PT * pt[0], y)] for y in ys]
    return _joined([np.array(frame)] + [np.array(t) for t in ticks])


def _joined(pieces: list[np.ndarray]) -> np.ndarray:
    """Polylines of shape (n, 2) as one, a NaN row between them (one matplotlib line)."""
    gap = np.full((1, 2), np.nan)
    return np.concatenate([part for piece in pieces for part in (piece, gap)] or [gap])


def _profile_sheet_axes(fig: Any, rows: int, cols: int) -> tuple[Any, list[tuple[float, float, float, float]]]:
    """The sheet's one Axes, spanning the figure in figure fractions, and its panels' boxes."""
    height_in = fig.get_figheight()
    grid = fig.add_gridspec(rows, cols, left=0.06, right=0.99, bottom=0.3 / height_in + 0.02,
                            top=1 - 0.45 / height_in - 0.03, wspace=0.35, hspace=0.6)  # fmt: skip
    bottoms, tops, lefts, rights = grid.get_grid_positions(fig)
    boxes = [(lefts[c], bottoms[r], rights[c] - lefts[c], tops[r] - bottoms[r])
             for r in range(rows) for c in range(cols)]  # fmt: skip
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    return ax, boxes


def plot_profiles(sections: Table, tree_ids: Any, *, fig: Any = None, trees: Table | None = None) -> Any:
    """A sheet of stem profiles (diameter against height above ground), one panel per tree.

    Each panel shows the whole stem, from the ground to the tree's height (``trees``'
    ``height_m``, else the highest section): initial fits grey, final diameters coloured by the
    sections' status (:data:`SECTION_STATUS_COLOURS`, in the sheet's legend), the DBH a
    diamond at 1.3 m. The panels are drawn on one Axes spanning the figure, a few lines for
    all of them (an Axes per panel, with its ticks, cost most of a sheet's drawing time).

    Parameters
    ----------
    sections : Table
        The run's section table.
    tree_ids : iterable of int
        The trees of the sheet, in order.
    fig : matplotlib Figure, optional
        Where to draw (a new one by default).
    trees : Table, optional
        The tree table, for each tree's height and DBH.

    Returns
    -------
    matplotlib Figure
    """
    tree_ids = list(tree_ids)
    n = max(len(tree_ids), 1)
    cols = min(6, n)
    rows = math.ceil(n / cols)
    if fig is None:
        fig = new_figure(2.2 * cols, 2.4 * rows + 0.6)
    height_m, dbh_m = _sheet_trees(trees, tree_ids)
    sec_tree = np.asarray(sections["tree_id"]) if len(sections) else np.array([])
    on_sheet = np.isin(sec_tree, tree_ids)  # one pass over a large run's sections per sheet
    sections, sec_tree = sections.select(on_sheet), sec_tree[on_sheet]
    ax, boxes = _profile_sheet_axes(fig, rows, cols)
    pt = (1 / 72 / fig.get_figwidth(), 1 / 72 / fig.get_figheight())
    lines: dict[str, list[np.ndarray]] = {"frame": [], "initial": [], "final": [], "dbh": []}
    status = []
    for k, t in enumerate(tree_ids):
        panel = _panel_data(sections.select(sec_tree == t), height_m[k], dbh_m[k])
        labels = (k + cols >= len(tree_ids), k % cols == 0)  # the bottom panels', the left ones'
        lines["frame"].append(_panel_frame(ax, boxes[k], panel, f"tree {int(t)}", pt, labels))
        lines["initial"].append(_in_box(boxes[k], panel, panel["d0"], panel["z"]))
        lines["final"].append(_in_box(boxes[k], panel, panel["d"], panel["z"]))
        lines["dbh"].append(_in_box(boxes[k], panel, panel["dbh"], [1.3]))
        status += [panel["status"], [""]]
    joined = {key: _joined(parts).T for key, parts in lines.items()}
    ax.plot(*joined["frame"], "-", color="k", lw=0.8)
    ax.plot(*joined["initial"], ".", ms=1.5, color="0.7")
    ax.plot(*joined["final"], "-", lw=0.8, color="0.3")
    status_all = np.concatenate(status or [[""]])
    for name, colour in SECTION_STATUS_COLOURS.items():
        m = status_all == name
        if m.any():
            ax.plot(joined["final"][0][m], joined["final"][1][m], ".", ms=3, color=colour)
    ax.plot(*joined["dbh"], "D", ms=4, mfc="none", color="k")
    handles = [legend_handle(color=c, marker=".", ls="none", ms=6, label=s) for s, c in SECTION_STATUS_COLOURS.items()]
    handles += [legend_handle(color="0.7", marker=".", ls="none", label="initial fit"),
                legend_handle(color="k", marker="D", mfc="none", ls="none", label="DBH at 1.3 m")]  # fmt: skip
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=7, frameon=False)
    return fig


def _sheet_trees(trees: Table | None, tree_ids: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Height and DBH, metres, of each of ``tree_ids`` in ``trees`` (NaN where not known)."""
    if trees is None or not len(trees):
        return np.full(len(tree_ids), np.nan), np.full(len(tree_ids), np.nan)
    where = {t: i for i, t in enumerate(np.asarray(trees["tree_id"]).tolist())}
    rows = np.array([where.get(int(t), -1) for t in tree_ids], dtype=int)

    def values(name: str) -> np.ndarray:
        column = np.asarray(trees[name], dtype=float) if name in trees else np.full(len(trees), np.nan)
        return np.where(rows >= 0, column[rows], np.nan)

    return values("height_m"), values("dbh_m")


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        # fastest zlib level: a third less encoding time than the default for ~20% more bytes
        fig.savefig(tmp, dpi=PLOT_DPI, pil_kwargs={"compress_level": 1})
    return path


def write_figures(
    trees: Table, sections: Table, folder: str | Path, offset_m: tuple[float, float] = (0.0, 0.0),
    plot: PlotArea | None = None, height_curve: Mapping[str, Any] | None = None,
    class_width_m: float = 0.05, breast_height_m: float = 1.3, *,
    kinds: Collection[str] = FIGURE_KINDS,
) -> dict[str, Path]:  # fmt: skip
    """The figures of a plot run, as PNG files in ``folder`` (:data:`PLOT_DPI`).

    The map (``plot_map.png``), the DBH histogram of the trees in the plot
    (``dbh_histogram.png``; with a ``plot`` only), the height-diameter chart
    (``height_curve.png``; with a ``height_curve`` only) and the profile sheets
    (``profiles_<n>.png``, :data:`PROFILES_PER_SHEET` trees each). Each kind is drawn on its
    own, so that two calls with complementary ``kinds`` (e.g. ``("profiles",)`` and the rest)
    can run in two processes.

    Parameters
    ----------
    trees, sections : Table
        The run's tree and section tables.
    folder : str or Path
        Where the files go (made if missing).
    offset_m : (float, float)
        Subtracted from the map's x and y (the cloud's local origin).
    plot : PlotArea, optional
        The plot: its boundary on the map, its area for the histogram's stems per hectare.
    height_curve : mapping, optional
        The run's Näslund curve (:func:`macif.inventory.model_heights`).
    class_width_m : float, default=0.05
        The histogram's DBH class width, metres (as ``dbh_classes.csv``).
    breast_height_m : float, default=1.3
        Breast height, metres: the histogram imputes the trees without a DBH as
        ``dbh_classes.csv`` (:func:`macif.inventory.stand_diameters`).
    kinds : collection of str, default=FIGURE_KINDS
        The figures to draw, of :data:`FIGURE_KINDS` (``"plot_map"``, ``"dbh_histogram"``,
        ``"height_curve"``, ``"profiles"``: every sheet).

    Returns
    -------
    dict of str to Path
        ``{"fig_plot_map": ..., "fig_dbh_histogram": ..., "fig_height_curve": ...,
        "fig_profiles_1": ...}``, the figures written.
    """
    for kind in kinds:
        check_choice(kind, FIGURE_KINDS, "figure kind")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    if "plot_map" in kinds:
        fig = new_figure(8.5, 7)
        plot_map(trees, ax=fig.add_subplot(), offset_m=offset_m, plot=plot)
        fig.subplots_adjust(left=0.08, right=0.75, bottom=0.08, top=0.95)
        out["fig_plot_map"] = _save(fig, folder / "plot_map.png")
    if plot is not None and "dbh_histogram" in kinds:
        fig = new_figure(6.5, 3.5)
        # fixed margins: a constrained layout would draw the figure twice
        fig.subplots_adjust(left=0.11, right=0.98, bottom=0.14, top=0.92)
        classes = dbh_classes(trees, plot.area_ha, class_width_m=class_width_m, sections=sections,
                              height_curve=height_curve, breast_height_m=breast_height_m)  # fmt: skip
        plot_dbh_histogram(classes, ax=fig.add_subplot())
        out["fig_dbh_histogram"] = _save(fig, folder / "dbh_histogram.png")
    if height_curve is not None and "height_curve" in kinds:
        fig = new_figure(6.5, 4)
        fig.subplots_adjust(left=0.09, right=0.98, bottom=0.12, top=0.93)
        plot_height_curve(trees, height_curve, ax=fig.add_subplot())
        out["fig_height_curve"] = _save(fig, folder / "height_curve.png")
    ids = [int(t) for t in trees["tree_id"]] if len(trees) and "profiles" in kinds else []
    for sheet, start in enumerate(range(0, len(ids), PROFILES_PER_SHEET), 1):
        fig = plot_profiles(sections, ids[start : start + PROFILES_PER_SHEET], trees=trees)
        out[f"fig_profiles_{sheet}"] = _save(fig, folder / f"profiles_{sheet}.png")
    return out


__all__ = [
    "DBH_STATUS_COLOURS",
    "FIGURE_KINDS",
    "HEIGHT_MARKERS",
    "PANEL_HEIGHTS_M",
    "PLOT_DPI",
    "PROFILES_PER_SHEET",
    "SECTION_STATUS_COLOURS",
    "plot_dbh_histogram",
    "plot_height_curve",
    "plot_map",
    "plot_profiles",
    "plot_stem",
    "write_figures",
]
