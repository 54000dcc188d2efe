"""Exception types of macif.

Every error macif raises on purpose derives from :class:`MacifError`, so a caller can catch them
all at once; the input errors also derive from :class:`ValueError`, as scikit-learn's
``InvalidParameterError`` does. Messages are one line: the thing, the problem, the fix.
"""

from __future__ import annotations

import errno

__all__ = [
    "InvalidInputError",
    "MacifError",
    "MissingDependencyError",
    "NoTreesFoundError",
    "UnsupportedFormatError",
]


class MacifError(Exception):
    """Root of every error raised on purpose by macif."""


class InvalidInputError(MacifError, ValueError):
    """Input data or a parameter is unusable (wrong shape, NaN, empty, corrupt, out of range)."""


class UnsupportedFormatError(InvalidInputError):
    """A file's format (extension or content) is not one macif can read or write."""


class NoTreesFoundError(MacifError):
    """A plot was processed but no stem could be detected; the message says what was measured."""


class MissingDependencyError(MacifError, ImportError):
    """An optional dependency is needed; the message gives the ``pip install`` command."""


#: A full disk or quota: what a write on a full output device raises.
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def error_line(exc: BaseException) -> str:
    """The one-line message of ``exc``: its first line (its type's name when it has none), and
    for a full disk or quota (``ENOSPC``, ``EDQUOT``) what that means and what to do, where the
    write gives only ``[Errno 28] No space left on device``."""
    if isinstance(exc, OSError) and exc.errno in _DISK_FULL:
        where = f" ({exc.filename})" if exc.filename else ""
        return (
            f"no space left on the output folder's device{where}; free some space, or write "
            "the outputs to another folder (-o)"
        )
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__
