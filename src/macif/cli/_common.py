"""Options and error handling shared by the subcommands."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import click

from ..errors import MacifError

F = TypeVar("F", bound=Callable[..., Any])

#: Exit code of a run that failed on bad input or that had failed inputs.
EXIT_FAILURE = 2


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
        except (MacifError, OSError) as exc:
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            click.echo(f"macif: error: {message}", err=True)
            sys.exit(EXIT_FAILURE)

    return wrapper  # type: ignore[return-value]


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


def seed_option(func: F) -> F:
    """``--seed``: the random seed, recorded in every output."""
    return click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")(func)
