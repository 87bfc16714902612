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
_SPAN_MIN_S = 5.8  # default span at least this (s): see Notes, "AMDF"
_START_MIN_FRACTION = 0.2  # during start-up a lag is usable once N(d) >= this * d
_LAG_MARGIN = 0.03  # search 3 % beyond the band
_YIN_ABS = 0.1  # dip tolerance: within g * (1 + _YIN_REL) + _YIN_ABS of the deepest
_YIN_REL = 1.0
_HALF_RATIO = 2.0  # T/2 guard: the dip near 2c at least this many times deeper
_HALF_ABS = 0.05  # ... and this much deeper (normalised units)
_SUBMULT_TOL = 0.08  # a candidate dip's lag within ±8 % of D/k, D the deepest dip's lag
_PERIOD_MEDIAN_LEN = 3  # causal median over the current and 2 previous estimates
_MIN_CLARITY = 0.1  # channels below this clarity are not measurements
_MEAS_FLOOR = 0.002  # relative measurement SD at clarity 1
_MEAS_SCALE = 0.025  # relative measurement SD scale: SD ~ scale (1 - q) / q
_RANDOM_WALK = 0.045  # relative random-walk SD of ER per sqrt(second)
_GATE = 0.3  # measurements within ±30 % of the state update it
_CLUSTER_TOL = 0.1  # channels within ±10 % vote together
_REINIT_S = 0.6  # consensus away from the state this long: re-initialise
_ACTIVITY_ON = 0.3  # lock needs the dip to explain the signal in both window halves
_LOCK_RUN = 2  # after start-up, lock conditions needed on this many consecutive hops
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
    **Pre-filter.** Butterworth order 8 (thesis) in second-order sections, started in the
    steady state of the mean of the first 5 samples (so neither gravity nor the first
    sample's noise rings through the filter). The thesis gives no cut-off; ``3 · hi``
    keeps the fundamental and the 2nd and 3rd harmonics of the fastest in-band cadence
    (a sharper AMDF dip, so better sub-sample precision) and removes about
    ``1 − 3 hi / (fs / 2)`` of white-noise power (83 % for walking at 50 Hz, 92 % for
    rowing). A lower cut-off rounds the waveform and lengthens the filter's delay (0.4 s
    at 2 Hz already); a higher one lets noise in. Then a causal median of 5 samples
    (thesis), against spikes.

    **AMDF.** Lags ``d = 1 .. d_max`` samples, the period searched in
    ``[fs / (1.03 hi), 1.03 fs / lo]`` (3 % beyond the band so that a cadence at the band
    edge still gives an interior minimum; the result is clipped to the band). At lag ``d``
    the sum runs over the last ``N(d) = max(span − d, 0.3 d)`` samples, so every lag
    looks back over about the same ``span``: a cadence change has left the whole AMDF
    after ``span`` seconds (a fixed N would make the long lags look back ``N + d``), and
    the window still holds a third of a period or more. The thesis's ``N = 10`` samples
    (0.2 s) is less than a period at 50 Hz.

    *Triangular taper.* The mean over the window is weighted, the weight falling
    linearly from the newest difference to zero at the window's start (``N(d)`` ago).
    After a cadence step the AMDF at the new period is dominated by the differences whose
    both samples follow the step, and those are the newest: with uniform weights they had
    to fill about 80 % of the window before the estimate came within 3 %, so a step down
    to the bottom of the rowing band (period 3.7 s, window 1.9 s) took 5.0-5.6 s; with
    the taper the newest half of the window carries 3/4 of the weight. The price is
    noise: the taper averages ``(Σw)² / Σw² = 3/4`` as many differences as a uniform
    window of the same length, which the longer default span below more than repays.
    During start-up (fewer valid differences than the window) the weights are the same,
    over the valid differences only, so the first estimates, with no old cadence to
    flush, average the data nearly uniformly (a triangle over the valid data alone put
    the weight on a few hops and made the first rowing estimates 3 % off at 10 dB).

    *Span.* The default span is ``max(1.5 / lo, 5.8 s)``; for the preset bands 5.8 s
    (it was ``1.5 / lo``: 4.2 s for walking and cycling, 5.6 s for rowing). The 5.8 s is
    bounded on both sides. Below: at 4.2 s the window at the slowest walking period
    (2.8 s) held half a period, and at 0 dB SNR the estimate at 0.36 Hz made late
    excursions beyond 5 % (a third of the walking and cycling starts at the band bottom
    never locked at 5 %); with ``span >= 2 d_max = 2 · 1.03 / 0.36 = 5.7 s`` every lag of
    the walking band averages at least a whole period of differences, so ``e(d)`` does
    not depend on where in the cycle the window starts, and those excursions are gone.
    Above: the 5-s lock requirement at the slowest preset period, rowing's 3.7 s; a step
    down to it needs the new cadence to dominate the window at ``d ≈ 3.7 s``, and on
    20 seeds of the ``er_accuracy`` 20 % steps at 10 dB (240 rowing steps, 20 of them down
    to the band bottom) the steps that missed 5 s, all near the bottom, were one (5.18 s)
    with 5.8 s, two (5.18 s) with 6.0 s and three (up to 5.38 s) with 6.2 s. 5.8 s is
    thus the lower end of what meets both bounds; a longer span is quieter at 0 dB but
    slower after a step, a shorter one would break the walking bound. The bounds leave
    little room: a band whose slowest period is much longer than 3.7 s cannot be
    followed within 5 s after a step down to it by this method.

    The sums are kept as running per-hop partial sums of ``|x(i) − x(i − d)|`` and of the
    same times the hop index (for the linear weights), so each output costs one hop of new
    differences; ``N(d)`` is ``k`` whole hops plus the fraction ``N(d)/hop − k`` of the hop
    before them (weighted in with its share of the triangle), so the window shrinks
    smoothly with the lag. Rounding ``N(d)`` to whole hops made it jump by a hop every 10
    lags: the AMDF then has a step there (one more or one fewer hop of noise averaged
    in), and at 0 dB those steps were picked as spurious local minima at fixed lags (for
    walking at 0.36 Hz, a third of the period estimates more than 5 % off sat on them).
    During start-up (less than ``N(d)`` valid differences) the window is every whole hop
    of valid differences at that lag, with the weights above: a window of exactly the
    valid differences, continuous in ``d``, was tried and not kept, since its first
    estimates at the slowest cadences lean on the low-pass's start-up transient and came
    one hop later at the bottom of the rowing band. The hop-index-weighted sums grow as
    the square of the hop count, so the relative rounding of a window's weighted sum is
    about ``1e-16 (hops so far / hops in the window)²``: 1e-10 after an hour, 1e-7 after a
    day, far below the dips' structure (for recordings of many days, reset the estimator
    now and then). The four channels are the three axes and the vector with the 1-norm,
    whose AMDF is the sum of the three axis AMDFs.

    **Dip choice (YIN, de Cheveigné 2002).** Among the interior local minima of the AMDF
    in the search range, normalised by its mean over lags ``1 .. d_max`` (one scale for
    all lags, so that dips at T, 2T and T/2 compare fairly), the deepest, of value ``g``
    at lag ``D``, is chosen unless a dip near a submultiple ``D/k`` (``k >= 2``, within
    ±8 % of it) is within ``g (1 + 1.0) + 0.1``: then the deepest dip near the smallest
    such ``D/k`` is. The AMDF dips equally at T, 2T, 3T, so the deepest dip would be a
    multiple (a sub-harmonic error) about half the time; the tolerance grows with ``g``
    because the dips' noise does (at 0 dB dips of the same depth differ by ±25 %). Only
    submultiples qualify: YIN's "smallest lag within the tolerance" also took noise
    wiggles a few per cent short of ``D`` (at 0 dB the dip is broad and ragged), which
    biased the period short. The ±8 % is the tolerance of the T/2 guard below: ``D``
    itself is uncertain by a few per cent at 0 dB, and ``D/k`` by as much relatively,
    while the next wrong ratio (``D/k`` vs ``D/(k ± 1)``) is at least 25 % away in the
    searched range (k <= 4). Against the opposite error (T/2 chosen when the
    2nd harmonic is strong): if a local minimum within ±8 % of twice the chosen lag is at
    least twice as deep (and 0.05 deeper), it is taken instead; at the true period the
    dips at T and 2T are about equal, at T/2 the fundamental leaves a residue. The
    minimum is refined by a parabola through the three AMDF samples around it (YIN step
    5). No estimate is made before the whole lag range is usable (``N(d) >= 0.2 d`` at
    ``d_max``): a shorter range would let a spurious dip stand in for a long period.

    **Clarity.** ``q = 1 − ê(T)`` with ``ê`` the cumulative-mean-normalised AMDF
    ``ê(d) = e(d) / ((1/d) Σ_{j≤d} e(j))`` (YIN step 3): white noise gives ``ê ≈ 1`` and
    slow drift (posture, gravity) a rising ``e`` with ``ê >= 1``, so neither looks
    periodic, while a periodic signal gives ``ê(T) ≪ 1``.

    **Causal median.** The thesis's "causal median filter with L = 2": a median of two
    values is their mean and cannot remove a spike, so L is read as the number of *past*
    estimates: the median of the current and the two previous period estimates of each
    channel (a single-hop octave spike is removed; one hop of delay). Until a channel has
    three estimates in a row, its current estimate passes through.

    **Rhythm detector.** The movement is declared rhythmic when the vector channel's
    clarity reaches ``on_threshold`` (0.4), and stays so until it has been below
    ``off_threshold`` (0.25) for ``off_hops`` hops; otherwise ``er_hz`` is 0.0. The
    vector channel pools the three axes: with short windows at long lags a single noisy
    axis can show a chance dip of clarity 0.7 at rest, the vector channel stays below
    0.25 (and reaches about 0.5 at 0 dB SNR with the movement on one axis). The
    detector's clarity is read at the vector channel's chosen lag on the *uniformly*
    weighted window (same span, no taper): detecting a rhythm is a test of periodicity
    against noise, where averaging the most differences matters and a cadence step does
    not, and the taper's 3/4 as many differences let chance dips of low-passed white
    noise at long lags reach 0.42 at rest in the rowing band (0.31-0.37 uniform, as
    before the taper). The clarities reported and used by the fusion are the tapered
    ones.

    *Isolated transients.* At rest, random jerks (0.5-s bumps of 1-3 m/s² on random axes,
    Poisson in time) make chance dips: two similar bumps ``T`` apart cancel at lag ``T``,
    and at long lags, where the window ``N(d)`` is shorter than the lag, a window that
    misses a bump which the windows of shorter lags contain has a noise-only ``e(d)``,
    deep against the cumulative mean. Over gravity plus 0.05 m/s² noise (no drift, no
    rotation) that locked the rowing band for 5-15 % of the outputs at 30-200 jerks per
    10 min, walking and cycling 0-2 %. A new lock (not the hysteresis while locked)
    therefore also needs the dip to be periodicity *across the window*: the window of
    the chosen lag is split into its older and newer half, and in each half the
    vector AMDF at the lag must be small against the signal the differences compare,
    ``r = sqrt(π/2) e / Σ_axes sqrt(2 min(v_new, v_old)) <= 0.7`` (``1 − r >= 0.3``),
    ``v_new`` an axis's variance over the half and ``v_old`` over the same stretch one
    lag earlier (whole hops). White noise gives ``r ≈ 1`` (for independent Gaussian
    samples ``E|a − b| = sqrt(2/π) sd(a − b)``); a quiet half, or one holding one bump
    of a pair, gives ``r >= 1``; a rhythm gives ``r`` well below 1 in both halves. The
    minimum of the two variances makes a bump on one side only not count as signal.
    This alone left 0-1.8 % of these outputs locked (rowing 0.1-1.8 %, walking and
    cycling 0-1.1 %), in episodes of 1-2.5 s, mostly of two same-axis bumps whose
    filtered waveforms, tails included, cancel over both halves for one hop. So after
    start-up a lock also needs both conditions (clarity ``>= on_threshold`` and the
    split-window check) on 2 consecutive hops (0.4 s at the default hop): a rhythm that
    is there stays there, the chance cancellations mostly last one hop; with both, the
    jerks of ``test_random_jerks_at_rest_are_not_a_rhythm`` lock at most 0.99 % of the
    outputs (rowing at 120 and 200 per 10 min; 5.7-15.7 % before), 0-0.6 % elsewhere. The check is
    skipped during start-up (the window is then the few valid hops, and at the slowest
    rowing cadence half of it is a fraction of a period, whose variance is small: it
    cut the 0-dB starts within 5 s from 98.3 % to 95 %); with thirds instead of halves,
    or the check also applied while locked, or the threshold at 0.6, ``er_accuracy`` at
    0 dB got worse (steps within 5 s 97.2 %, 88.9 %, 95.8 % against 98.6 %), so none of
    those was kept. With the check and the 2 hops as they are, ``er_accuracy`` at 10 and
    0 dB is unchanged (the same outputs on its seeds: the starts lock during start-up,
    and the steps are followed while locked).

    **Kalman fusion.** State: ER in Hz, a random walk with standard deviation
    ``0.045 ER`` per square-root second (2 % per 0.2-s hop). Each channel with clarity
    ``q >= 0.1`` is a measurement ``z = 1/T`` (not clipped to the band: clipping each
    measurement before averaging them would censor the errors on one side only and bias
    the fused ER inward at the band edges; only the output is clipped) with standard
    deviation
    ``z · sqrt(0.002² + (0.025 (1 − q) / q)²)``: 0.3 % at q = 0.95, 0.8 % at q = 0.75,
    2 % at q = 0.55, 7 % at q = 0.25 (matched to the observed errors on synthetic data),
    unbounded as q → 0, so an axis without movement does not move the estimate and the
    result does not depend on which axis carries the movement. Measurements within ±30 %
    of the state update it in turn. The others vote as clusters (±10 %) weighted by their
    inverse relative variance; if a cluster away from the state outweighs the
    measurements near it for 0.6 s, the state was wrong (an octave error at lock, or a
    change of cadence beyond 30 %) and is re-initialised at that cluster's weighted mean.

    *The vector channel anchors the state.* The state is initialised (at lock, and on
    re-initialisation) at the weighted mean of the measurements within ±10 % of the
    vector channel's, and a re-initialisation needs the vector channel in the cluster
    that outweighs the state (when the vector channel has a measurement). Its AMDF is
    the sum of the three axis AMDFs, so its noise is averaged over three axes while its
    dip is as deep: at 0 dB 0-2 % of its period estimates are more than 5 % off, against
    5-30 % for the axes at a similar mean clarity (0.6-0.7 against 0.5-0.7). A single
    axis, by contrast, can show a deeper dip at 2T than at T by chance (the window at 2T
    is the shorter one), and the clarity of a dip at a long lag is inflated by the
    cumulative-mean normalisation (0.9 at 2T against 0.7 at T, weight ten times
    larger): such an axis alone used to
    outweigh the other three channels and lock or re-initialise the state at half the
    cadence (the octave errors at 0 dB). The rhythm detector already relies on the
    vector channel, so a lock always has a vector measurement to anchor on.

    **Lock time.** The first estimate needs the whole lag range: about
    ``1.24 / lo`` seconds of data (3.4 s for walking and cycling, 4.6 s for rowing; the
    first output then comes at 4.78 s for rowing). After a cadence change the estimate
    follows within about ``span`` (the AMDF then sees only the new cadence) and, with the
    taper, typically in about half of it. Measured with
    ``cardiopace.sim.bench_core.er_accuracy`` (20 % steps up and down, back to each band
    edge, 15 s per level) on its seeds and on 16 fresh ones: at 10 dB every start and
    every step but one (5.18 s, a step down to the rowing bottom) within 3 % in 5 s
    (median 3.2 s after a step); at 0 dB with a 5 % tolerance, 96-98 % of the starts and
    98.6-99.7 % of the steps within 5 s. The starts that do not lock are almost all rowing at
    0.27 Hz (5 s is 1.35 periods, the window at the period 0.57 of a period): a late
    isolated excursion beyond 5 %. Before the taper and the 5.8-s span: 100 % / 99.3 % at
    10 dB (steps down to the rowing bottom 5.2-5.6 s) and 92 % / 98 % at 0 dB. On a ramp
    the estimate lags the truth by about 2.5 s for walking and 3 s for rowing: a ramp of
    r % per second is read about r · 2.5 % low.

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
        # the window shrinks smoothly with the lag (see Notes, "AMDF").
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
        self._locked = False
        self._below = 0
        self._run = 0
        self._rejects = 0
        self._f = 0.0
        self._p = 0.0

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
            # Triangular weights (Notes, "AMDF"): hop a hops back from the newest gets
            # K - a - 1/2 (the integral of K - age over the hop), the partial hop w_frac^2 / 2,
            # in total K^2 / 2. The sum of (K - 1/2 - j + m) s_m over hops m uses the running
            # sums of s_m and m s_m. During start-up the same weights, over the valid hops.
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
            # uniform weights (Notes, "Rhythm detector"): 4/3 as many differences averaged.
            u3 = (c_end - c_beg + frac * (c_beg - c_old)) / np.maximum(length_u, 1.0)[:, None, :]
            eu = u3.sum(axis=1)  # (n, L)
            ehat_u = eu * self._lags / np.cumsum(eu, axis=1)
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
        periods = self._period_median(raw_period)
        periods_s = periods / self.fs
        out: list[ErEstimate] = []
        for k in range(n_new):
            er, sd, locked = self._fuse(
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
        above the noise (see Notes, "Rhythm detector").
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

    def _fuse(
        self,
        periods_s: NDArray[np.float64],
        clarity: NDArray[np.float64],
        rhythm: float,
        *,
        lockable: bool,
        startup: bool,
    ) -> tuple[float, float, bool]:
        """Rhythm detector with hysteresis and the Kalman fusion: (er, sd, locked).

        ``rhythm`` is the vector channel's clarity on the uniformly weighted AMDF;
        ``lockable`` is False when the split-window check fails (no new lock then).
        """
        lo, hi = self.band
        ok = np.isfinite(periods_s) & (clarity >= _MIN_CLARITY)
        z = 1.0 / periods_s[ok]  # not clipped to the band: see Notes, "Kalman fusion"
        q = clarity[ok]
        rel_var = _MEAS_FLOOR**2 + (_MEAS_SCALE * (1.0 - q) / np.maximum(q, 1e-6)) ** 2
        w = 1.0 / rel_var
        r = z**2 * rel_var
        # Rhythm is judged on the vector channel: it pools the three axes, so a chance dip
        # of one noisy axis does not count as movement.
        score = rhythm if np.isfinite(periods_s[3]) else 0.0

        run = self._run
        self._run = run + 1 if score >= self._on and lockable else 0
        if self._locked:
            if score < self._off:
                self._below += 1
                if self._below >= self._off_hops:
                    self._locked = False
            else:
                self._below = 0
        elif score >= self._on and lockable and (startup or run >= _LOCK_RUN - 1):
            self._locked = True
            self._below = 0
            self._init_state(z, w, r, np.ones(z.size, dtype=bool), anchor=bool(ok[3]))
        if not self._locked:
            return 0.0, 0.0, False

        self._p += (self._rw * self._f) ** 2
        if z.size:
            mine = np.abs(z / self._f - 1.0) <= _GATE
            support = float(np.sum(w[mine]))
            others = ~mine
            other_support = 0.0
            vector_agrees = True
            if others.any():
                cluster = _best_cluster(z, w, others)
                other_support = float(np.sum(w[cluster]))
                # The vector channel, when measured, is z's last entry; see Notes.
                vector_agrees = not ok[3] or bool(cluster[-1])
            if other_support > support and vector_agrees:
                # The channels' consensus disagrees with the state: an octave error of the
                # state, or a change of cadence beyond the gate. Re-initialise if it persists.
                self._rejects += 1
                if self._rejects >= self._reinit_hops:
                    self._init_state(z, w, r, others, anchor=bool(ok[3]))
                    mine[:] = False
            else:
                self._rejects = 0
            for zj, rj in zip(z[mine].tolist(), r[mine].tolist(), strict=True):
                gain = self._p / (self._p + rj)
                self._f += gain * (zj - self._f)
                self._p *= 1.0 - gain
        return float(min(hi, max(lo, self._f))), math.sqrt(self._p), True

    def _init_state(
        self,
        z: NDArray[np.float64],
        w: NDArray[np.float64],
        r: NDArray[np.float64],
        allowed: NDArray[np.bool_],
        *,
        anchor: bool,
    ) -> None:
        """State at the weighted mean of a cluster of measurements among ``allowed``.

        With ``anchor`` (the vector channel is measured: z's last entry, and allowed),
        the cluster is the allowed measurements within ±10 % of the vector channel's;
        otherwise the best-supported cluster (:func:`_best_cluster`).
        """
        self._rejects = 0
        if not allowed.any():
            return
        if anchor and allowed[-1]:
            members = (np.abs(z / z[-1] - 1.0) <= _CLUSTER_TOL) & allowed
        else:
            members = _best_cluster(z, w, allowed)
        self._f = float(np.sum(w[members] * z[members]) / np.sum(w[members]))
        self._p = float(1.0 / np.sum(1.0 / r[members]))


def _best_cluster(
    z: NDArray[np.float64], w: NDArray[np.float64], allowed: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """Members of the best-supported cluster of channel frequencies among ``allowed``.

    Each allowed measurement ``z[j]`` gathers the weights ``w[k]`` of the allowed
    measurements within ±10 % of it; the members around the best-supported one are
    returned as a mask. A channel with an octave error (factor 2 or ½) is outvoted by the
    others unless it carries more of the clarity than they do together.
    """
    near = (np.abs(z[None, :] / z[:, None] - 1.0) <= _CLUSTER_TOL) & allowed[None, :]
    support = np.where(allowed, near.astype(np.float64) @ w, -1.0)
    return np.asarray(near[int(np.argmax(support))], dtype=bool)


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
