"""Synthetic respiratory-belt waveform with a known breathing rate.

A piezo belt around the lower chest (the thesis's MLT1132) gives a voltage that follows the
change of chest circumference: a rise during inhalation, a slower fall during exhalation,
breath-to-breath changes of depth and timing, sensor noise and a slow baseline wander (belt
slip, posture, temperature). This module synthesises such a waveform from a breathing-rate
trajectory in breaths/min, so that the estimator in :mod:`cardiopace.science.respiration`
can be tested against a known truth.

Model
-----
1. **Phase.** The nominal phase in cycles is the integral of the instantaneous rate,
   ``phi(t) = phi0 + integral_0^t rate(s) / 60 ds`` (trapezoidal rule), with a random start
   ``phi0`` in ``[0, 1)``. Steps and ramps of the rate therefore give a continuous phase.
2. **Timing variability.** Each breath boundary (integer phase ``k``) is displaced by an
   independent offset ``u_k ~ N(0, period_cv / sqrt(2))`` cycles (clipped to +-0.3), and
   the phase between boundaries is warped piecewise linearly. A breath's period then varies
   with coefficient of variation ``period_cv``, but the offsets do not accumulate: the
   number of breaths in any window follows the nominal trajectory to within one offset, so
   the trajectory *is* the true mean rate (a random walk of periods would make the "true
   rate" of a window a random quantity of its own).
3. **Shape.** Within a breath (fractional phase ``p``) the belt rises as a half raised
   cosine during the first ``inhale_fraction`` of the breath and falls as a half raised
   cosine during the rest, plus ``harmonic2 * sin(4 pi p)``. The shape is 0 at both ends,
   so scaling each breath by its own depth keeps the waveform continuous.
4. **Depth variability.** Each breath is scaled by ``1 + amplitude_cv * N(0, 1)``, clipped
   to ``[0.2, 2]``.
5. **Baseline drift.** A sum of four sinusoids with frequencies drawn uniformly in
   ``drift_band_hz`` (default 0.003-0.04 Hz, below the estimator's 0.08 Hz band edge) and
   random phases and weights, scaled so that its standard deviation is ``drift_ratio``
   times that of the breathing component.
6. **Noise.** White Gaussian noise at ``snr_db`` relative to the power of the breathing
   component (over the whole record and the full 0 to fs/2 band; after the estimator's
   0.08-1.0 Hz band-pass the in-band SNR is higher by about ``10 log10(fs / 2)`` dB).

References
----------
Thesis, section "Respiratory Rate Measurement" and equipment "Respiratory Belt MLT1130"
(chapter "Materials and Methods").
Benchetrit, "Breathing pattern in humans: diversity and individuality", Respiration
Physiology 122 (2000) 123-129, doi:10.1016/S0034-5687(00)00154-7 (inspiratory fraction of
about 0.4, breath-to-breath variability of depth and timing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive, check_range
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "BeltWaveform",
    "belt_waveform",
    "rate_profile",
]

_RATE_MIN_BPM = 1.0
_RATE_MAX_BPM = 120.0
_MAX_OFFSET_CYCLES = 0.3
_N_DRIFT_TONES = 4


@dataclass(frozen=True, slots=True)
class BeltWaveform:
    """A synthetic belt record and its ground truth.

    Attributes
    ----------
    t : ndarray, s
        Sample times ``n / fs``.
    signal : ndarray, belt units (e.g. V)
        What the belt would give: breathing + drift + noise + offset.
    rate_bpm : ndarray, breaths/min
        The true (nominal) breathing rate at each sample.
    breathing : ndarray, belt units
        The breathing component alone.
    drift : ndarray, belt units
        The baseline drift alone.
    noise : ndarray, belt units
        The white noise alone.
    onsets_s : ndarray, s
        Start of each breath (end of expiration) inside the record, linearly interpolated
        between samples.
    fs : float, Hz
        Sample rate.
    """

    t: NDArray[np.float64]
    signal: NDArray[np.float64]
    rate_bpm: NDArray[np.float64]
    breathing: NDArray[np.float64]
    drift: NDArray[np.float64]
    noise: NDArray[np.float64]
    onsets_s: NDArray[np.float64]
    fs: float


def rate_profile(
    knots: Sequence[tuple[float, float]],
    duration_s: float,
    fs: float = 25.0,
    *,
    hold: bool = False,
) -> NDArray[np.float64]:
    """Breathing-rate trajectory sampled at ``fs``: constant, steps or ramps.

    Parameters
    ----------
    knots : sequence of (float, float), (s, breaths/min)
        ``(time, rate)`` pairs with strictly increasing times. Before the first knot the
        first rate holds, after the last knot the last rate holds.
    duration_s : float, s
        Length of the record; ``round(duration_s * fs)`` samples.
    fs : float, Hz
        Sample rate (default 25 Hz).
    hold : bool
        If False (default) the rate is linear between knots (ramps); if True each knot's
        rate holds until the next knot (steps at the knot times).

    Returns
    -------
    ndarray, breaths/min
        One rate per sample, at times ``n / fs``.

    Examples
    --------
    >>> r = rate_profile([(0.0, 12.0), (60.0, 20.0)], 120.0, fs=1.0, hold=True)
    >>> float(r[59]), float(r[60])
    (12.0, 20.0)
    """
    fs = check_positive(fs, "fs", unit="Hz")
    duration_s = check_positive(duration_s, "duration_s", unit="s")
    if len(knots) == 0:
        raise InvalidInputError("knots must hold at least one (time, rate) pair, got none")
    try:
        arr = np.asarray(knots, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"knots must be (time, rate) pairs, got {knots!r}") from exc
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InvalidInputError(f"knots must be (time, rate) pairs, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError("knots must be finite")
    times, rates = arr[:, 0], arr[:, 1]
    if np.any(np.diff(times) <= 0):
        raise InvalidInputError("knots times must be strictly increasing")
    for r in rates:
        check_range(r, "knot rate", _RATE_MIN_BPM, _RATE_MAX_BPM, unit="breaths/min")
    n = round(duration_s * fs)
    if n < 1:
        raise InvalidInputError(f"duration_s * fs must give at least 1 sample, got {n}")
    t = np.arange(n, dtype=np.float64) / fs
    if hold:
        idx = np.searchsorted(times, t, side="right") - 1
        return np.asarray(rates[np.clip(idx, 0, rates.size - 1)], dtype=np.float64)
    return np.asarray(np.interp(t, times, rates), dtype=np.float64)


def _breath_shape(p: NDArray[np.float64], inhale: float, h2: float) -> NDArray[np.float64]:
    """Belt excursion over one breath, 0 at both ends and 1 at the end of inhalation."""
    rise = 0.5 * (1.0 - np.cos(np.pi * p / inhale))
    fall = 0.5 * (1.0 + np.cos(np.pi * (p - inhale) / (1.0 - inhale)))
    out: NDArray[np.float64] = np.where(p < inhale, rise, fall) + h2 * np.sin(4.0 * np.pi * p)
    return out


def belt_waveform(
    rate_bpm: ArrayLike,
    fs: float = 25.0,
    *,
    rng: np.random.Generator | int = 0,
    amplitude: float = 1.0,
    inhale_fraction: float = 0.4,
    harmonic2: float = 0.1,
    amplitude_cv: float = 0.15,
    period_cv: float = 0.08,
    snr_db: float | None = 10.0,
    drift_ratio: float = 1.0,
    drift_band_hz: tuple[float, float] = (0.003, 0.04),
    offset: float = 0.0,
) -> BeltWaveform:
    """Synthesise a respiratory-belt waveform that follows a breathing-rate trajectory.

    See the module docstring for the model.

    Parameters
    ----------
    rate_bpm : array_like, breaths/min
        True breathing rate at each sample (e.g. from :func:`rate_profile`), each in
        ``[1, 120]``. Its length sets the record length.
    fs : float, Hz
        Sample rate (default 25 Hz).
    rng : numpy.random.Generator or int
        Random source, or a seed for ``numpy.random.default_rng`` (default 0).
    amplitude : float, belt units
        Peak-to-peak excursion of a breath of mean depth (default 1), > 0.
    inhale_fraction : float
        Fraction of a breath spent inhaling, in ``[0.2, 0.8]`` (default 0.4).
    harmonic2 : float
        Relative amplitude of the added second harmonic, in ``[0, 0.5]`` (default 0.1).
    amplitude_cv : float
        Breath-to-breath coefficient of variation of depth, in ``[0, 0.5]`` (default 0.15).
    period_cv : float
        Breath-to-breath coefficient of variation of period, in ``[0, 0.3]`` (default 0.08).
    snr_db : float or None, dB
        Breathing power over white-noise power, in ``[-20, 100]``; None for no noise
        (default 10 dB).
    drift_ratio : float
        Standard deviation of the baseline drift over that of the breathing component, in
        ``[0, 10]`` (default 1: drift as large as the breathing).
    drift_band_hz : (float, float), Hz
        Frequency range of the drift's sinusoids, ``0 < lo < hi`` (default 0.003-0.04 Hz).
    offset : float, belt units
        Constant added to the signal (default 0).

    Returns
    -------
    BeltWaveform
        The signal and its components, the true rate and the breath onsets.

    References
    ----------
    Thesis, section "Respiratory Rate Measurement".

    Examples
    --------
    >>> w = belt_waveform(rate_profile([(0.0, 15.0)], 60.0), rng=1)
    >>> w.signal.shape, round(float(w.rate_bpm[0]), 1)
    ((1500,), 15.0)
    """
    prm = _check_belt(
        rate_bpm,
        fs,
        amplitude=amplitude,
        inhale_fraction=inhale_fraction,
        harmonic2=harmonic2,
        amplitude_cv=amplitude_cv,
        period_cv=period_cv,
        snr_db=snr_db,
        drift_ratio=drift_ratio,
        drift_band_hz=drift_band_hz,
        offset=offset,
    )
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    return _synthesise(prm, gen)


@dataclass(frozen=True, slots=True)
class _BeltParams:
    """The checked parameters of :func:`belt_waveform`."""

    rate: NDArray[np.float64]
    fs: float
    amplitude: float
    inhale: float
    h2: float
    amp_cv: float
    per_cv: float
    snr_db: float | None
    drift_ratio: float
    drift_band: tuple[float, float]
    offset: float


def _check_belt(
    rate_bpm: ArrayLike,
    fs: float,
    *,
    amplitude: float,
    inhale_fraction: float,
    harmonic2: float,
    amplitude_cv: float,
    period_cv: float,
    snr_db: float | None,
    drift_ratio: float,
    drift_band_hz: tuple[float, float],
    offset: float,
) -> _BeltParams:
    """Check :func:`belt_waveform`'s arguments; raise InvalidInputError on a bad one."""
    fs = check_positive(fs, "fs", unit="Hz")
    rate = as_1d_finite(rate_bpm, "rate_bpm", min_len=1)
    if np.any(rate < _RATE_MIN_BPM) or np.any(rate > _RATE_MAX_BPM):
        bad = rate[(rate < _RATE_MIN_BPM) | (rate > _RATE_MAX_BPM)][0]
        raise InvalidInputError(
            f"rate_bpm must satisfy {_RATE_MIN_BPM} <= rate_bpm <= {_RATE_MAX_BPM} "
            f"breaths/min, got {bad}"
        )
    amplitude = check_positive(amplitude, "amplitude")
    inhale = check_range(inhale_fraction, "inhale_fraction", 0.2, 0.8)
    h2 = check_range(harmonic2, "harmonic2", 0.0, 0.5)
    amp_cv = check_range(amplitude_cv, "amplitude_cv", 0.0, 0.5)
    per_cv = check_range(period_cv, "period_cv", 0.0, 0.3)
    if snr_db is not None:
        snr_db = check_range(snr_db, "snr_db", -20.0, 100.0, unit="dB")
    drift_ratio = check_range(drift_ratio, "drift_ratio", 0.0, 10.0)
    try:
        d_lo, d_hi = float(drift_band_hz[0]), float(drift_band_hz[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise InvalidInputError(
            f"drift_band_hz must be a pair (lo, hi), got {drift_band_hz!r}"
        ) from exc
    if not (math.isfinite(d_lo) and math.isfinite(d_hi) and 0.0 < d_lo < d_hi < fs / 2):
        raise InvalidInputError(
            f"drift_band_hz must satisfy 0 < lo < hi < fs/2 = {fs / 2} Hz, got ({d_lo}, {d_hi})"
        )
    if not math.isfinite(float(offset)):
        raise InvalidInputError(f"offset must be finite, got {offset}")
    return _BeltParams(
        rate, fs, amplitude, inhale, h2, amp_cv, per_cv, snr_db, drift_ratio, (d_lo, d_hi), offset
    )


def _warped_phase(
    rate: NDArray[np.float64], fs: float, per_cv: float, gen: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Warped phase ``psi`` in cycles, its breath index ``k`` and the phase ``p`` in it."""
    n = rate.size
    # nominal phase in cycles: trapezoidal integral of the instantaneous rate
    f_hz = rate / 60.0
    phi = np.empty(n, dtype=np.float64)
    phi[0] = gen.uniform(0.0, 1.0)
    phi[1:] = phi[0] + np.cumsum(0.5 * (f_hz[1:] + f_hz[:-1])) / fs

    # boundary offsets at integer nominal phases; piecewise-linear warp between them
    k_max = math.ceil(phi[-1]) + 1
    knots = np.arange(0, k_max + 1, dtype=np.float64)
    u = np.clip(
        gen.normal(0.0, per_cv / math.sqrt(2.0), knots.size),
        -_MAX_OFFSET_CYCLES,
        _MAX_OFFSET_CYCLES,
    )
    psi = phi + np.interp(phi, knots, u)
    # the warp's slope is 1 + (u[k+1] - u[k]) >= 0.4, so psi is increasing
    psi = psi - math.floor(float(psi.min()))  # breath indices start at 0
    k = np.floor(psi).astype(np.int64)
    return psi, k, psi - k


def _drift(
    t: NDArray[np.float64], breath_std: float, prm: _BeltParams, gen: np.random.Generator
) -> NDArray[np.float64]:
    """Baseline drift: a few sinusoids in the drift band, scaled to ``drift_ratio``."""
    d_lo, d_hi = prm.drift_band
    freqs = gen.uniform(d_lo, d_hi, _N_DRIFT_TONES)
    phases = gen.uniform(0.0, 2.0 * math.pi, _N_DRIFT_TONES)
    weights = gen.uniform(0.5, 1.0, _N_DRIFT_TONES)
    drift = (weights[None, :] * np.sin(2.0 * math.pi * t[:, None] * freqs + phases)).sum(axis=1)
    d_std = float(np.std(drift))
    out: NDArray[np.float64] = (
        drift * (prm.drift_ratio * breath_std / d_std) if d_std > 0 else np.zeros(t.size)
    )
    return out


def _synthesise(prm: _BeltParams, gen: np.random.Generator) -> BeltWaveform:
    """The waveform of checked parameters, drawing from ``gen`` (see the module docstring)."""
    fs, rate = prm.fs, prm.rate
    n = rate.size
    t = np.arange(n, dtype=np.float64) / fs
    psi, k, p = _warped_phase(rate, fs, prm.per_cv, gen)

    depth = np.clip(1.0 + prm.amp_cv * gen.standard_normal(int(k.max()) + 1), 0.2, 2.0)
    shape = _breath_shape(p, prm.inhale, prm.h2)
    # scale so that a breath of mean depth spans `amplitude` peak to peak
    grid = np.linspace(0.0, 1.0, 2001)
    ref = _breath_shape(grid, prm.inhale, prm.h2)
    breathing = prm.amplitude * depth[k] * shape / float(ref.max() - ref.min())

    breath_std = float(np.std(breathing))
    drift = _drift(t, breath_std, prm, gen)

    if prm.snr_db is None:
        noise = np.zeros(n, dtype=np.float64)
    else:
        noise_std = breath_std / math.sqrt(10.0 ** (prm.snr_db / 10.0))
        noise = noise_std * gen.standard_normal(n)

    # breath onsets: where psi crosses an integer between two samples
    up = np.flatnonzero(k[1:] > k[:-1])
    frac = (k[up + 1] - psi[up]) / (psi[up + 1] - psi[up])
    onsets = (up + frac) / fs

    signal = float(prm.offset) + breathing + drift + noise
    return BeltWaveform(
        t=t,
        signal=signal,
        rate_bpm=rate.copy(),
        breathing=breathing,
        drift=drift,
        noise=noise,
        onsets_s=np.asarray(onsets, dtype=np.float64),
        fs=fs,
    )
