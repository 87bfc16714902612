"""Heart rate from chest-belt R-R pulses: beat rejection, 1-Hz HR, 10-s control samples.

The thesis records R-to-R pulses (Polar T-31), extracts R-R intervals, down-samples the
heart rate to 1 sample/s and smooths it with a 2-s moving average; the controller uses
10-s samples. This module does exactly that, causally and in a streaming form whose
output equals a batch call on the same beats.

Beat rejection rule (the thesis gives none; this is the usual artefact rule of HRV
practice, e.g. the Task Force of the ESC/NASPE 1996 and Malik's 20 % rule):

1. **Range**: an R-R interval outside ``[0.27, 2.0]`` s (HR above 222 or below 30 bpm)
   is rejected.
2. **Jump**: an interval that differs by more than 20 % from the median of the last 7
   in-range intervals (accepted or not, itself included) is rejected. Because the
   reference includes the rejected in-range intervals, an isolated artefact (a missed
   beat doubles one interval, an extra beat halves two) is rejected, while a genuine
   sustained change of rhythm is accepted from its fourth beat, once it holds the median.

Until three in-range intervals have been seen, only the range rule applies.

The instantaneous HR at time ``t`` is ``60 / RR`` of the last accepted beat at or before
``t`` (causal: a beat's interval is known when the beat arrives). It is sampled at every
whole second ``k`` and averaged over samples ``k-1`` and ``k`` (the 2-s moving average).
When the last accepted beat is older than ``max_gap_s`` the sample is missing (NaN): no
value is invented across a dropout. A 10-s sample is the mean of the ten 1-Hz samples
in ``(k-10, k]`` and is missing when fewer than half of them are present.

References
----------
Thesis, section "Heart Rate Measurement System" (chapter "Materials and Methods").
Task Force of the ESC and NASPE, "Heart rate variability: standards of measurement",
Circulation 93 (1996) 1043-1065, doi:10.1161/01.CIR.93.5.1043.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "RR_MAX_S",
    "RR_MIN_S",
    "HeartRateSeries",
    "HeartRateStream",
    "hr_from_beats",
    "hr_from_rr",
    "to_control_samples",
]

RR_MIN_S = 0.27
"""Shortest plausible R-R interval, s (222 bpm)."""
RR_MAX_S = 2.0
"""Longest plausible R-R interval, s (30 bpm)."""

_JUMP = 0.20
_MEDIAN_LEN = 7
_MIN_REF = 3


@dataclass(frozen=True, slots=True)
class HeartRateSeries:
    """1-Hz heart rate with its bookkeeping.

    Attributes
    ----------
    t : ndarray, s
        Whole seconds at which HR is sampled.
    hr : ndarray, bpm
        2-s moving average of the instantaneous HR; NaN where missing.
    n_beats : int
        Beats received.
    n_rejected : int
        Beats whose R-R interval was rejected.
    rejected_range : int
        Of those, rejected by the range rule.
    rejected_jump : int
        Of those, rejected by the 20 % jump rule.
    """

    t: NDArray[np.float64]
    hr: NDArray[np.float64]
    n_beats: int
    n_rejected: int
    rejected_range: int
    rejected_jump: int


@dataclass(slots=True)
class HeartRateStream:
    """Streaming R-R to 1-Hz HR (the state object; see the module docstring for the rules).

    Parameters
    ----------
    t0 : float, s
        Time origin: 1-Hz samples are emitted at ``t0 + 1, t0 + 2, ...``.
    max_gap_s : float, s
        A sample is missing when the last accepted beat is older than this (default 3 s,
        1.5 x the longest plausible R-R interval).

    Examples
    --------
    >>> s = HeartRateStream()
    >>> s.push_rr([0.8] * 10)  # 75 bpm, ten beats ending at t = 8 s
    >>> out = s.advance(8.0)
    >>> out[1].round(1).tolist()
    [75.0, 75.0, 75.0, 75.0, 75.0, 75.0, 75.0, 75.0]
    """

    t0: float = 0.0
    max_gap_s: float = 3.0
    n_beats: int = 0
    rejected_range: int = 0
    rejected_jump: int = 0
    late_beats: int = 0
    _last_beat: float | None = None
    _ref: deque[float] = field(default_factory=lambda: deque(maxlen=_MEDIAN_LEN))
    # accepted beats not yet consumed by the sampler: (time, hr); the one before the
    # next sample time is kept as the current level
    _beats: deque[tuple[float, float]] = field(default_factory=deque)
    _cur_beat_t: float = -math.inf
    _cur_hr: float = math.nan
    _next_k: int = 1
    _prev_sample: float = math.nan

    def __post_init__(self) -> None:
        if not math.isfinite(self.t0):
            raise InvalidInputError(f"t0 must be finite, got {self.t0}")
        check_positive(self.max_gap_s, "max_gap_s", unit="s")

    @property
    def n_rejected(self) -> int:
        """Beats rejected so far."""
        return self.rejected_range + self.rejected_jump

    def push_beats(self, beat_times: ArrayLike) -> None:
        """Add beats by their time stamps (s, increasing, after any beat pushed before).

        The first beat ever pushed only starts the first interval.
        """
        times = as_1d_finite(beat_times, "beat_times")
        if times.size == 0:
            return
        prev = self._last_beat
        if np.any(np.diff(times) <= 0) or (prev is not None and times[0] <= prev):
            raise InvalidInputError("beat_times must be strictly increasing across pushes")
        for bt in times.tolist():
            if prev is not None:
                self._accept_or_reject(bt, bt - prev)
            else:
                self.n_beats += 1
            prev = bt
        self._last_beat = prev

    def push_timed_rr(self, beat_times: ArrayLike, rr_s: ArrayLike) -> None:
        """Add beats with their time stamps (s, increasing) and their own R-R intervals (s).

        This is what a chest belt reports: each beat's interval is the device's measurement,
        not the difference of two time stamps. So a record lost in transport (a beat that
        never arrives) does not join two intervals into one, which would read as half the
        heart rate, and arrival-time jitter does not reach the HR.

        Raises
        ------
        InvalidInputError
            If the arrays differ in length, hold non-finite values, the times do not
            increase (also across pushes) or an interval is not > 0.
        """
        times = as_1d_finite(beat_times, "beat_times")
        rr = as_1d_finite(rr_s, "rr_s")
        if times.size != rr.size:
            raise InvalidInputError(
                f"beat_times and rr_s must have the same length, got {times.size} and {rr.size}"
            )
        if times.size == 0:
            return
        if np.any(rr <= 0):
            raise InvalidInputError("rr_s must be > 0 s")
        prev = self._last_beat
        if np.any(np.diff(times) <= 0) or (prev is not None and times[0] <= prev):
            raise InvalidInputError("beat_times must be strictly increasing across pushes")
        for bt, r in zip(times.tolist(), rr.tolist(), strict=True):
            self._accept_or_reject(bt, r)
        self._last_beat = float(times[-1])

    def push_rr(self, rr_s: ArrayLike) -> None:
        """Add beats by their R-R intervals (s); beat times are accumulated from ``t0``.

        Every interval, valid or not, advances the beat clock (an artefact interval still
        took that long).
        """
        rr = as_1d_finite(rr_s, "rr_s")
        if rr.size == 0:
            return
        if np.any(rr <= 0):
            raise InvalidInputError("rr_s must be > 0 s")
        t = self.t0 if self._last_beat is None else self._last_beat
        for r in rr.tolist():
            t += r
            self._accept_or_reject(t, r)
        self._last_beat = t

    def _accept_or_reject(self, bt: float, rr: float) -> None:
        self.n_beats += 1
        if bt <= self.t0 + self._next_k - 1:
            # the 1-Hz sample for this beat's time was already emitted: the beat still
            # counts for what follows, but the stream now differs from a batch call
            self.late_beats += 1
        if not (RR_MIN_S <= rr <= RR_MAX_S):
            self.rejected_range += 1
            return
        ref = self._ref
        ref.append(rr)  # the candidate counts in its own reference (see the module rules)
        median = float(np.median(ref)) if len(ref) > _MIN_REF else math.nan
        if math.isfinite(median) and abs(rr - median) > _JUMP * median:
            self.rejected_jump += 1
            return
        self._beats.append((bt, 60.0 / rr))

    def advance(self, t_now: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Emit the 1-Hz samples whose time is ``<= t_now``.

        The caller promises that no beat earlier than ``t_now`` will still arrive (with a
        belt, pass the time of the latest beat, or the wall clock less a small latency).
        A beat that breaks the promise is counted in ``late_beats``.

        Returns
        -------
        t : ndarray, s
        hr : ndarray, bpm (NaN where missing)
        """
        if not math.isfinite(t_now):
            raise InvalidInputError(f"t_now must be finite, got {t_now}")
        ts: list[float] = []
        hrs: list[float] = []
        while self.t0 + self._next_k <= t_now:
            tk = self.t0 + self._next_k
            while self._beats and self._beats[0][0] <= tk:
                self._cur_beat_t, self._cur_hr = self._beats.popleft()
            level = self._cur_hr if tk - self._cur_beat_t <= self.max_gap_s else math.nan
            prev = self._prev_sample
            # 2-s moving average: both samples when both exist, else the one that does
            if math.isnan(level):
                value = math.nan
            elif math.isnan(prev):
                value = level
            else:
                value = 0.5 * (level + prev)
            self._prev_sample = level
            ts.append(tk)
            hrs.append(value)
            self._next_k += 1
        return np.asarray(ts, dtype=np.float64), np.asarray(hrs, dtype=np.float64)


def _series(stream: HeartRateStream, t_end: float) -> HeartRateSeries:
    t, hr = stream.advance(t_end)
    return HeartRateSeries(
        t, hr, stream.n_beats, stream.n_rejected, stream.rejected_range, stream.rejected_jump
    )


def hr_from_beats(
    beat_times: ArrayLike, *, t0: float | None = None, t_end: float | None = None
) -> HeartRateSeries:
    """Batch form: beat time stamps (s) to 1-Hz HR.

    Parameters
    ----------
    beat_times : array_like, s
        Strictly increasing.
    t0 : float, s, optional
        Time origin (default: the first beat, floored to a whole second).
    t_end : float, s, optional
        Last time to sample (default: the last beat).
    """
    times = as_1d_finite(beat_times, "beat_times", min_len=2)
    origin = math.floor(times[0]) if t0 is None else t0
    s = HeartRateStream(t0=origin)
    s.push_beats(times)
    return _series(s, float(times[-1]) if t_end is None else t_end)


def hr_from_rr(rr_s: ArrayLike, *, t0: float = 0.0, t_end: float | None = None) -> HeartRateSeries:
    """Batch form: R-R intervals (s), the first one ending at ``t0 + rr_s[0]``, to 1-Hz HR."""
    rr = as_1d_finite(rr_s, "rr_s", min_len=1)
    s = HeartRateStream(t0=t0)
    s.push_rr(rr)
    return _series(s, t0 + float(np.sum(rr)) if t_end is None else t_end)


def to_control_samples(hr_1hz: ArrayLike, *, period: int = 10) -> NDArray[np.float64]:
    """Average 1-Hz HR into control samples of ``period`` seconds (default 10 s).

    Sample ``j`` is the mean of the 1-Hz samples ``j*period .. (j+1)*period - 1`` (a
    trailing partial block is dropped), ignoring missing ones; it is NaN when fewer than
    half are present.

    Parameters
    ----------
    hr_1hz : array_like, bpm
        1-Hz HR, NaN where missing.
    period : int, s
    """
    if not isinstance(period, int) or period < 1:
        raise InvalidInputError(f"period must be a whole number of seconds >= 1, got {period!r}")
    x = np.asarray(hr_1hz, dtype=np.float64)
    if x.ndim != 1:
        raise InvalidInputError(f"hr_1hz must be 1-D, got shape {x.shape}")
    if np.any(np.isinf(x)):
        raise InvalidInputError("hr_1hz must not hold infinities (NaN marks a missing sample)")
    n = x.size // period
    blocks = x[: n * period].reshape(n, period)
    valid = np.sum(~np.isnan(blocks), axis=1)
    sums = np.nansum(blocks, axis=1)
    out = np.full(n, np.nan)
    ok = valid * 2 >= period
    out[ok] = sums[ok] / valid[ok]
    return out
