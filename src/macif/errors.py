"""Exception types of macif.

Every error macif raises on purpose derives from :class:`MacifError`, so a caller can catch them
all at once; the input errors also derive from :class:`ValueError`, as scikit-learn's
``InvalidParameterError`` does. Messages are one line: the thing, the problem, the fix.
"""

from __future__ import annotations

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
