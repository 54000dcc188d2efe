"""``macif demo``: the whole job on an embedded synthetic plot, printed beside the known truth."""

from __future__ import annotations

import dataclasses
import sys

import click
import numpy as np

from ._common import (
    friendly_errors,
    outdir_option,
    prepare_kernels,
    seed_option,
    verbosity_options,
)

#: The embedded example: a small TLS-like plot, generated on the fly (nothing is downloaded).
DEMO_PLOT = {"size_m": (20.0, 20.0), "n_trees": 10, "preset": "tls"}


@click.command("demo")
@outdir_option("Also write every output (tables, GIS, LAZ, figures, report) here.")
@seed_option
@verbosity_options
@friendly_errors
def demo(outdir: str | None, seed: int) -> None:
    """Simulate a plot with known trees, measure it, and compare with the truth."""
    from ..evaluate import match_trees
    from ..pipeline import process_plot
    from ..simulate import simulate_plot

    click.echo(
        f"simulating a {DEMO_PLOT['size_m'][0]:.0f} x {DEMO_PLOT['size_m'][1]:.0f} m plot "
        f"with {DEMO_PLOT['n_trees']} trees (seed {seed}) ..."
    )
    plot = simulate_plot(rng=seed, **DEMO_PLOT)
    cloud = dataclasses.replace(plot.cloud, source="demo_plot.laz")  # names the output files
    click.echo(f"{len(plot.cloud):,} points; measuring ...")
    prepare_kernels()
    with click.progressbar(length=DEMO_PLOT["n_trees"], label="trees", file=sys.stderr) as bar:
        last = [0]

        def progress(done: int, total: int) -> None:
            bar.length = total
            bar.update(done - last[0])
            last[0] = done

        result = process_plot(cloud, seed=seed, progress=progress)
    trees, truth = result.trees, plot.truth
    det_xy = (
        np.c_[np.asarray(trees["x_m"], float), np.asarray(trees["y_m"], float)]
        if len(trees)
        else np.empty((0, 2))
    )
    i_det, i_ref = match_trees(det_xy, np.c_[truth["x_m"], truth["y_m"]])
    found = dict(zip(i_ref.tolist(), i_det.tolist()))
    click.echo(
        f"\n{'truth':>5} {'dbh_true_cm':>11} {'dbh_cm':>7} {'err_cm':>7} {'pos_err_cm':>10}  status"
    )
    errors = []
    for k in range(len(truth)):
        d_true = 100 * float(truth["dbh_m"][k])
        if k not in found:
            click.echo(f"{k + 1:5d} {d_true:11.1f} {'-':>7} {'-':>7} {'-':>10}  not found")
            continue
        j = found[k]
        d = 100 * float(trees["dbh_m"][j])
        pos = 100 * float(np.hypot(det_xy[j, 0] - truth["x_m"][k], det_xy[j, 1] - truth["y_m"][k]))
        errors.append(d - d_true)
        click.echo(
            f"{k + 1:5d} {d_true:11.1f} {d:7.1f} {d - d_true:7.1f} {pos:10.1f}  {trees['dbh_status'][j]}"
        )
    err = np.asarray(errors, float)
    ok = np.isfinite(err)
    click.echo(
        f"\nfound {len(found)} of {len(truth)} trees; DBH mean abs error "
        f"{np.abs(err[ok]).mean() if ok.any() else float('nan'):.2f} cm; "
        f"time {result.timings_s.get('total', 0):.1f} s"
    )
    if outdir:
        from ..outputs import write_outputs

        written = write_outputs(result, outdir)
        truth.to_csv(f"{outdir}/truth.csv")
        click.echo(f"outputs written to {outdir}/ (open {written['report']})")
