"""Ctrl-C that compiled code turned into an error of its own, or must not see at all.

A ``KeyboardInterrupt`` raised in a Python callback of a compiled library can come back as that
library's error, with the interrupt lost: lazrs calls the output file's ``write`` while it
compresses a LAZ, and a Ctrl-C then surfaces as ``LazrsError('Failed to call write')``. A run
that reports each input's failure and goes on (:func:`macif.batch.run_batch`) would list the
input as failed and start the next one. :func:`noticing_interrupts` records every Ctrl-C, so
that such an error is known for what it is (:func:`interrupted`).

scipy's ``cKDTree.query`` with ``workers > 1`` runs its threads from Python and joins them
there: a Ctrl-C that interrupts the join frees the query's arrays while its threads still
write them, and the process dies of a segmentation fault (SIGTERM sent 2.1-2.6 s into
``macif run`` on the TLS benchmark plot, during the stem detection: 7 of 106 runs).
:func:`interrupts_deferred` holds a Ctrl-C back until such a call has returned.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

_noticed = threading.Event()


def _record_then_interrupt(signum: int, frame: FrameType | None) -> None:
    _noticed.set()
    raise KeyboardInterrupt  # as Python's default SIGINT handler does


@contextlib.contextmanager
def noticing_interrupts(*, sigterm: bool = False) -> Iterator[None]:
    """Record every Ctrl-C (SIGINT) while the block runs; it still raises ``KeyboardInterrupt``
    as usual. Only in the main thread and over Python's default handler: a SIGINT that the
    process ignores (e.g. a background job of a script) or handles its own way stays so.
    Nested blocks share the outermost one's record, which starts clear.

    With ``sigterm``, a SIGTERM over its default action (the process ends at once) is taken as
    a Ctrl-C too: what the command line does, so that a batch system's stop (a job's time
    limit) ends a run the way Ctrl-C does, its workers stopped and the input being written
    marked incomplete.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    ours = [signal.SIGINT] if signal.getsignal(signal.SIGINT) is signal.default_int_handler else []
    if sigterm and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        ours.append(signal.SIGTERM)
    if not ours:
        yield
        return
    _noticed.clear()
    previous = {signum: signal.signal(signum, _record_then_interrupt) for signum in ours}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def interrupted() -> bool:
    """Whether a Ctrl-C came during the current (or last) :func:`noticing_interrupts` block."""
    return _noticed.is_set()


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs, then act on them as the handlers in
    place would have (e.g. raise ``KeyboardInterrupt``): for a compiled call whose own threads
    keep using its arrays after an interrupted wait (see the module's docstring). Only Python
    handlers are held back, in the main thread: a signal left to its default action (SIGTERM
    ends the process) or ignored stays so.

    >>> calls = []
    >>> previous = signal.signal(signal.SIGINT, lambda signum, frame: calls.append(signum))
    >>> with interrupts_deferred():
    ...     signal.raise_signal(signal.SIGINT)  # held back
    ...     during = list(calls)
    >>> during, calls == [signal.SIGINT]
    ([], True)
    >>> _ = signal.signal(signal.SIGINT, previous)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[tuple[int, FrameType | None]] = []
    handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    handlers = {signum: h for signum, h in handlers.items() if callable(h)}
    for signum in handlers:
        signal.signal(signum, lambda got, frame: held.append((got, frame)))
    try:
        yield
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        for signum, frame in held[:1]:  # one is enough: the first raises
            handlers[signum](signum, frame)  # type: ignore[operator]
