"""``macif simulate``: write synthetic stems or plots with known truth."""

from __future__ import annotations

from pathlib import Path

import click

from ..simulate.plots import PRESETS
from ._common import friendly_errors, output_option, seed_option, verbosity_options


@click.group()
def simulate() -> None:
    """Write synthetic stems or plots with known truth."""


@simulate.command()
@output_option
@seed_option
@click.option("--branches", is_flag=True, help="Add the MACiF paper's simulated branches.")
@click.option(
    "--dbh", type=click.FloatRange(min=0.01), default=0.3, show_default=True, help="DBH, metres."
)
@click.option(
    "--height",
    type=click.FloatRange(min=1.5),
    default=12.0,
    show_default=True,
    help="Stem height, metres.",
)
@verbosity_options
@friendly_errors
def stem(output: Path, seed: int, branches: bool, dbh: float, height: float) -> None:
    """One synthetic stem (z = height above ground) and its true sections."""
    from ..simulate import simulate_stem, with_branches, write_plot

    synthetic = simulate_stem(rng=seed, dbh_m=dbh, height_m=height)
    if branches:
        synthetic = with_branches(synthetic, rng=seed + 1)
    cloud_path, truth_path = write_plot(synthetic, output)
    click.echo(f"wrote {cloud_path} ({len(synthetic.xyz)} points, DBH {synthetic.dbh_m:.4f} m)")
    click.echo(f"wrote {truth_path} ({len(synthetic.truth)} sections)")


@simulate.command()
@output_option
@seed_option
@click.option(
    "--preset",
    type=click.Choice(list(PRESETS)),
    default="tls",
    show_default=True,
    help="Sensor-like point densities and noise (conifer: TLS of a stand of branchy conifers).",
)
@click.option(
    "--size",
    type=click.FloatRange(min=3.0),
    default=30.0,
    show_default=True,
    help="Side of the square plot, metres.",
)
@click.option(
    "--trees", type=click.IntRange(min=1), default=25, show_default=True, help="Number of trees."
)
@verbosity_options
@friendly_errors
def plot(output: Path, seed: int, preset: str, size: float, trees: int) -> None:
    """A synthetic plot (UTM coordinates, ETRS89 / UTM 30N) and its tree list."""
    from ..simulate import simulate_plot, write_plot

    synthetic = simulate_plot(rng=seed, preset=preset, size_m=(size, size), n_trees=trees)
    cloud_path, truth_path = write_plot(synthetic, output)
    click.echo(f"wrote {cloud_path} ({len(synthetic.cloud)} points)")
    click.echo(f"wrote {truth_path} ({len(synthetic.truth)} trees)")
