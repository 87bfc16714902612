"""Streaming exercise-rate (cadence) estimation from a 3-axis accelerometer.

The exercise rate (ER) is the frequency of a rhythmic movement (pedal revolutions,
rowing strokes, strides of the instrumented leg) measured by a thigh-mounted 3-axis
accelerometer. The pipeline follows the thesis:

1. low-pass Butterworth of order 8 (second-order sections) and a median filter of order 5
   on each axis (:mod:`cardiopace.science.filters`);
2. the average magnitude difference function (AMDF) ``e(d) = (1/N) Σ |x(i) − x(i − d)|``
   on each axis and on the acceleration vector with the 1-norm, giving four period
   estimates per update;
3. a causal median filter on each channel's period estimates against sub-harmonic spikes;
4. Kalman fusion of the four estimates into one ER.

The AMDF search, the octave-error guards, the rhythm detector and the fusion are written
here by hand: no library implements the thesis's four-channel AMDF fusion (scipy has the
filters, not the pitch tracker; YIN implementations in audio libraries work on one
channel, with the squared difference, at audio rates). Every choice is documented on
:class:`ErEstimator`.

Streaming and batch give identical outputs: every computation after the two filters is
done per *hop* of a fixed number of samples counted from the first sample, with
running sums carried from hop to hop, and the filters carry their state exactly, so how
the samples were chunked does not matter.

Throughput: :func:`estimate_er` handles one hour of 50 Hz 3-axis data in about 1.7 s
(walking band) to 2.5 s (rowing band, longer lags) on one core, numpy-vectorised across
hops; :func:`cardiopace.bench.core_timing.time_estimate_er` times it
(``cardiopace bench-core``).

References
----------
Thesis, section "Exercise Rate Estimation Using the Measurement of TA", subsections
"Universal Algorithm for Exercise Rate Estimation" and "Real-time Estimation of Exercise
Rate". A. de Cheveigné and H. Kawahara, "YIN, a fundamental frequency estimator for
speech and music", J. Acoust. Soc. Am. 111 (2002) 1917-1930 (cumulative-mean
normalisation, absolute threshold, parabolic interpolation). Cheng et al. (2009), cited by
the thesis for the AMDF + Kalman fusion of the four period estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_2d_finite, check_band, check_positive, check_range
from cardiopace.science._er_fusion import ErFusion
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.filters import CausalMedianFilter, SosFilter, butter_lowpass_sos
from cardiopace.science.presets import Exercise, exercise_spec

__all__ = [
    "CHANNELS",
    "ErEstimate",
    "ErEstimator",
    "estimate_er",
]

CHANNELS: tuple[str, str, str, str] = ("x", "y", "z", "vector")
"""Order of the four AMDF channels in :attr:`ErEstimate.periods_s` and ``clarity``."""

_BUTTER_ORDER = 8  # thesis
_MEDIAN_ORDER = 5  # thesis
_CUTOFF_FACTOR = 3.0  # default low-pass cut-off, multiples of the band's top
_PRIME_SAMPLES = 5  # the low-pass starts at the mean of this many first samples
_SPAN_PERIODS = 1.5  # default span N(d) + d at least this many slowest periods 1/lo

_SPAN_MIN_FRACTION = 0.3  # N(d) >= this fraction of the lag
_SPAN_MIN_S = 5.8  # default span at least this (s): docs/decisions/0006-er-estimator.md, "AMDF"
_START_MIN_FRACTION = 0.2  # during start-up a lag is usable once N(d) >= this * d
_LAG_MARGIN = 0.03  # search 3 % beyond the band
_YIN_ABS = 0.1  # dip tolerance: within g * (1 + _YIN_REL) + _YIN_ABS of the deepest
_YIN_REL = 1.0
_HALF_RATIO = 2.0  # T/2 guard: the dip near 2c at least this many times deeper
_HALF_ABS = 0.05  # ... and this much deeper (normalised units)
_SUBMULT_TOL = 0.08  # a candidate dip's lag within ±8 % of D/k, D the deepest dip's lag
_PERIOD_MEDIAN_LEN = 3  # causal median over the current and 2 previous estimates
_RANDOM_WALK = 0.045  # relative random-walk SD of ER per sqrt(second)
_REINIT_S = 0.6  # consensus away from the state this long: re-initialise
_ACTIVITY_ON = 0.3  # lock needs the dip to explain the signal in both window halves
_NOISE_RATIO = math.sqrt(math.pi / 2.0)  # white noise: mean |a - b| = sqrt(2/pi) * sd(a - b)
_ROUNDING_LEVEL = 1e-9  # AMDF scale below this fraction of |x|: a constant channel


@dataclass(frozen=True, slots=True)
class ErEstimate:
    """One output of :class:`ErEstimator`.

    Attributes
    ----------
    t : float, s
        Time of the last sample used, from the first sample (sample ``i`` is at ``i/fs``).
    er_hz : float, Hz
        Fused exercise rate, inside the band when ``locked``; exactly 0.0 otherwise
        (rest, no rhythm, or not yet enough data). Never NaN.
    locked : bool
        True when a rhythmic movement is detected and tracked.
    periods_s : tuple of 4 float, s
        Median-filtered period estimate of each channel (x, y, z, vector: see
        :data:`CHANNELS`), NaN where the channel has no periodic dip.
    clarity : tuple of 4 float
        Depth of each channel's selected AMDF dip, ``1 − ê(T)`` in [0, 1] (1: perfectly
        periodic; near 0: noise), 0.0 where the channel has no dip.
    er_sd_hz : float, Hz
        Kalman posterior standard deviation of ``er_hz`` (0.0 when not locked).
    """

    t: float
    er_hz: float
    locked: bool
    periods_s: tuple[float, float, float, float]
    clarity: tuple[float, float, float, float]
    er_sd_hz: float


class ErEstimator:
    """Streaming exercise-rate estimator (four-channel AMDF + Kalman fusion).

    Parameters
    ----------
    fs : float, Hz
        Accelerometer sampling frequency, > 0 (the thesis's sensor: 50 Hz).
    band : tuple of float, Hz
        ER band ``(lo, hi)`` searched (see :func:`cardiopace.science.presets.exercise_spec`);
        ``0 < lo < hi <= fs / 8``, and ``fs / lo <= 4096`` samples.
    hop_s : float, s
        Time between outputs, ``1/fs <= hop_s <= 1``; rounded to whole samples
        (default 0.2 s: 10 samples at 50 Hz).
    span_s : float or None, s
        Time spanned by the AMDF at each lag, ``N(d) + d`` (see Notes). Default
        ``max(1.5 / lo, 5.8 s)`` (5.8 s for all three preset bands).
    cutoff_hz : float or None, Hz
        Low-pass -3 dB frequency, ``hi < cutoff_hz < 0.49 fs``. Default ``3 · hi``
        (capped at ``0.45 fs``).
    on_threshold, off_threshold : float
        Rhythm detector hysteresis on the vector channel's dip clarity ``1 − ê(T)``: lock
        when it reaches ``on_threshold``, unlock when it stays below ``off_threshold`` for
        ``off_hops`` consecutive hops. ``0 < off_threshold <= on_threshold < 1``.
    off_hops : int
        Hops below ``off_threshold`` before unlocking, >= 1.

    Notes
    -----
    Each axis is low-passed (Butterworth 8 in second-order sections, started in the steady
    state of its first samples; cut-off ``3 · hi``) and median-filtered (5 samples). Every
    hop, the AMDF ``e(d)`` of the three axes and of the 1-norm vector is updated over a
    window of ``N(d) = max(span − d, 0.3 d)`` samples per lag, weighted by a triangle
    that falls from the newest difference to zero at the window's start, from running
    per-hop sums (so each output costs one hop of new differences). The period of each
    channel is the deepest interior dip of ``e(d)`` normalised by its mean, or a dip near
    a submultiple of it within a tolerance (YIN's sub-harmonic rule), or twice it when
    the dip there is much deeper (the T/2 guard), refined by a parabola; no estimate is
    made before the whole lag range is usable. Each channel's period estimates pass a
    causal median of three. The clarity of a dip is ``q = 1 − ê(T)`` with ``ê`` the
    cumulative-mean-normalised AMDF.

    A rhythm is declared when the vector channel's clarity (on a uniform window) reaches
    ``on_threshold`` on two consecutive hops with the dip periodic across both halves of
    its window, and ends after ``off_hops`` hops below ``off_threshold``; otherwise
    ``er_hz`` is 0. The channels with ``q >= 0.1`` are fused by a Kalman filter on ER
    (a random walk of ``0.045 ER`` per square-root second), each a measurement ``1/T`` of
    relative standard deviation ``sqrt(0.002² + (0.025 (1 − q) / q)²)``; measurements far
    from the state vote as clusters, and a cluster with the vector channel in it that
    outweighs the state for 0.6 s re-initialises it. The first estimate needs about
    ``1.24 / lo`` s of data; a cadence change is followed within about ``span``.

    The choices and the measurements behind each are in ``docs/decisions/0006-er-estimator.md``.

    Examples
    --------
    >>> import numpy as np
    >>> est = ErEstimator.for_exercise("cycling")
    >>> t = np.arange(500) / 50.0
    >>> acc = np.stack([np.sin(2 * np.pi * 1.0 * t), 0 * t, 0 * t + 9.8], axis=1)
    >>> out = est.push(acc)
    >>> round(out[-1].er_hz, 2), out[-1].locked
    (1.0, True)

    References
    ----------
    Thesis, section "Exercise Rate Estimation Using the Measurement of TA"; de Cheveigné
    and Kawahara (2002); Cheng et al. (2009).
    """

    def __init__(
        self,
        fs: float = 50.0,
        band: tuple[float, float] = (0.36, 1.4),
        *,
        hop_s: float = 0.2,
        span_s: float | None = None,
        cutoff_hz: float | None = None,
        on_threshold: float = 0.4,
        off_threshold: float = 0.25,
        off_hops: int = 3,
    ) -> None:
        fs = check_positive(fs, "fs", unit="Hz")
        lo, hi = check_band(band)
        if hi > fs / 8:
            raise InvalidInputError(
                f"band must satisfy 0 < lo < hi <= fs/8 = {fs / 8} Hz, got ({lo}, {hi})"
            )
        if fs / lo > 4096:
            raise InvalidInputError(
                f"band lo must be >= fs/4096 = {fs / 4096} Hz (longest period 4096 samples),"
                f" got {lo}"
            )
        hop_s = check_range(hop_s, "hop_s", 1.0 / fs, 1.0, unit="s")
        if span_s is None:
            span_s = max(_SPAN_PERIODS / lo, _SPAN_MIN_S)
        span_s = check_range(span_s, "span_s", 1.0 / lo, 60.0, unit="s")
        if cutoff_hz is None:
            cutoff_hz = min(_CUTOFF_FACTOR * hi, 0.45 * fs)
        cutoff_hz = check_range(cutoff_hz, "cutoff_hz", hi, 0.49 * fs, unit="Hz")
        on = check_range(on_threshold, "on_threshold", 0.0, 1.0, inclusive=False)
        off = check_range(off_threshold, "off_threshold", 0.0, on, inclusive=False)
        if isinstance(off_hops, bool) or not isinstance(off_hops, int) or off_hops < 1:
            raise InvalidInputError(f"off_hops must be an integer >= 1, got {off_hops!r}")

        self.fs = fs
        self.band = (lo, hi)
        self.cutoff_hz = cutoff_hz
        self.span_s = span_s
        self._on = on
        self._off = off
        self._off_hops = off_hops
        self._hop = h = max(1, round(hop_s * fs))
        self._rw = _RANDOM_WALK * math.sqrt(h / fs)
        self._reinit_hops = max(1, round(_REINIT_S * fs / h))
        self._d_lo = max(2, math.floor(fs / (hi * (1.0 + _LAG_MARGIN))))
        self._d_hi = math.ceil(fs * (1.0 + _LAG_MARGIN) / lo)
        self._d_max = self._d_hi + 1
        self._lags = np.arange(1, self._d_max + 1, dtype=np.float64)
        n_d = np.maximum(span_s * fs - self._lags, _SPAN_MIN_FRACTION * self._lags)
        # Window of each lag, in hops; first hop whose differences are all valid at it.
        # N(d) in hops, >= 1: k_full whole hops plus a fraction of the next older hop, so
        # the window shrinks smoothly with the lag (docs/decisions/0006-er-estimator.md, "AMDF").
        w_hops = np.maximum(1.0, n_d / h)
        k_full = np.floor(w_hops + 1e-9)
        self._k_full = k_full.astype(np.int64)
        self._w_frac = np.where(w_hops - k_full > 1e-9, w_hops - k_full, 0.0)
        self._k_lag = self._k_full + (self._w_frac > 0)
        self._k_max = int(self._k_lag.max())
        self._x_keep = self._k_max + math.ceil(self._d_max / h) + 2
        # First hop whose differences are all valid at each lag; hops of valid differences
        # needed at d_max before any estimate.
        self._first_hop = np.ceil(self._lags / h - 1e-9).astype(np.int64)
        self._k_start = max(1, math.ceil(_START_MIN_FRACTION * self._d_max / h - 1e-9))
        self._lo_i = self._d_lo - 1  # array index of the shortest searched lag
        self._hi_i = self._d_hi - 1  # ... and of the longest (d_max is its right neighbour)
        self._k_sub = max(1, self._d_hi // self._d_lo)  # largest ratio of searched lags
        self._lowpass = SosFilter(butter_lowpass_sos(cutoff_hz, fs, _BUTTER_ORDER), 3)
        self._median = CausalMedianFilter(_MEDIAN_ORDER, 3)
        self.reset()

    @classmethod
    def for_exercise(cls, exercise: str | Exercise, fs: float = 50.0) -> ErEstimator:
        """An estimator with the band of a thesis exercise ('walking', 'cycling', 'rowing')."""
        return cls(fs, exercise_spec(exercise).band)

    @property
    def hop_samples(self) -> int:
        """Samples between outputs."""
        return self._hop

    @property
    def lag_range(self) -> tuple[int, int]:
        """Shortest and longest lag searched for the period, samples."""
        return self._d_lo, self._d_hi

    def reset(self) -> None:
        """Forget everything: the next sample is the first."""
        self._lowpass.reset()
        self._median.reset()
        self._prime_buf: NDArray[np.float64] | None = np.empty((0, 3))
        self._pending = np.empty((0, 3))
        self._tail: NDArray[np.float64] | None = None
        self._n_hops = 0
        # Running sums over hops of |x(i) - x(i-d)|, per axis and lag: row j holds the sum
        # over hops 0 .. j-1 (row 0 is zero); the last k_max + 1 rows are kept. _msum is
        # the same with each hop's sum multiplied by its hop index (for the taper).
        self._csum = np.zeros((1, 3, self._d_max))
        self._msum = np.zeros((1, 3, self._d_max))
        # Running sums over hops of x - ref and (x - ref)^2 per axis (rows as _csum; the
        # last _x_keep rows kept), for the rhythm detector's activity check.
        self._ref = np.zeros(3)
        self._xsum = np.zeros((1, 3))
        self._x2sum = np.zeros((1, 3))
        self._period_hist = np.full((_PERIOD_MEDIAN_LEN - 1, 4), np.nan)
        self._fusion = ErFusion(
            self.band, self._on, self._off, self._off_hops, self._rw, self._reinit_hops
        )

    def push(self, samples: ArrayLike) -> list[ErEstimate]:
        """Feed the next samples; return the estimates of every hop completed.

        Parameters
        ----------
        samples : array_like, shape (n, 3), m/s² (any consistent unit)
            Next ``n`` accelerometer samples (x, y, z), finite; ``n`` may be 0.

        Returns
        -------
        list of ErEstimate
            One per completed hop (``hop_samples`` samples), in time order. The first
            call returns nothing until 5 samples have arrived (the low-pass's start).
        """
        arr = as_2d_finite(samples, "samples", ncols=3)
        if arr.shape[0] == 0:
            return []
        if self._prime_buf is not None:
            self._prime_buf = np.concatenate([self._prime_buf, arr], axis=0)
            if self._prime_buf.shape[0] < _PRIME_SAMPLES:
                return []
            self._lowpass.prime(self._prime_buf[:_PRIME_SAMPLES].mean(axis=0))
            arr, self._prime_buf = self._prime_buf, None
        y = self._median.process(self._lowpass.process(arr))
        buf = np.concatenate([self._pending, y], axis=0) if self._pending.size else y
        n_new = buf.shape[0] // self._hop
        self._pending = buf[n_new * self._hop :].copy()
        if n_new == 0:
            return []
        return self._process_hops(buf[: n_new * self._hop], n_new)

    # -- all complete hops of one push, vectorised ------------------------------------------

    def _process_hops(self, x: NDArray[np.float64], n_new: int) -> list[ErEstimate]:
        """The estimates of the ``n_new`` whole hops of filtered samples ``x``."""
        h = self._hop
        j, csum, msum, row_base = self._advance_sums(x, n_new)
        e, ehat, ehat_u, ready, full, beg_hop = self._amdfs(n_new, j, csum, msum, row_base)
        # A channel whose differences are at rounding level (a constant axis: gravity
        # only) has no dips worth the name; its AMDF must exceed 1e-9 of its magnitude.
        level = np.abs(x).reshape(n_new, h, 3).max(axis=1)
        level = np.concatenate([level, level.sum(axis=1, keepdims=True)], axis=1)
        raw_period, clarity, score, c3 = self._pick(e, ehat, ehat_u, ready, level)
        rows = np.arange(n_new)
        act = self._activity(x, n_new, j, beg_hop[rows, c3], c3, csum, row_base)
        # During start-up the window is too short to split (the check is skipped).
        startup = ~full[rows, c3]
        act = np.where(startup, 1.0, act)
        lockable = act >= _ACTIVITY_ON
        periods_s = self._period_median(raw_period) / self.fs
        out: list[ErEstimate] = []
        for k in range(n_new):
            er, sd, locked = self._fusion.update(
                periods_s[k],
                clarity[k],
                float(score[k]),
                lockable=bool(lockable[k]),
                startup=bool(startup[k]),
            )
            out.append(
                ErEstimate(
                    t=float((j[k] + 1) * h - 1) / self.fs,
                    er_hz=er,
                    locked=locked,
                    periods_s=_tuple4(periods_s[k]),
                    clarity=_tuple4(clarity[k]),
                    er_sd_hz=sd,
                )
            )
        return out

    def _advance_sums(
        self, x: NDArray[np.float64], n_new: int
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], int]:
        """Add the hops' ``|x(i) − x(i − d)|`` to the running sums.

        Returns the hops' absolute indices ``j``, the running sums (plain and times the
        hop index) with the new rows, and the absolute hop count of their row 0.
        """
        h, dmax = self._hop, self._d_max
        if self._tail is None:
            self._tail = np.repeat(x[:1], dmax, axis=0)
            self._ref = x[0].copy()
        hist = np.concatenate([self._tail, x], axis=0)
        self._tail = hist[-dmax:].copy()
        # win[n, a, p] = hist[n + p, a]; p = dmax is the current sample, lag = dmax - p.
        win = np.lib.stride_tricks.sliding_window_view(hist, dmax + 1, axis=0)
        diff = np.abs(win[:, :, dmax:] - win[:, :, :dmax])
        hop_sums = diff.reshape(n_new, h, 3, dmax).sum(axis=1)[:, :, ::-1]
        j = self._n_hops + np.arange(n_new)  # absolute hop index
        csum = np.cumsum(np.concatenate([self._csum[-1:], hop_sums], axis=0), axis=0)
        csum = np.concatenate([self._csum[:-1], csum], axis=0)
        msum = np.cumsum(
            np.concatenate([self._msum[-1:], hop_sums * j[:, None, None]], axis=0), axis=0
        )
        msum = np.concatenate([self._msum[:-1], msum], axis=0)
        # csum row r holds hops 0 .. (row_base + r - 1); hop j's window ends at row j + 1.
        row_base = self._n_hops + 1 - self._csum.shape[0]
        self._csum = csum[-(self._k_max + 1) :]
        self._msum = msum[-(self._k_max + 1) :]
        self._n_hops += n_new
        return j, csum, msum, row_base

    def _amdfs(
        self,
        n_new: int,
        j: NDArray[np.int64],
        csum: NDArray[np.float64],
        msum: NDArray[np.float64],
        row_base: int,
    ) -> tuple[
        NDArray[np.float64],
        NDArray[np.float64],
        NDArray[np.float64],
        NDArray[np.bool_],
        NDArray[np.bool_],
        NDArray[np.int64],
    ]:
        """The windowed AMDFs of each hop: ``(e, ehat, ehat_u, ready, full, beg_hop)``.

        ``e`` (hop, channel, lag) is the tapered AMDF and ``ehat`` its cumulative-mean
        normalisation, ``ehat_u`` the vector channel's on the uniform window; ``ready``
        says the whole lag range is usable, ``full`` that a lag's window is complete,
        ``beg_hop`` where it begins.
        """
        h, dmax = self._hop, self._d_max
        # Whole hops of valid differences at each lag (from hop ceil(d / hop) on): the
        # window is all of them during start-up, then k_full hops plus w_frac of the hop
        # before them, weighted by a triangle (below).
        n_valid = j[:, None] + 1 - self._first_hop[None, :]  # (n_new, L), may be <= 0
        full = n_valid >= self._k_lag[None, :]
        last = csum.shape[0] - 1
        beg_hop = np.where(full, j[:, None] + 1 - self._k_full[None, :], self._first_hop[None, :])
        beg_rows = np.clip(beg_hop - row_base, 0, last)[:, None, :]
        old_rows = np.clip(beg_rows - 1, 0, last)
        frac = np.where(full, self._w_frac[None, :], 0.0)[:, None, :]
        end_rows = (j + 1 - row_base)[:, None, None]
        c_end = np.take_along_axis(csum, np.broadcast_to(end_rows, (n_new, 3, dmax)), axis=0)
        c_beg = np.take_along_axis(csum, beg_rows.repeat(3, axis=1), axis=0)
        c_old = np.take_along_axis(csum, old_rows.repeat(3, axis=1), axis=0)
        ready = n_valid[:, -1] >= self._k_start  # the whole lag range is usable
        with np.errstate(invalid="ignore", divide="ignore"):
            # Triangular weights (docs/decisions/0006-er-estimator.md, "AMDF"): hop a hops
            # back from the newest gets K - a - 1/2 (the integral of K - age over the hop),
            # the partial hop w_frac^2 / 2, in total K^2 / 2. The sum of (K - 1/2 - j + m)
            # s_m over hops m uses the running sums of s_m and m s_m. During start-up the
            # same weights, over the valid hops.
            kk = (self._k_full + self._w_frac)[None, :]
            m_end = np.take_along_axis(msum, np.broadcast_to(end_rows, (n_new, 3, dmax)), axis=0)
            m_beg = np.take_along_axis(msum, beg_rows.repeat(3, axis=1), axis=0)
            coef = (kk - 0.5 - j[:, None])[:, None, :]
            total = coef * (c_end - c_beg) + (m_end - m_beg) + 0.5 * frac**2 * (c_beg - c_old)
            nv = np.clip(n_valid, 0, None)
            length = np.where(full, 0.5 * kk**2, nv * (kk - 0.5 * nv)) * h
            length_u = np.where(full, kk, nv) * h
            e3 = total / np.maximum(length, 1.0)[:, None, :]
            e = np.concatenate([e3, e3.sum(axis=1, keepdims=True)], axis=1)  # (n, 4, L)
            ehat = e * self._lags / np.cumsum(e, axis=2)
            # The rhythm detector reads the vector channel's clarity on the same window with
            # uniform weights (docs/decisions/0006-er-estimator.md, "Rhythm detector"): 4/3
            # as many differences averaged.
            u3 = (c_end - c_beg + frac * (c_beg - c_old)) / np.maximum(length_u, 1.0)[:, None, :]
            eu = u3.sum(axis=1)  # (n, L)
            ehat_u = eu * self._lags / np.cumsum(eu, axis=1)
        return e, ehat, ehat_u, ready, full, beg_hop

    def _activity(
        self,
        x: NDArray[np.float64],
        n_new: int,
        j: NDArray[np.int64],
        beg_hop: NDArray[np.int64],
        c3: NDArray[np.int64],
        csum: NDArray[np.float64],
        row_base: int,
    ) -> NDArray[np.float64]:
        """Split-window periodicity of the vector channel at its chosen lag, per hop.

        Also advances the running sums of ``x − ref`` and ``(x − ref)²`` per axis. The
        lag's window (hops ``beg_hop .. j``, at lag ``c3 + 1`` samples) is split into an
        older and a newer half; in each half ``r = sqrt(π/2) e / Σ_axes sqrt(2 min(v_new,
        v_old))``, ``e`` the vector channel's uniform AMDF over the half, ``v_new`` an
        axis's variance over the half and ``v_old`` over the same hops ``round(d / hop)``
        hops earlier (the samples the differences reach back to). Returns ``1 − max r``
        over the halves: about 0 for noise (``r ≈ 1``), near 1 for a periodic signal well
        above the noise (docs/decisions/0006-er-estimator.md, "Rhythm detector").
        """
        h = self._hop
        xr = (x - self._ref).reshape(n_new, h, 3)
        s1 = np.cumsum(np.concatenate([self._xsum[-1:], xr.sum(axis=1)], axis=0), axis=0)
        s2 = np.cumsum(np.concatenate([self._x2sum[-1:], (xr * xr).sum(axis=1)], axis=0), axis=0)
        s1 = np.concatenate([self._xsum[:-1], s1], axis=0)
        s2 = np.concatenate([self._x2sum[:-1], s2], axis=0)
        base = int(j[0]) + 1 - self._xsum.shape[0]  # absolute hop count of row 0
        self._xsum = s1[-self._x_keep :]
        self._x2sum = s2[-self._x_keep :]
        shift = np.rint((c3 + 1) / h).astype(np.int64)
        end = j + 1
        mid = (beg_hop + end + 1) // 2
        last = csum.shape[0] - 1

        def amdf(b: NDArray[np.int64], en: NDArray[np.int64]) -> NDArray[np.float64]:
            lo_r = np.clip(b - row_base, 0, last)
            hi_r = np.clip(en - row_base, 0, last)
            tot = (csum[hi_r, :, c3] - csum[lo_r, :, c3]).sum(axis=1)
            return np.asarray(tot / (np.maximum(en - b, 1) * float(h)))

        def var(b: NDArray[np.int64], en: NDArray[np.int64]) -> NDArray[np.float64]:
            b = np.clip(b, 0, None)
            en = np.clip(en, 0, None)
            cnt = np.maximum(en - b, 1)[:, None] * float(h)
            rb = np.clip(b - base, 0, s1.shape[0] - 1)
            re = np.clip(en - base, 0, s1.shape[0] - 1)
            m1 = (s1[re] - s1[rb]) / cnt
            m2 = (s2[re] - s2[rb]) / cnt
            return np.asarray(np.maximum(m2 - m1 * m1, 0.0) * (en > b)[:, None])

        r = np.zeros(n_new)
        for b, en in ((beg_hop, mid), (mid, end)):
            v_new = var(b, en)
            v_old = var(b - shift, en - shift)
            spread = np.sqrt(2.0 * np.minimum(v_new, v_old)).sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                rr = np.nan_to_num(_NOISE_RATIO * amdf(b, en) / spread, nan=1.0, posinf=1.0)
            r = np.maximum(r, rr)
        return np.asarray(np.nan_to_num(1.0 - r, nan=0.0, neginf=0.0))

    def _pick(
        self,
        e: NDArray[np.float64],
        ehat: NDArray[np.float64],
        ehat_u: NDArray[np.float64],
        ready: NDArray[np.bool_],
        level: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """Period lag (samples, refined) and clarity per hop and channel; NaN / 0 if none.

        Also the rhythm score per hop: the vector channel's clarity at its chosen lag on
        the uniformly weighted AMDF ``ehat_u`` (0 where it has no dip).
        """
        lo_i, hi_i = self._lo_i, self._hi_i
        scale = e.mean(axis=2, keepdims=True)
        alive = scale > _ROUNDING_LEVEL * level[:, :, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            v = e / scale
        mid = v[:, :, lo_i : hi_i + 1]
        is_min = (mid < v[:, :, lo_i - 1 : hi_i]) & (mid <= v[:, :, lo_i + 1 : hi_i + 2])
        is_min &= ready[:, None, None] & alive
        vals = np.where(is_min, mid, np.inf)
        g = vals.min(axis=2, keepdims=True)
        has = np.isfinite(g[:, :, 0])
        lag_row = self._lags[lo_i : hi_i + 1][None, None, :]
        # The deepest dip, at lag D, unless a dip near a submultiple D/k is within the
        # tolerance: then the deepest dip near the smallest such D/k (largest k).
        c = np.argmin(vals, axis=2)  # index into mid
        ratio = (c + lo_i + 1).astype(np.float64)[:, :, None] / lag_row
        thr = g * (1.0 + _YIN_REL) + _YIN_ABS
        for k in range(2, self._k_sub + 1):
            vk = np.where(np.abs(ratio - k) <= _SUBMULT_TOL * k, vals, np.inf)
            ck = np.argmin(vk, axis=2)
            vmin = np.take_along_axis(vk, ck[:, :, None], axis=2)
            c = np.where(vmin[:, :, 0] <= thr[:, :, 0], ck, c)
        # Guard against T/2 (strong 2nd harmonic): a much deeper dip near twice the lag.
        lag = (c + lo_i + 1).astype(np.float64)[:, :, None]
        near2 = (lag_row >= np.floor(1.92 * lag)) & (lag_row <= np.ceil(2.08 * lag))
        vals2 = np.where(near2, vals, np.inf)
        c2 = np.argmin(vals2, axis=2)
        v_c = np.take_along_axis(mid, c[:, :, None], axis=2)[:, :, 0]
        v_2 = np.take_along_axis(vals2, c2[:, :, None], axis=2)[:, :, 0]
        switch = np.isfinite(v_2) & (v_c > _HALF_RATIO * v_2) & (v_c - v_2 > _HALF_ABS)
        c = np.where(switch, c2, c) + lo_i  # index into the full lag axis
        ci = c[:, :, None]
        e0 = np.take_along_axis(e, ci - 1, axis=2)[:, :, 0]
        e1 = np.take_along_axis(e, ci, axis=2)[:, :, 0]
        e2 = np.take_along_axis(e, ci + 1, axis=2)[:, :, 0]
        den = e0 - 2.0 * e1 + e2
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = np.where(den > 0, 0.5 * (e0 - e2) / den, 0.0)
        delta = np.clip(np.nan_to_num(delta), -0.5, 0.5)
        q = np.clip(1.0 - np.take_along_axis(ehat, ci, axis=2)[:, :, 0], 0.0, 1.0)
        period = np.where(has, c + 1 + delta, np.nan)
        clarity = np.where(has, np.nan_to_num(q), 0.0)
        q_u = 1.0 - np.take_along_axis(ehat_u, ci[:, 3, :], axis=1)[:, 0]
        score = np.where(has[:, 3], np.clip(np.nan_to_num(q_u), 0.0, 1.0), 0.0)
        return period, clarity, score, np.asarray(c[:, 3], dtype=np.int64)

    def _period_median(self, raw: NDArray[np.float64]) -> NDArray[np.float64]:
        """Causal median of the current and the two previous estimates of each channel.

        Where one of the three is missing, the current estimate passes through (a median
        of two is their mean, which would blend an old estimate into a new one).
        """
        ext = np.concatenate([self._period_hist, raw], axis=0)
        self._period_hist = ext[-(_PERIOD_MEDIAN_LEN - 1) :].copy()
        w = np.lib.stride_tricks.sliding_window_view(ext, _PERIOD_MEDIAN_LEN, axis=0)
        full = np.isfinite(w).all(axis=2)
        med = np.sort(w, axis=2)[:, :, _PERIOD_MEDIAN_LEN // 2]
        return np.where(full, med, raw)


def _tuple4(a: NDArray[np.float64]) -> tuple[float, float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


def estimate_er(
    acc: ArrayLike,
    fs: float = 50.0,
    band: tuple[float, float] = (0.36, 1.4),
    *,
    hop_s: float = 0.2,
    span_s: float | None = None,
    cutoff_hz: float | None = None,
    on_threshold: float = 0.4,
    off_threshold: float = 0.25,
    off_hops: int = 3,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Estimate the exercise rate of a whole recording (batch form of :class:`ErEstimator`).

    Parameters
    ----------
    acc : array_like, shape (n, 3), m/s²
        Accelerometer samples (x, y, z), finite.
    fs : float, Hz
        Sampling frequency, > 0.
    band : tuple of float, Hz
        ER band ``(lo, hi)``.
    hop_s, span_s, cutoff_hz, on_threshold, off_threshold, off_hops
        As for :class:`ErEstimator`.

    Returns
    -------
    t : ndarray, s
        Time of each output (every ``hop_s``), from the first sample.
    er_hz : ndarray, Hz
        ER at each output, in the band or 0.0 (no rhythm); never NaN.

    References
    ----------
    Thesis, section "Exercise Rate Estimation Using the Measurement of TA".
    """
    arr = as_2d_finite(acc, "acc", ncols=3)
    est = ErEstimator(
        fs,
        band,
        hop_s=hop_s,
        span_s=span_s,
        cutoff_hz=cutoff_hz,
        on_threshold=on_threshold,
        off_threshold=off_threshold,
        off_hops=off_hops,
    )
    outs: list[ErEstimate] = []
    # Chunks of about a minute bound the memory of the difference stage (a few MB); the
    # outputs do not depend on the chunking.
    step = max(1, round(60.0 * est.fs))
    for start in range(0, arr.shape[0], step):
        outs.extend(est.push(arr[start : start + step]))
    t = np.array([o.t for o in outs], dtype=np.float64)
    er = np.array([o.er_hz for o in outs], dtype=np.float64)
    return t, er
