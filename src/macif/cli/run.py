"""``macif run``: plot clouds in, tree tables, GIS layer, clouds, figures and a report out."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ._common import (
    EXIT_FAILURE,
    breast_height_option,
    friendly_errors,
    isolate_option,
    method_option,
    outdir_option,
    prepare_kernels,
    seed_option,
    verbosity_options,
    workers_option,
)

#: Suffixes ``macif run`` picks up when given a folder.
CLOUD_SUFFIXES = (".las", ".laz", ".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy", ".e57")
#: Files a folder of clouds may hold that are not clouds: the truth tables ``macif simulate``
#: writes beside its clouds and ``macif run``'s own outputs (when OUTDIR is the input folder).
SIDE_FILE_PATTERNS = ("*_truth.csv", "trees.csv", "sections.csv", "*_trees.laz", "*_circles.laz")
#: Largest config file read, bytes (a settings file is a few hundred).
MAX_CONFIG_BYTES = 1 << 20
#: PlotConfig field -> the option of ``macif run`` that sets it.
_OPTION_OF_SETTING = {
    "method": "method",
    "isolate": "isolate",
    "seed": "seed",
    "breast_height_m": "breast_height",
    "stripe_m": "stripe_m",
    "height_field": "z0_field",
    "tree_id_field": "tree_id_field",
    "plot_radius_m": "plot_radius",
    "plot_center_m": "plot_center",
    "plot_boundary": "plot_boundary",
    "dbh_class_width_m": "dbh_class_width",
}


def expand_inputs(inputs: tuple[str, ...]) -> tuple[list[Path], list[Path]]:
    """Files as given, and the point-cloud files inside any folder given (sorted); and the side
    files (:data:`SIDE_FILE_PATTERNS`) skipped in those folders."""
    paths: list[Path] = []
    skipped: list[Path] = []
    for item in inputs:
        p = Path(item)
        if not p.is_dir():
            paths.append(p)
            continue
        for q in sorted(p.iterdir()):
            if q.is_file() and q.suffix.lower() in CLOUD_SUFFIXES:
                side = any(q.match(pattern) for pattern in SIDE_FILE_PATTERNS)
                (skipped if side else paths).append(q)
    return paths, skipped


def _progress_bar(name: str, _total: int) -> Callable[[int, int], None]:
    """A tqdm bar on stderr for one input's trees (silent when stderr is not a terminal)."""
    from tqdm import tqdm

    bar = tqdm(desc=name, unit="tree", file=sys.stderr, leave=False, disable=None)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


def load_config(path: str | None) -> dict[str, Any]:
    """Settings from a TOML file (top-level keys or a ``[macif]`` table), read to at most
    :data:`MAX_CONFIG_BYTES`."""
    if path is None:
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    from ..errors import InvalidInputError

    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise InvalidInputError(
                f"config file {path} is larger than {MAX_CONFIG_BYTES >> 20} MiB: not a settings "
                "file (see docs/example-config.toml)"
            )
        data = tomllib.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InvalidInputError(f"config file {path}: {exc}") from None
    settings = data.get("macif", data)
    if not isinstance(settings, dict):
        raise InvalidInputError(
            f"config file {path}: [macif] must be a table of settings, got {settings!r}"
        )
    return settings


@click.command("run")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True))
@outdir_option("Output folder (created if missing).", required=True)
@method_option
@isolate_option
@seed_option
@breast_height_option
@click.option(
    "--stripe",
    "stripe_m",
    type=(float, float),
    default=None,
    metavar="LOW HIGH",
    help="Height band above ground searched for stems, metres (config key stripe_m; default "
    "0.7 2.7); it must contain the breast height.",
)
@click.option(
    "--plot-radius",
    type=float,
    default=None,
    metavar="R",
    help="A circular plot of radius R (m): trees get in_plot, stand.csv is per its area "
    "(config key plot_radius_m). Default plot: the ground's footprint.",
)
@click.option(
    "--plot-center",
    type=(float, float),
    default=None,
    metavar="X Y",
    help="The circle's centre in the input's CRS (config key plot_center_m); default the "
    "centre of the cloud's x/y extent.",
)
@click.option(
    "--plot-boundary",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="FILE",
    help="A polygon plot from a GeoJSON file (GeoPackage with pyogrio) in the input's CRS "
    "(config key plot_boundary).",
)
@click.option(
    "--dbh-class-width",
    type=float,
    default=None,
    help="Width of the DBH classes of dbh_classes.csv, metres (config key dbh_class_width_m; "
    "default 0.05).",
)
@click.option("--z0-field", default=None, help="Use this attribute as height above ground.")
@click.option("--tree-id-field", default=None, help="Use this attribute as tree ids.")
@workers_option
@click.option("--scheduler", default=None, help="Address of a Dask distributed scheduler.")
@click.option(
    "--tile-size",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Process in square tiles of this side (m), for plots larger than memory.",
)
@click.option(
    "--buffer",
    type=click.FloatRange(min=0),
    default=None,
    help="Margin read around each tile (m), default 10; at least the largest crown radius + 1.",
)
@click.option(
    "--config",
    "config_file",
    default=None,
    type=click.Path(dir_okay=False),
    help="TOML file of settings (any PlotConfig field; example: docs/example-config.toml). "
    "Options given on the command line win over it.",
)
@click.option("--no-figures", is_flag=True, help="Skip figures and the HTML report.")
@click.option("--force", is_flag=True, help="Redo inputs whose outputs are already complete.")
@verbosity_options
@friendly_errors
@click.pass_context
def run(
    ctx: click.Context,
    inputs: tuple[str, ...],
    outdir: str,
    method: str,
    isolate: str,
    seed: int,
    breast_height: float,
    stripe_m: tuple[float, float] | None,
    plot_radius: float | None,
    plot_center: tuple[float, float] | None,
    plot_boundary: str | None,
    dbh_class_width: float | None,
    z0_field: str | None,
    tree_id_field: str | None,
    workers: int,
    scheduler: str | None,
    tile_size: float | None,
    buffer: float | None,
    config_file: str | None,
    no_figures: bool,
    force: bool,
) -> None:
    """Process plot clouds INPUTS (files or folders) into OUTDIR.

    With one input the outputs go straight into OUTDIR; with several, into OUTDIR/<input name>/
    plus merged OUTDIR/trees.csv and OUTDIR/stand.csv. The stand table (stand.csv,
    dbh_classes.csv) is per hectare of the plot: --plot-radius, --plot-boundary, else the
    ground's footprint; a tree without a DBH counts with an imputed diameter (stand.csv's
    basal_area_method says how). A folder's point-cloud files are taken; the *_truth.csv that
    'macif simulate' writes and macif's own outputs are skipped. With --tile-size, each input is
    cut into buffered tiles that the workers process in turn (memory follows the tile, not the
    file); per-tile tables go to OUTDIR/tiles/, the merged outputs and report.html to OUTDIR
    as for an untiled run. An input's folder holds an INCOMPLETE file until
    its run.json, written last, is in place; a rerun redoes such inputs and skips complete ones.
    The exit code is 0 only if every input succeeded (130 after Ctrl-C).
    """
    from ..batch import run_batch
    from ..pipeline import PlotConfig

    if buffer is not None and tile_size is None:
        raise click.BadParameter("--buffer needs --tile-size", param_hint="--buffer")
    settings = load_config(config_file)
    # a config file's setting stands unless its option is given on the command line
    for key, param in _OPTION_OF_SETTING.items():
        if ctx.get_parameter_source(param) is not click.core.ParameterSource.DEFAULT:
            settings[key] = ctx.params[param]
    config = PlotConfig.from_mapping(settings)
    paths, skipped = expand_inputs(inputs)
    if skipped:
        click.echo(
            f"skipping {len(skipped)} file(s) that are not clouds: "
            + ", ".join(p.name for p in skipped)
        )
    if not paths:
        raise click.UsageError("no point-cloud files found in the inputs given")
    prepare_kernels()
    if scheduler:  # a wrong address takes Dask's connect timeout (30 s) to be refused: say so
        click.echo(f"macif: connecting to the Dask scheduler at {scheduler} ...", err=True)
    outcome = run_batch(
        paths,
        outdir,
        config=config,
        workers=workers,
        scheduler=scheduler,
        figures=not no_figures,
        force=force,
        tile_size_m=tile_size,
        buffer_m=buffer,
        echo=click.echo,
        progress_factory=_progress_bar,
    )
    click.echo(outcome.summary_text())
    if not outcome.all_ok:
        sys.exit(EXIT_FAILURE)
