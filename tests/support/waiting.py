"""Waiting in tests: poll a condition until it holds, or fail naming what was awaited.

:func:`wait_until` blocks the calling thread; :func:`until` is its twin for a coroutine
(it sleeps with ``asyncio.sleep``, so the event loop runs meanwhile). Both return the
condition's first true value, and raise ``AssertionError("timed out after 10 s waiting for
<what>")`` when it stays false for ``timeout`` s.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TypeVar

__all__ = ["until", "wait_until"]

T = TypeVar("T")


def wait_until(
    predicate: Callable[[], T], timeout: float, what: str, *, interval: float = 0.02
) -> T:
    """Call ``predicate`` every ``interval`` s until it returns a true value.

    Parameters
    ----------
    predicate : callable
        The condition, called with no arguments.
    timeout : float
        How long to wait, in s of the monotonic clock.
    what : str
        What is awaited, for the failure message ("two ticks").
    interval : float
        The pause between two calls, in s.

    Returns
    -------
    The first true value of ``predicate``.

    Raises
    ------
    AssertionError
        ``predicate`` was still false after ``timeout`` s.
    """
    deadline = time.monotonic() + timeout
    while True:
        got = predicate()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(_timed_out(timeout, what))
        time.sleep(interval)


async def until(
    predicate: Callable[[], T], timeout: float, what: str, *, interval: float = 0.02
) -> T:
    """:func:`wait_until` in a coroutine: ``asyncio.sleep`` between the calls."""
    deadline = time.monotonic() + timeout
    while True:
        got = predicate()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(_timed_out(timeout, what))
        await asyncio.sleep(interval)


def _timed_out(timeout: float, what: str) -> str:
    """The failure message."""
    return f"timed out after {timeout:g} s waiting for {what}"
