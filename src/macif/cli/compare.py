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
    if s["n_height_compared"]:
        lines.append(
            f"height ({s['n_height_compared']} pairs): bias {_fmt(s['height_bias_m'], 'm')}, "
            f"RMSE {_fmt(s['height_rmse_m'], 'm').lstrip('+')}"
        )
    return "\n".join(lines)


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
    help="Only the trees of TREES.csv marked in_plot (a run with --plot-radius or --plot-boundary).",
)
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
    With -o, compare.json and matches.csv (every pair, omitted and commission tree) go there.
    """
    from ..comparison import compare_trees, read_tree_list
    from ..outputs import dumps_json

    detected = read_tree_list(trees)
    if in_plot:
        detected = detected.select(np.asarray(detected["in_plot"], dtype=bool))
    ref = read_tree_list(
        reference, x=ref_x, y=ref_y, dbh=ref_dbh, dbh_unit=ref_dbh_unit, height=ref_height,
        tree_id=ref_id,
    )  # fmt: skip
    result = compare_trees(detected, ref, max_distance_m=max_distance)
    summary = {"trees": trees, "reference": reference, **result.summary}
    if outdir is not None:
        from .._atomic import atomic_write_text

        out = Path(outdir)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "compare.json", dumps_json(summary))
        result.matches.to_csv(out / "matches.csv")
    click.echo(dumps_json(summary) if as_json else _summary_text(result.summary, trees, reference))
