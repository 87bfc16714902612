"""Session clocks: real time, or real time sped up by a ``time_scale``.

A session's time is in seconds from its start. With ``time_scale`` 60 a 35-minute
session runs in 35 s of wall time (demos and tests); the science sees session seconds
either way.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

__all__ = ["MAX_TIME_SCALE", "SessionClock", "mmss"]

MAX_TIME_SCALE = 1000.0
"""Fastest allowed clock, x real time."""


def mmss(t: float | None) -> str:
    """Session time in s as ``m:ss`` (``h:mm:ss`` from an hour); "—" for none."""
    if t is None or not math.isfinite(t):
        return "—"
    s = round(t)
    h, rem = divmod(s, 3600)
    mnt, sec = divmod(rem, 60)
    return f"{h}:{mnt:02d}:{sec:02d}" if h else f"{mnt}:{sec:02d}"


class SessionClock:
    """Session seconds from a monotonic wall clock.

    Parameters
    ----------
    time_scale : float
        Session seconds per wall second, in (0, MAX_TIME_SCALE]; 1 is real time.
    t0 : float, s
        Session time at creation (a resumed session continues from its last time).
    monotonic : callable, optional
        Wall clock (default :func:`time.monotonic`); tests inject their own.
    """

    def __init__(
        self,
        time_scale: float = 1.0,
        t0: float = 0.0,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(time_scale) and 0.0 < time_scale <= MAX_TIME_SCALE):
            raise ValueError(
                f"time_scale must satisfy 0 < time_scale <= {MAX_TIME_SCALE:g}, got {time_scale}"
            )
        if not math.isfinite(t0) or t0 < 0.0:
            raise ValueError(f"t0 must be a finite time >= 0 s, got {t0}")
        self.time_scale = float(time_scale)
        self._mono = monotonic
        self._start_wall = monotonic()
        self._t0 = float(t0)

    def now(self) -> float:
        """Session time, s."""
        return self._t0 + (self._mono() - self._start_wall) * self.time_scale

    def wall_until(self, t: float) -> float:
        """Wall seconds until session time ``t`` (0 if it has passed)."""
        return max(0.0, (t - self.now()) / self.time_scale)

    def wall_seconds(self, session_s: float) -> float:
        """A session duration in wall seconds."""
        return session_s / self.time_scale

    async def sleep_until(self, t: float) -> None:
        """Sleep until session time ``t``."""
        delay = self.wall_until(t)
        if delay > 0.0:
            await asyncio.sleep(delay)
