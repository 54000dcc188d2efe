"""``macif compare``: a run's trees against a reference tree list (field inventory or truth)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click
import numpy as np

from ._common import friendly_errors, outdir_option, verbosity_options


def _fmt(value: float, spec: str) -> str:
    """``value`` (metres, or a share) formatted by ``spec``: ``cm``, ``+cm``, ``m``, ``%``."""
    if not math.isfinite(value):
        return "-"
    return {
        "cm": f"{100 * value:.2f} cm",
        "+cm": f"{100 * value:+.2f} cm",
        "m": f"{value:+.2f} m",
        "%": f"{100 * value:.1f} %",
    }[spec]


def _summary_text(s: dict[str, Any], trees: str, reference: str) -> str:
    """The printout: counts, rates, DBH errors in cm, position and height errors."""
    lines = [
        f"reference trees  {s['n_reference']:5d}  ({reference})",
        f"detected trees   {s['n_detected']:5d}  ({trees})",
        f"matched          {s['matched']:5d}  within {s['max_distance_m']:g} m: detection rate "
        f"{_fmt(s['detection_rate'], '%')}, commission {s['commission']} "
        f"({_fmt(s['commission_rate'], '%')})",
        f"DBH ({s['n_dbh_compared']} pairs; {s['n_dbh_failed']} matched without a DBH): bias "
        f"{_fmt(s['dbh_bias_m'], '+cm')}, RMSE {_fmt(s['dbh_rmse_m'], 'cm')}, MAE "
        f"{_fmt(s['dbh_mae_m'], 'cm')}",
        f"position error: median {_fmt(s['position_median_m'], 'cm')}, max "
        f"{_fmt(s['position_max_m'], 'cm')}",
    ]
    if "plot" in s:
        lines.insert(0, f"in the plot ({s['plot']}): left out {s['n_reference_outside_plot']} "
                        f"reference and {s['n_detected_outside_plot']} detected trees outside it")  # fmt: skip
    if s["n_height_compared"]:
        lines.append(
            f"height ({s['n_height_compared']} pairs): bias {_fmt(s['height_bias_m'], 'm')}, "
            f"RMSE {_fmt(s['height_rmse_m'], 'm').lstrip('+')}"
        )
    return "\n".join(lines)


def _in_plot(
    detected: Any, ref: Any, trees: str, in_plot: bool, radius_m: float | None,
    center_m: tuple[float, float] | None, boundary: str | None,
) -> tuple[Any, Any, dict[str, Any]]:  # fmt: skip
    """Both lists cut to the plot of the options (or of the run, ``--in-plot``), and what was cut."""
    from ..comparison import circle_plot, restrict_to_plot, run_plot
    from ..inventory import M2_PER_HA, PlotArea, polygon_area_m2, read_plot_boundary

    if radius_m is not None and boundary is not None:
        raise click.UsageError("give --plot-radius or --plot-boundary, not both")
    if (radius_m is None) != (center_m is None):
        raise click.UsageError("--plot-radius and --plot-center go together")
    if radius_m is not None:
        plot = circle_plot(center_m, radius_m)  # type: ignore[arg-type]
    elif boundary is not None:
        ring = read_plot_boundary(boundary)
        plot = PlotArea(polygon_area_m2(ring) / M2_PER_HA, f"boundary {Path(boundary).name}", boundary_m=ring)
    elif in_plot:
        plot = run_plot(trees)
        if plot is None:  # no run.json, or the whole cloud: the reference stays whole
            kept = detected.select(np.asarray(detected["in_plot"], dtype=bool))
            return kept, ref, {"plot": "in_plot of TREES.csv", "n_detected_outside_plot": len(detected) - len(kept),
                               "n_reference_outside_plot": 0}  # fmt: skip
    else:
        return detected, ref, {}
    detected, n_det_out = restrict_to_plot(detected, plot)
    ref, n_ref_out = restrict_to_plot(ref, plot)
    return detected, ref, {"plot": plot.area_source, "plot_area_ha": plot.area_ha,
                           "n_detected_outside_plot": n_det_out, "n_reference_outside_plot": n_ref_out}  # fmt: skip


@click.command("compare")
@click.argument("trees", type=click.Path(exists=True, dir_okay=False))
@click.argument("reference", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--max-distance",
    type=click.FloatRange(min=0, min_open=True),
    default=0.5,
    show_default=True,
    help="Largest distance between a tree and its reference match, metres.",
)
@click.option(
    "--in-plot",
    is_flag=True,
    help="Compare in the run's plot only: the trees of both lists inside the circle or boundary "
    "of the run (its run.json beside TREES.csv); for a run without one, TREES.csv's in_plot.",
)
@click.option("--plot-radius", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Compare in this circular plot only (radius, m; with --plot-center).")
@click.option("--plot-center", type=(float, float), default=None, metavar="X Y",
              help="Centre of the --plot-radius circle, in the lists' frame (m).")
@click.option("--plot-boundary", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Compare in this polygon plot only (GeoJSON or GeoPackage).")
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON (metres).")
@outdir_option("Also write compare.json and matches.csv into this folder.")
@click.option("--ref-x", default=None, help="Reference column of x (default: x, x_m).")
@click.option("--ref-y", default=None, help="Reference column of y (default: y, y_m).")
@click.option("--ref-dbh", default=None, help="Reference column of DBH (default: dbh_m, dbh_cm, dbh).")
@click.option(
    "--ref-dbh-unit",
    type=click.Choice(["cm", "m"]),
    default=None,
    help="Unit of the reference DBH (default: from its name, dbh_cm in cm, else metres).",
)
@click.option("--ref-height", default=None, help="Reference column of height (default: height_m, height).")
@click.option("--ref-id", default=None, help="Reference column of tree ids (default: tree_id, id).")
@verbosity_options
@friendly_errors
def compare(
    trees: str,
    reference: str,
    max_distance: float,
    in_plot: bool,
    plot_radius: float | None,
    plot_center: tuple[float, float] | None,
    plot_boundary: str | None,
    as_json: bool,
    outdir: str | None,
    ref_x: str | None,
    ref_y: str | None,
    ref_dbh: str | None,
    ref_dbh_unit: str | None,
    ref_height: str | None,
    ref_id: str | None,
) -> None:
    """Match the trees of TREES.csv (macif run's trees.csv) to REFERENCE.csv one to one
    within --max-distance, and print detection rate, commission, DBH, position and height
    errors (detected minus reference). Reference columns are found by name in any case
    (x/x_m, y/y_m, dbh/dbh_m/dbh_cm, height/height_m, tree_id/id) or named with --ref-*.
    With a plot (--in-plot, --plot-radius, --plot-boundary) both lists are cut to the trees
    standing in it, by position, before matching. With -o, compare.json and matches.csv
    (every pair, omitted and commission tree) go there.
    """
    from ..comparison import compare_trees, read_tree_list
    from ..outputs import dumps_json

    detected = read_tree_list(trees)
    ref = read_tree_list(
        reference, x=ref_x, y=ref_y, dbh=ref_dbh, dbh_unit=ref_dbh_unit, height=ref_height,
        tree_id=ref_id,
    )  # fmt: skip
    detected, ref, plot_summary = _in_plot(detected, ref, trees, in_plot, plot_radius, plot_center,
                                           plot_boundary)  # fmt: skip
    result = compare_trees(detected, ref, max_distance_m=max_distance)
    summary = {"trees": trees, "reference": reference, **result.summary, **plot_summary}
    if outdir is not None:
        from .._atomic import atomic_write_text

        out = Path(outdir)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "compare.json", dumps_json(summary))
        result.matches.to_csv(out / "matches.csv")
    click.echo(dumps_json(summary) if as_json else _summary_text(summary, trees, reference))
