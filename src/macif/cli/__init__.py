"""The ``macif`` command: a thin layer that parses, calls the library, writes and exits.

Each subcommand lives in its own module of this package and is loaded only when it is run, so
``macif --help`` and ``macif stem`` start fast.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import sys
from typing import Any

import click

from .._version import __version__

# subcommand -> (module, function name, one-line help)
_COMMANDS: dict[str, tuple[str, str, str]] = {
    "stem": ("stem", "stem", "Measure one stem: DBH and the stem profile."),
    "run": ("run", "run", "Process plot clouds into a tree table, GIS layer, clouds and a report."),
    "demo": ("demo", "demo", "Run the whole job on an embedded synthetic plot with known truth."),
    "simulate": ("simulate", "simulate", "Write synthetic stems or plots with known truth."),
    "evaluate": ("evaluate", "evaluate", "Compare every method against reference diameters."),
    "compare": ("compare", "compare", "Match a run's trees to a reference tree list: detection, DBH, height errors."),
}


class _LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(_COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in _COMMANDS:
            return None
        module, function, _ = _COMMANDS[cmd_name]
        command: click.Command = getattr(importlib.import_module(f"{__name__}.{module}"), function)
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, help_) for name, (_, _, help_) in _COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx: click.Context) -> Any:
        from ._common import Interrupted

        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:  # before click turns it into "Aborted!"
            raise Interrupted(str(exc) or "interrupted") from None

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        from ._common import report_usage_errors_and_interrupts

        return report_usage_errors_and_interrupts(
            lambda: super(_LazyGroup, self).main(*args, standalone_mode=False, **kwargs)
        )


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="macif")
def cli() -> None:
    """macif: tree stem diameters (DBH) and stem profiles from noisy point clouds."""


def main(argv: list[str] | None = None) -> Any:
    """Entry point of the ``macif`` console script."""
    try:
        return cli.main(args=argv, prog_name="macif")
    finally:  # the command has ended, its outputs complete: a Ctrl-C during teardown changes
        # nothing, and would only print a traceback from an exit handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)


#: Thread settings of the BLAS libraries that numpy and scipy load (OpenBLAS; MKL in some builds).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Give this process's BLAS one thread, where the environment does not set it (call before
    numpy loads).

    The command's own BLAS calls are small (3 x 3 solves, SVDs of thin matrices), too small for
    a BLAS pool to share; such a pool only costs its start and its spin-waiting: numpy's and
    scipy's OpenBLAS took 0.3 s of CPU to import on the development machine, against 0.1 s with
    one thread, and a 30 m TLS plot's run 0.4 s less CPU in all (alternating runs, identical
    outputs). macif parallelises over trees and tiles instead (``--workers``, whose processes
    get one thread per library: :mod:`macif.parallel`).
    """
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def console_main() -> None:
    """Entry point of the ``macif`` console script: :func:`main` in a process with one BLAS
    thread (:func:`one_blas_thread`) whose threads share one malloc arena
    (:func:`macif.parallel.share_one_malloc_arena`), which then ends at once.

    The command's outputs are complete and closed by then (written under temporary names and
    renamed), its workers shut down; tearing the interpreter down module by module (numba,
    scipy, matplotlib) would add 0.2-0.3 s to every run for nothing. An unexpected exception
    still ends the normal way, with its traceback.
    """
    one_blas_thread()  # before numpy loads
    from ..parallel import share_one_malloc_arena

    share_one_malloc_arena()  # before any thread: see its docstring
    try:
        main()
        code: int | str | None = 0
    except SystemExit as exc:
        code = exc.code
    if isinstance(code, str):  # as Python does for sys.exit("message")
        print(code, file=sys.stderr)
        code = 1
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # closed, or a broken pipe: nothing to do
            stream.flush()
    os._exit(code or 0)
