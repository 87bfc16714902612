"""The science core's exception hierarchy.

Each error derives from a builtin so that callers who do not know this package can
still catch it (``except ValueError``), while the service catches the precise type.
"""

from __future__ import annotations

__all__ = [
    "DesignError",
    "IdentificationError",
    "InvalidInputError",
    "ScienceError",
]


class ScienceError(Exception):
    """Base class of every error raised by :mod:`cardiopace.science`."""


class InvalidInputError(ScienceError, ValueError):
    """An argument is outside its allowed range, of the wrong shape, or not finite.

    The message names the argument and the allowed range.
    """


class IdentificationError(ScienceError, RuntimeError):
    """A model could not be identified from the data (too short, singular, not exciting)."""


class DesignError(ScienceError, RuntimeError):
    """A controller design failed, timed out, or gave an unacceptable loop."""
