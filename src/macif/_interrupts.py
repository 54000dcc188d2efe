"""Ctrl-C that compiled code turned into an error of its own.

A ``KeyboardInterrupt`` raised in a Python callback of a compiled library can come back as that
library's error, with the interrupt lost: lazrs calls the output file's ``write`` while it
compresses a LAZ, and a Ctrl-C then surfaces as ``LazrsError('Failed to call write')``. A run
that reports each input's failure and goes on (:func:`macif.batch.run_batch`) would list the
input as failed and start the next one. :func:`noticing_interrupts` records every Ctrl-C, so
that such an error is known for what it is (:func:`interrupted`).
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
