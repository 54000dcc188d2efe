"""Options and error handling shared by the subcommands: each option shared by several commands
is defined here once.

Option names mean one thing in every command: ``-o/--outdir`` is a folder to write into
(``run``, ``stem``, ``demo``, ``evaluate``), ``-o/--output`` is one file to write (``simulate``).
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from .._interrupts import interrupted, noticing_interrupts
from ..errors import InvalidInputError, MacifError, error_line

F = TypeVar("F", bound=Callable[..., Any])

#: Exit code of a run that failed on bad input or that had failed inputs.
EXIT_FAILURE = 2
#: Exit code after Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_INTERRUPTED = 130


def verbosity_options(func: F) -> F:
    """``-v/--verbose`` and ``-q/--quiet``, mapped to log levels in one place."""

    @click.option("-v", "--verbose", count=True, help="More log output (repeat for debug).")
    @click.option("-q", "--quiet", is_flag=True, help="Only errors.")
    @functools.wraps(func)
    def wrapper(*args: Any, verbose: int, quiet: bool, **kwargs: Any) -> Any:
        level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
        logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
        logging.getLogger("macif").setLevel(level)
        return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def friendly_errors(func: F) -> F:
    """Turn macif's own errors (bad input, missing files) into a one-line message and exit 2."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except Exception as exc:
            if interrupted():  # a Ctrl-C that compiled code turned into its own error
                raise KeyboardInterrupt from exc
            if not isinstance(exc, MacifError | OSError):
                raise
            click.echo(f"macif: error: {error_line(exc)}", err=True)
            sys.exit(EXIT_FAILURE)

    return wrapper  # type: ignore[return-value]


def kernel_cache_is_current() -> bool:
    """Whether numba's cache holds macif's compiled kernels, written after their source: for every
    kernel module (``_*kernel.py``) a cache index (``<module>.<function>-<line>.pyXY.nbi``) in
    its ``__pycache__`` newer than the module. A module edited or upgraded since, or never
    compiled, fails the check. True when that folder cannot be written (numba then caches
    elsewhere and the check cannot tell). Per module, not per function: a function the run's
    warm-up does not use (e.g. a baseline method's) must not make every run say it compiles."""
    import macif

    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    for source in Path(macif.__file__).parent.glob("**/_*kernel.py"):
        cache = source.parent / "__pycache__"
        if not os.access(cache if cache.exists() else source.parent, os.W_OK):
            return True
        written = source.stat().st_mtime
        if not any(i.stat().st_mtime >= written for i in cache.glob(f"{source.stem}.*.{tag}.nbi")):
            return False
    return True


def prepare_kernels() -> None:
    """Compile macif's numba kernels now, with one line that says so, when this install has no
    current compiled copy of them: the first run after installing or upgrading then says why it
    waits instead of sitting at 0 %. Later runs load the cache and print nothing."""
    import time

    if kernel_cache_is_current():
        return
    click.echo("macif: compiling its kernels once after installing (about 20-40 s) ...", err=True)
    start = time.perf_counter()
    from ..batch import warm_up_plot
    from ..pipeline import PlotConfig

    warm_up_plot(PlotConfig())
    click.echo(f"macif: kernels ready in {time.perf_counter() - start:.0f} s", err=True)


def isolate_option(func: F) -> F:
    """``--isolate``: stem isolation before the section fits (``none``: the paper's setting)."""
    from ..isolation import ISOLATE_CHOICES

    return click.option(
        "--isolate",
        type=click.Choice(ISOLATE_CHOICES),
        default="auto",
        show_default=True,
        help="Find the stem among branches before fitting (auto), or fit every point as the "
        "MACiF paper does (none).",
    )(func)


class Interrupted(click.ClickException):
    """Ctrl-C stopped a command: one line (what was done, when the command says) and exit 130."""

    exit_code = EXIT_INTERRUPTED

    def show(self, file: Any = None) -> None:
        click.echo(f"macif: {self.message}", err=True)


def report_usage_errors_and_interrupts(run: Callable[[], Any]) -> Any:
    """Run the command line ``run`` (click, not standalone): a usage error is one line and exit 2,
    Ctrl-C (or SIGTERM) is one line and exit 130, no traceback
    (:func:`macif._interrupts.noticing_interrupts` keeps a Ctrl-C one even when a compiled
    library reports it as an error of its own)."""
    try:
        with noticing_interrupts(sigterm=True):
            value = run()
    except click.exceptions.NoArgsIsHelpError as exc:  # "macif" alone: the help
        exc.show()
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        click.echo(f"macif: error: {exc.format_message()}", err=True)
        sys.exit(EXIT_FAILURE)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.Abort:  # Ctrl-C before a command ran (click has ended the line)
        Interrupted("interrupted").show()
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(value if isinstance(value, int) else 0)


def seed_option(func: F) -> F:
    """``--seed``: the random seed, recorded in every output."""
    return click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")(func)


def breast_height_option(func: F) -> F:
    """``--breast-height``: height of the DBH section."""
    return click.option(
        "--breast-height",
        type=click.FloatRange(min=0, min_open=True),
        default=1.3,
        show_default=True,
        help="Height of the DBH section, metres.",
    )(func)


class StemMethod(click.ParamType):
    """A :data:`macif.stem.STEM_METHODS` name, in any case or alias (``MACiF``, ``hyper-rlts``)."""

    name = "method"

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str:
        from ..stem import STEM_METHODS  # here: "macif --help" need not load the library

        return f"[{'|'.join(STEM_METHODS)}]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        from ..stem import stem_method

        try:
            return stem_method(value)
        except InvalidInputError as exc:
            self.fail(str(exc), param, ctx)


def method_option(func: F) -> F:
    """``--method``: the section method (validated and normalised before any work)."""
    return click.option(
        "--method",
        type=StemMethod(),
        default="macif",
        show_default=True,
        help="MACiF, or a baseline of the paper that fits every section and corrects nothing "
        "(any case; hyper-rlts = hyper_rlts).",
    )(func)


def workers_option(func: F) -> F:
    """``--workers``: local worker processes, one per usable CPU core unless given
    (:func:`macif.parallel.usable_cores`: a batch job's allocation, not the node's cores)."""
    return click.option(
        "--workers",
        type=click.IntRange(min=1),
        default=None,
        callback=_workers,
        help="Local worker processes (default: one per CPU core; results do not depend on it).",
    )(func)


def _workers(_ctx: Any, _param: Any, value: int | None) -> int:
    from ..parallel import usable_cores

    cores = usable_cores()
    if value is not None and value > cores:
        click.echo(
            f"macif: --workers {value} is more than the {cores} CPU cores this process may use: "
            "the run gets no faster and each extra worker takes its own memory",
            err=True,
        )
    return value or cores


def check_writable_folder(path: str | Path, *, named: str | Path | None = None) -> None:
    """Raise ``click.BadParameter`` unless the folder ``path`` exists and is writable or can be
    created: checked before any work, so a run never fails at its end for want of a place.
    The message names ``named`` (the file to go there), default ``path``."""
    existing = Path(path)
    target = existing if named is None else named
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise click.BadParameter(
            f"cannot write to {target}: {existing} is a file, not a folder; choose another path"
        )
    try:  # the permission bits do not tell everything (read-only mounts, root, ACLs): try
        os.rmdir(tempfile.mkdtemp(prefix=".macif-check-", dir=existing))
    except OSError as exc:
        raise click.BadParameter(
            f"cannot write to {target}: {existing} is not writable ({exc.strerror}); "
            "choose another path"
        ) from None


def outdir_option(help_: str, *, required: bool = False) -> Callable[[F], F]:
    """``-o/--outdir``: a folder to write into, checked to be writable before any work."""

    def check(_ctx: click.Context, _param: click.Parameter, value: str | None) -> str | None:
        if value is not None:
            check_writable_folder(value)
        return value

    # no default=None: click 8.3+ takes an explicit None for a default, and a required option
    # with a default is never missing (``macif run PLOT`` without -o then raised a TypeError)
    return click.option(
        "-o",
        "--outdir",
        required=required,
        type=click.Path(file_okay=False),
        callback=check,
        help=help_,
    )


def _check_output_file(_ctx: click.Context, _param: click.Parameter, value: Path) -> Path:
    check_writable_folder(value.parent, named=value)
    return value


#: ``-o/--output``: one file to write, its folder checked to be writable before any work.
output_option = click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    callback=_check_output_file,
    help="Cloud to write (.laz, .las, .ply, ...); the truth goes to <name>_truth.csv beside it.",
)
