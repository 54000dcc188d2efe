"""``macif run``: plot clouds in, tree tables, GIS layer, clouds, figures and a report out."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ._common import EXIT_FAILURE, friendly_errors, seed_option, verbosity_options

#: Suffixes ``macif run`` picks up when given a folder.
CLOUD_SUFFIXES = (".las", ".laz", ".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy")


def expand_inputs(inputs: tuple[str, ...]) -> list[Path]:
    """Files as given, and the point-cloud files inside any folder given (sorted)."""
    paths: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            paths.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in CLOUD_SUFFIXES))
        else:
            paths.append(p)
    return paths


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
    """Settings from a TOML file (top-level keys or a ``[macif]`` table)."""
    if path is None:
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    from ..errors import InvalidInputError

    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InvalidInputError(f"config file {path}: {exc}") from None
    return dict(data.get("macif", data))


@click.command("run")
@click.argument("inputs", nargs=-1, required=True)
@click.option(
    "-o", "--outdir", required=True, type=click.Path(file_okay=False), help="Output folder."
)
@click.option(
    "--method",
    default="macif",
    show_default=True,
    help="Section method: macif, lsq, rht, 3dfin, hyper_rlts.",
)
@seed_option
@click.option("--breast-height", type=float, default=None, help="Breast height (m), default 1.3.")
@click.option("--z0-field", default=None, help="Use this attribute as height above ground.")
@click.option("--tree-id-field", default=None, help="Use this attribute as tree ids.")
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Local worker processes (default: one per CPU core).",
)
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
    help="TOML file with settings (see PlotConfig).",
)
@click.option("--no-figures", is_flag=True, help="Skip figures and the HTML report.")
@click.option("--force", is_flag=True, help="Redo inputs whose outputs are already complete.")
@verbosity_options
@friendly_errors
def run(
    inputs: tuple[str, ...],
    outdir: str,
    method: str,
    seed: int,
    breast_height: float | None,
    z0_field: str | None,
    tree_id_field: str | None,
    workers: int | None,
    scheduler: str | None,
    tile_size: float | None,
    buffer: float | None,
    config_file: str | None,
    no_figures: bool,
    force: bool,
) -> None:
    """Process plot clouds INPUTS (files or folders) into OUTDIR.

    With one input the outputs go straight into OUTDIR; with several, into OUTDIR/<input name>/
    plus merged OUTDIR/trees.csv. With --tile-size, each input is cut into buffered tiles that
    the workers process in turn (memory follows the tile, not the file); per-tile tables go to
    OUTDIR/tiles/. The exit code is 0 only if every input succeeded.
    """
    from ..batch import run_batch
    from ..pipeline import PlotConfig

    settings = load_config(config_file)
    if z0_field:
        settings["height_field"] = z0_field
    if tree_id_field:
        settings["tree_id_field"] = tree_id_field
    settings["method"] = method
    settings["seed"] = seed
    if breast_height is not None:
        settings["breast_height_m"] = breast_height
    config = PlotConfig.from_mapping(settings)
    paths = expand_inputs(inputs)
    if not paths:
        raise click.UsageError("no point-cloud files found in the inputs given")
    if buffer is not None and tile_size is None:
        raise click.BadParameter("--buffer needs --tile-size", param_hint="--buffer")
    outcome = run_batch(
        paths,
        outdir,
        config=config,
        workers=workers or os.cpu_count() or 1,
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
