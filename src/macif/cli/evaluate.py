"""``macif evaluate``: every method against reference diameters, as in the MACiF paper's Tables 1-2."""

from __future__ import annotations

import sys
import time
from typing import Any

import click

from ..simulate.datasets import KINDS
from ._common import (
    breast_height_option,
    friendly_errors,
    isolate_option,
    outdir_option,
    prepare_kernels,
    seed_option,
    verbosity_options,
    workers_option,
)


def _split(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


@click.command("evaluate")
@click.argument("files", nargs=-1, type=click.Path(dir_okay=False))
@click.option(
    "--reference",
    type=click.Path(dir_okay=False),
    default=None,
    help="CSV of field DBH: a file (or path) column and dbh_m (or dbh_cm); optional note. "
    "Without FILES, every cloud it lists.",
)
@click.option(
    "--simulate",
    "n_simulate",
    type=click.IntRange(min=1),
    default=None,
    help="Also evaluate N synthetic stems per dataset kind (the paper had 18).",
)
@click.option(
    "--kinds",
    default="original,branches",
    show_default=True,
    help=f"Synthetic dataset kinds: {', '.join(KINDS)}.",
)
@click.option(
    "--methods",
    default=None,
    help="Comma-separated section methods (any case; default: every method, MACiF last).",
)
@click.option("--name", default="field", show_default=True, help="Dataset name of the FILES.")
@isolate_option
@seed_option
@breast_height_option
@workers_option
@outdir_option("Write tables (Markdown, CSV) and figures here.")
@click.option("--no-figures", is_flag=True, help="Skip the figures.")
@verbosity_options
@friendly_errors
def evaluate(
    files: tuple[str, ...],
    reference: str | None,
    n_simulate: int | None,
    kinds: str,
    methods: str | None,
    name: str,
    isolate: str,
    seed: int,
    breast_height: float,
    workers: int,
    outdir: str | None,
    no_figures: bool,
) -> None:
    """Fit stems with every method and print error tables against reference DBH.

    Stems come from FILES with a --reference CSV of field DBH, or are simulated with --simulate N
    (the same stems with and without the paper's branches, and other noise kinds).
    """
    from .. import evaluate as ev

    if files and reference is None:
        raise click.UsageError("FILES need a --reference CSV with their field DBH")
    if reference is None and n_simulate is None:
        raise click.UsageError("give FILES with --reference, or --simulate N")
    datasets: dict[str, list[Any]] = {}
    if reference is not None:
        datasets[name] = ev.reference_samples(reference, files=list(files) or None)
    if n_simulate is not None:
        from ..simulate import paper_datasets

        datasets.update(paper_datasets(n_stems=n_simulate, seed=seed, kinds=_split(kinds)))
    method_names = _split(methods) if methods else ev.DEFAULT_METHODS
    total = sum(map(len, datasets.values())) * len(method_names)
    prepare_kernels()
    start = time.perf_counter()
    with click.progressbar(length=total, label="fits", file=sys.stderr) as bar:
        last = [0]

        def progress(done: int, _total: int) -> None:
            bar.update(done - last[0])
            last[0] = done

        result = ev.evaluate_datasets(
            datasets,
            methods=method_names,
            seed=seed,
            isolate=isolate,
            breast_height=breast_height,
            workers=workers,
            progress=progress,
        )
    elapsed = time.perf_counter() - start
    click.echo(ev.markdown_tables(result))
    click.echo(
        f"{total} fits in {elapsed:.1f} s (seed {seed}, macif {result.params['macif_version']})"
    )
    if outdir:
        ev.write_evaluation(result, outdir, figures=not no_figures)
        click.echo(f"tables and figures written to {outdir}/")
