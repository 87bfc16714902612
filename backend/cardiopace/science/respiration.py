"""Respiratory rate (RespR) from a respiratory-belt waveform, one estimate every 10 s.

The thesis records a piezo belt (MLT1132) around the lower chest and reports RespR in
breaths/min every 10 s, without saying how the rate was obtained from the waveform. This
module gives a causal, streaming estimator whose output equals a batch call on the same
samples, whatever the chunking.

Method
------
1. **Band-pass.** A Butterworth band-pass of order 2 per edge, 0.08-1.0 Hz (4.8-60
   breaths/min), in second-order sections, run causally with its state carried from chunk
   to chunk. It removes the belt's offset and the slow baseline wander (belt slip, posture)
   below the band and the noise above it. The state starts at the steady state for the
   first sample (``sosfilt_zi``), so a DC offset gives no start-up transient.
2. **Spectral peak.** Every ``update_s`` (10 s) the last ``W`` seconds of the band-passed
   signal are tapered by a Tukey window (cosine fraction 0.5) and their spectrum is
   evaluated by a zoom FFT (chirp-z) on a 0.05 breaths/min grid over 2.5-60 breaths/min. The
   largest peak is refined by parabolic interpolation of the log power. If the spectrum at
   half that frequency holds a local peak of at least half its power, the half frequency is
   taken instead: a belt's breath is not a sinusoid, and its second harmonic can rival the
   fundamental. The grid reaches below the 5 breaths/min band edge so that a breath slower
   than the band (whose fundamental the band-pass attenuates but does not remove) is found
   there and flagged invalid, instead of being reported at its second harmonic. The Tukey
   taper is a compromise: a Hann window (sidelobes -31 dB) weighs the middle of the window
   most and so averages over fewer breaths, which on synthetic belts with 8-15 %
   breath-to-breath period variability gave about 1.3 times the error of the Tukey window; a
   rectangular window leaks residual drift and the second harmonic into neighbouring bins
   (sidelobes -13 dB). The band-pass has already removed most of what could leak.
3. **Window.** ``W`` is as long as ``min_cycles`` (6) breaths at the rate found, clipped to
   ``[window_s, long_window_s]`` = [30, 60] s: the estimate is first made on 30 s and
   remade on the longer window when the rate found asks for it (at most twice). At 6
   breaths/min a 30-s window holds only 3 breaths, whose peak is broad (main lobe about
   +-3 breaths/min) and easily pulled by residual drift and by the variability of three
   periods; 60 s holds 6. At 12 breaths/min and above 30 s already holds 6 breaths, and
   the shorter window follows a change of rate sooner. An estimate needs ``W`` seconds of
   data; before that it is flagged invalid.
4. **Quality.** ``quality`` is the fraction of the 5-60 breaths/min band's power within
   ``+-1/W`` Hz of the chosen fundamental and of its second harmonic (counted because a
   belt's breath is not a sinusoid: a sharp inhalation puts a third of the power or more in
   the harmonic). Breathing concentrates its power there: on synthetic belts at a broadband
   SNR of 0 dB (about +11 dB inside the band at 25 Hz) the smallest of 1800 windows was
   0.64; white noise spreads it over the band (median 0.24, largest of 2250 windows 0.55).
   An estimate is valid when ``quality >= min_quality`` (0.6), the peak lies inside the 5-60
   breaths/min band and not at an end of the grid (a rate outside it cannot be located), and
   the band-passed signal is above round-off (its RMS above ``1e-12`` times the window's
   largest absolute raw sample, which rejects a flat input). Invalid estimates report NaN.
   The price of the margin against noise: at -5 dB, or with very irregular breathing
   (period CV 15 % or depth CV 40 %), 3-10 % of windows are flagged invalid.

Why a spectral peak and not breath counting: counting zero crossings or peaks needs a
hysteresis set relative to the breath depth, and noise, shallow breaths and the shoulder of
an asymmetric breath add or drop crossings, each worth 60/W breaths/min (2 breaths/min in
30 s). The spectral peak uses every sample, degrades gracefully with noise and gives a
natural quality measure. It reports the mean rate over the window, which is what a 10-s
RespR sample should be.

Response to a change of rate: after a step the peak moves to the new rate once roughly
half of the window holds it, and the estimate is clean once the whole window does: within
``W + update_s`` seconds of a step (at most 40 s after a step to 12 breaths/min or more,
at most 70 s after a step to 6 breaths/min; on synthetic belts within 30 s and 52.5 s).

Limitations: a slow random-walk baseline with no breathing at all has, after the
band-pass, a broad hump near the 0.08 Hz edge that a 60-s window cannot tell from slow,
irregular breathing: in about 4 % of windows it is reported as a slow rate. Pink (1/f)
noise alone passes the quality test in about 0.2 % of windows.

References
----------
Thesis, section "Respiratory Rate Measurement" (chapter "Materials and Methods"): RespR
from the belt, recorded every 10 s, in breaths/min.
Charlton et al., "Breathing rate estimation from the electrocardiogram and
photoplethysmogram: a review", IEEE Reviews in Biomedical Engineering 11 (2018) 2-20,
doi:10.1109/RBME.2017.2763681 (spectral and counting estimators, window lengths of
30-60 s).
Rabiner, Schafer and Rader, "The chirp z-transform algorithm", IEEE Transactions on Audio
and Electroacoustics 17 (1969) 86-92, doi:10.1109/TAU.1969.1162034.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.signal as sps
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_range
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "BAND_BPM",
    "FILTER_BAND_HZ",
    "RespEstimate",
    "RespRateEstimator",
    "resp_rate",
]

BAND_BPM: tuple[float, float] = (5.0, 60.0)
"""Rates the estimator can report, breaths/min."""
FILTER_BAND_HZ: tuple[float, float] = (0.08, 1.0)
"""Pass band of the belt band-pass filter, Hz."""

_FILTER_ORDER = 2  # per band edge: 40 dB/decade on each side
_GRID_STEP_BPM = 0.05
_SUBHARMONIC_RATIO = 0.5
_TUKEY_ALPHA = 0.5
_ROUNDOFF = 1e-12
_MAX_ABS_SAMPLE = 1e100
_MAX_REFINES = 2
_MAX_FS = 1000.0


@dataclass(frozen=True, slots=True)
class RespEstimate:
    """One respiratory-rate estimate.

    Attributes
    ----------
    t : float, s
        Time of the last sample used, counted from the first sample pushed (``n / fs``).
    breaths_per_min : float, breaths/min
        Mean breathing rate over the window; NaN when not ``valid``.
    quality : float
        Fraction of the band's power within ``+-1/W`` Hz of the fundamental and of its
        second harmonic, in ``[0, 1]``; 0 when no spectrum could be formed.
    valid : bool
        True when a breathing signal was found (see the module docstring).
    window_s : float, s
        Length of the window the estimate was made on or, when the data do not fill it
        yet (``window_s > t``), the length it needs.
    """

    t: float
    breaths_per_min: float
    quality: float
    valid: bool
    window_s: float


@dataclass(frozen=True, slots=True)
class _Spectrum:
    f_hz: NDArray[np.float64]
    power: NDArray[np.float64]


@dataclass(slots=True)
class RespRateEstimator:
    """Streaming respiratory rate from a belt waveform (method: see the module docstring).

    Parameters
    ----------
    fs : float, Hz
        Sample rate of the belt, in ``(2, 1000]`` (default 25 Hz).
    update_s : float, s
        Interval between estimates, in ``[1, 60]`` (default 10 s, as in the thesis). It
        is rounded to a whole number of samples.
    window_s : float, s
        Shortest analysis window, in ``[10, 300]`` (default 30 s).
    long_window_s : float, s
        Longest analysis window, in ``[window_s, 600]`` (default 60 s), used at low rates.
    min_cycles : float
        Breaths the window should hold, in ``[1, 20]`` (default 6).
    min_quality : float
        Smallest ``quality`` of a valid estimate, in ``[0, 1]`` (default 0.6).

    Examples
    --------
    >>> import numpy as np
    >>> fs = 25.0
    >>> t = np.arange(int(60 * fs)) / fs
    >>> belt = np.sin(2 * np.pi * (15 / 60) * t)  # 15 breaths/min
    >>> est = RespRateEstimator(fs=fs)
    >>> out = est.push(belt[:700]) + est.push(belt[700:])
    >>> [(e.t, round(e.breaths_per_min, 1)) for e in out if e.valid]
    [(30.0, 15.0), (40.0, 15.0), (50.0, 15.0), (60.0, 15.0)]
    """

    fs: float = 25.0
    update_s: float = 10.0
    window_s: float = 30.0
    long_window_s: float = 60.0
    min_cycles: float = 6.0
    min_quality: float = 0.6
    _sos: NDArray[np.float64] = field(init=False, repr=False)
    _zi: NDArray[np.float64] | None = field(init=False, repr=False, default=None)
    _hop: int = field(init=False, repr=False, default=0)
    _n_max: int = field(init=False, repr=False, default=0)
    _n_seen: int = field(init=False, repr=False, default=0)
    _filt: NDArray[np.float64] = field(init=False, repr=False)
    _raw: NDArray[np.float64] = field(init=False, repr=False)
    _f_grid: NDArray[np.float64] = field(init=False, repr=False)
    _i_band: int = field(init=False, repr=False, default=0)

    def __post_init__(self) -> None:
        self.fs = _check_fs(self.fs)
        self.update_s = check_range(self.update_s, "update_s", 1.0, 60.0, unit="s")
        self.window_s = check_range(self.window_s, "window_s", 10.0, 300.0, unit="s")
        self.long_window_s = check_range(
            self.long_window_s, "long_window_s", self.window_s, 600.0, unit="s"
        )
        self.min_cycles = check_range(self.min_cycles, "min_cycles", 1.0, 20.0)
        self.min_quality = check_range(self.min_quality, "min_quality", 0.0, 1.0)
        self._sos = np.asarray(
            sps.butter(_FILTER_ORDER, FILTER_BAND_HZ, btype="bandpass", fs=self.fs, output="sos"),
            dtype=np.float64,
        )
        self._hop = max(1, round(self.update_s * self.fs))
        self._n_max = round(self.long_window_s * self.fs)
        self._filt = np.empty(0, dtype=np.float64)
        self._raw = np.empty(0, dtype=np.float64)
        # the grid reaches down to half the band's lower edge, so that a breath slower than
        # the band is recognised by its fundamental rather than reported at its harmonic
        lo_bpm = BAND_BPM[0] / 2.0
        m = round((BAND_BPM[1] - lo_bpm) / _GRID_STEP_BPM) + 1
        self._f_grid = np.linspace(lo_bpm / 60.0, BAND_BPM[1] / 60.0, m)
        self._i_band = round((BAND_BPM[0] - lo_bpm) / _GRID_STEP_BPM)

    @property
    def n_samples(self) -> int:
        """Samples pushed so far."""
        return self._n_seen

    def push(self, samples: ArrayLike) -> list[RespEstimate]:
        """Feed belt samples; return the estimates that fell due inside them.

        Parameters
        ----------
        samples : array_like, belt units
            The next samples, 1-D, finite, each with absolute value at most ``1e100``;
            may be empty.

        Returns
        -------
        list of RespEstimate
            One per ``update_s`` boundary crossed, in time order (the first at
            ``t = update_s``).

        Raises
        ------
        InvalidInputError
            If ``samples`` is not 1-D, not finite, or too large; the state is unchanged.
        """
        x = as_1d_finite(samples, "samples")
        if x.size == 0:
            return []
        if float(np.max(np.abs(x))) > _MAX_ABS_SAMPLE:
            raise InvalidInputError(
                f"samples must satisfy |samples| <= {_MAX_ABS_SAMPLE:g}, "
                f"got {float(np.max(np.abs(x))):g}"
            )
        if self._zi is None:
            self._zi = sps.sosfilt_zi(self._sos) * x[0]
        y, self._zi = sps.sosfilt(self._sos, x, zi=self._zi)
        y = np.asarray(y, dtype=np.float64)

        n0 = self._n_seen
        filt = np.concatenate([self._filt, y])
        raw = np.concatenate([self._raw, x])
        start = n0 - self._filt.size  # absolute index of filt[0]
        out: list[RespEstimate] = []
        next_tick = (n0 // self._hop + 1) * self._hop
        n_end = n0 + x.size
        while next_tick <= n_end:
            stop = next_tick - start
            lo = max(0, stop - self._n_max)
            out.append(self._estimate(filt[lo:stop], raw[lo:stop], next_tick / self.fs))
            next_tick += self._hop
        self._n_seen = n_end
        self._filt = filt[-self._n_max :].copy()
        self._raw = raw[-self._n_max :].copy()
        return out

    # --- one estimate -----------------------------------------------------------------

    def _estimate(
        self, filt: NDArray[np.float64], raw: NDArray[np.float64], t: float
    ) -> RespEstimate:
        n_short = round(self.window_s * self.fs)
        if filt.size < n_short:
            return RespEstimate(t, math.nan, 0.0, False, self.window_s)
        w_s = self.window_s
        f0, quality, ok = self._peak(filt[-n_short:], raw[-n_short:], w_s)
        for _ in range(_MAX_REFINES):
            if not math.isfinite(f0):
                break
            want = min(max(self.min_cycles / f0, self.window_s), self.long_window_s)
            if want <= w_s * (1.0 + 1e-9):
                break
            n_want = round(want * self.fs)
            if filt.size < n_want:
                # the rate found asks for more data than there is yet
                return RespEstimate(t, math.nan, quality, False, want)
            w_s = want
            f0, quality, ok = self._peak(filt[-n_want:], raw[-n_want:], w_s)
        if not ok:
            return RespEstimate(t, math.nan, quality, False, w_s)
        return RespEstimate(t, 60.0 * f0, quality, True, w_s)

    def _spectrum(self, seg: NDArray[np.float64]) -> _Spectrum:
        win = sps.get_window(("tukey", _TUKEY_ALPHA), seg.size)
        xw = (seg - float(np.mean(seg))) * win
        spec = sps.zoom_fft(
            xw,
            [self._f_grid[0], self._f_grid[-1]],
            m=self._f_grid.size,
            fs=self.fs,
            endpoint=True,
        )
        power = np.asarray(np.abs(spec) ** 2, dtype=np.float64)
        return _Spectrum(self._f_grid, power)

    def _peak(
        self, seg: NDArray[np.float64], raw: NDArray[np.float64], w_s: float
    ) -> tuple[float, float, bool]:
        """Return (fundamental Hz or NaN, quality, valid) for one window."""
        scale = float(np.max(np.abs(raw)))
        rms = float(np.sqrt(np.mean(seg * seg)))
        if not (math.isfinite(rms) and rms > _ROUNDOFF * scale and rms > 0.0):
            return math.nan, 0.0, False
        sp = self._spectrum(seg)
        p = sp.power
        band = p[self._i_band :]
        total = float(np.sum(band))
        if not (math.isfinite(total) and total > 0.0):
            return math.nan, 0.0, False
        i = int(np.argmax(p))
        i_sub = self._subharmonic(p, i, w_s)
        if i_sub is not None:
            i = i_sub
        at_edge = i == 0 or i == p.size - 1
        f0 = self._refine(sp, i)
        f_band = sp.f_hz[self._i_band :]
        near = (np.abs(f_band - f0) <= 1.0 / w_s) | (np.abs(f_band - 2.0 * f0) <= 1.0 / w_s)
        quality = min(max(float(np.sum(band[near]) / total), 0.0), 1.0)
        in_band = BAND_BPM[0] <= 60.0 * f0 <= BAND_BPM[1]
        valid = in_band and not at_edge and quality >= self.min_quality
        return f0, quality, valid

    def _subharmonic(self, p: NDArray[np.float64], i: int, w_s: float) -> int | None:
        """Index of a peak at half the frequency of bin ``i`` strong enough to be the
        fundamental, or None."""
        f = self._f_grid
        half = f[i] / 2.0
        if half < f[0]:
            return None
        sel = np.flatnonzero(np.abs(f - half) <= 0.5 / w_s)
        if sel.size == 0:
            return None
        j = int(sel[np.argmax(p[sel])])
        # a true local maximum, not the shoulder of the main peak's lobe
        is_peak = 0 < j < p.size - 1 and p[j] >= p[j - 1] and p[j] >= p[j + 1]
        if is_peak and p[j] >= _SUBHARMONIC_RATIO * p[i]:
            return j
        return None

    def _refine(self, sp: _Spectrum, i: int) -> float:
        """Parabolic interpolation of the log power around bin ``i``, Hz."""
        f, p = sp.f_hz, sp.power
        if i == 0 or i == p.size - 1:
            return float(f[i])
        a, b, c = (math.log(max(float(v), 1e-300)) for v in (p[i - 1], p[i], p[i + 1]))
        den = a - 2.0 * b + c
        delta = 0.5 * (a - c) / den if den < 0.0 else 0.0
        delta = min(max(delta, -0.5), 0.5)
        return float(f[i] + delta * (f[1] - f[0]))


def _check_fs(fs: object) -> float:
    """Return ``fs`` as float if ``2 * FILTER_BAND_HZ[1] < fs <= 1000`` Hz, else raise."""
    lo = 2.0 * FILTER_BAND_HZ[1]
    try:
        v = float(fs)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"fs must be a number, got {fs!r}") from exc
    if not (math.isfinite(v) and lo < v <= _MAX_FS):
        raise InvalidInputError(f"fs must satisfy {lo} < fs <= {_MAX_FS} Hz, got {v}")
    return v


def resp_rate(
    signal: ArrayLike,
    fs: float = 25.0,
    *,
    update_s: float = 10.0,
    window_s: float = 30.0,
    long_window_s: float = 60.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Respiratory rate of a whole belt record, one value every ``update_s``.

    Equivalent to pushing ``signal`` into a fresh :class:`RespRateEstimator`.

    Parameters
    ----------
    signal : array_like, belt units
        Belt samples, 1-D and finite.
    fs : float, Hz
        Sample rate, in ``(2, 1000]`` (default 25 Hz).
    update_s, window_s, long_window_s : float, s
        As for :class:`RespRateEstimator`.

    Returns
    -------
    t : ndarray, s
        Estimate times ``update_s, 2 update_s, ...`` up to the end of the record.
    bpm : ndarray, breaths/min
        Respiratory rate; NaN where no valid estimate (window not yet full, or no
        breathing found).

    References
    ----------
    Thesis, section "Respiratory Rate Measurement".
    """
    x = as_1d_finite(signal, "signal")
    est = RespRateEstimator(
        fs=fs, update_s=update_s, window_s=window_s, long_window_s=long_window_s
    )
    out = est.push(x)
    t = np.array([e.t for e in out], dtype=np.float64)
    bpm = np.array([e.breaths_per_min for e in out], dtype=np.float64)
    return t, bpm
