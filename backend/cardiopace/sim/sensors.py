"""Sensor-level mode: a virtual subject seen through simulated chest belt, accelerometer
and respiratory belt, measured by the science core's own streaming estimators.

:class:`SensorLevelPlant` wraps any plant (a switch model, a cohort subject, a
:class:`~cardiopace.sim.human.HumanActuation` around either) and implements the ``Plant``
protocol itself, so that :func:`cardiopace.sim.loop.run_closed_loop` runs the whole
measurement pipeline of the thesis inside the loop: the controller sees the HR that
:class:`~cardiopace.science.heart_rate.HeartRateStream` makes of R-R beats, and the loop
records the cadence that :class:`~cardiopace.science.exercise_rate.ErEstimator` makes of a
50 Hz accelerometer waveform, instead of the model's exact values.

One ``step(er_hz, dt)``
-----------------------
1. **Plant.** The wrapped plant is advanced in sub-steps of at most ``substep_s`` (1 s),
   giving the true HR at each sub-step's end and the cadence actually performed in it
   (the wrapped object's ``er_true`` if it has one, as a human model does, else
   ``er_hz``). The true HR between sub-step ends is linear in time (HR is continuous).
   A plant that holds its output over its own sample time (the switch model holds it
   for 10 s) is measured as it is: during a rise its 10-s mean over a period lags the
   value at the period's end, as a real belt's would lag a real HR.
2. **Heart rate.** Beats by integral pulse frequency modulation (IPFM: a beat each time
   the integral of the instantaneous rate crosses a whole number; Bayly 1968, Mateo &
   Laguna 2000) of the true HR times ``1 + rsa_frac sin(2π(ψ − 0.1)) + lf_frac
   sin(2π lf_hz t + φ)``, integrated on a 100 Hz grid (the beat-timing error of the
   linear interpolation is below 0.1 ms) with the integral carried across steps. ``ψ`` is
   the breathing phase of the belt (step 4), so the respiratory sinus arrhythmia (RSA)
   is coherent with the breaths and peaks near the end of inspiration (ψ = 0.35 of a
   breath whose inspiration lasts 0.4). The beats go into a
   :class:`~cardiopace.science.heart_rate.HeartRateStream`; the measured HR returned by
   ``step`` is the mean of the 1-Hz samples in ``(t − w, t]``, ``w = max(dt, 1 s)``,
   computed by :func:`~cardiopace.science.heart_rate.to_control_samples` (so NaN when
   fewer than half are present), i.e. the thesis's 10-s control sample when dt = 10 s.
3. **Accelerometer.** A 50 Hz 3-axis waveform built as in
   :mod:`cardiopace.sim.accelerometer` (harmonics 1, 0.5, 0.25 of the cadence on body
   axes with gains 1, 0.4, 0.2, random harmonic phases, one uniformly random rotation per
   session, gravity, white noise at ``acc_snr_db`` of the nominal rhythmic power), but
   phase-continuous across steps: the phase is integrated sample by sample from the
   cadence and carried over. An :class:`~cardiopace.science.exercise_rate.ErEstimator`
   with the exercise's band runs on it; ``er_est`` is the mean of the locked estimates
   made during the step (0 if none locked; unchanged if the step is shorter than the
   estimator's 0.2-s hop and made none) and ``er_true`` the mean cadence performed.
4. **Respiration.** The breathing rate follows exercise intensity by a first-order lag,
   ``τ dR/dt = R_ss − R``, ``R_ss = rest_bpm + (top_bpm − rest_bpm) · min(ER / hi, 1)``
   with ``hi`` the top of the exercise band: 12 breaths/min at rest, 27 at the band's
   top (about 22-25 at the cadences that hold 115 bpm), ``τ`` = 40 s. Breathing
   frequency rises with work rate and reaches 20-30 breaths/min at moderate exercise
   (Nicolò et al. 2017); it responds faster than minute ventilation, whose phase-II time
   constant is about 60-80 s (Whipp & Ward 1990), hence the shorter 40 s. The belt
   waveform is that of :mod:`cardiopace.sim.respiration_belt` (raised-cosine
   inspiration 40 % and expiration, a 2nd harmonic, per-breath depth CV 15 % and
   non-accumulating period CV 8 %, a baseline drift of four slow sinusoids, white noise at
   10 dB), generated causally and continuously at 25 Hz. A
   :class:`~cardiopace.science.respiration.RespRateEstimator` runs on it: ``resp_bpm`` is
   the last valid estimate made during the step (NaN if the step's estimates were all
   invalid; unchanged if the step made none, as with dt < 10 s), ``resp_true_bpm`` the
   model's rate at the step's end.

Default HRV amplitudes: RSA 3 % and the ~0.1 Hz (Mayer-wave) component 2 % of HR, i.e.
±2.1 and ±1.4 bpm at 70 bpm, peak-to-peak RSA of about 4 bpm at rest. Resting RSA in
healthy adults is typically 5-15 bpm peak to peak at 12-15 breaths/min (Hirsch & Bishop
1981), and it shrinks during exercise, so 3 % is a moderate choice at rest and a generous
one at 115 bpm (±3.5 bpm). The 20 % jump rule of the beat rejection is far from these.

Each of the four random sources (HRV, accelerometer, belt, belt noise) has its own
generator spawned from ``seed``, so a seed gives the same session. The session clock is
kept on a 1-ns grid (``t`` is rounded after each step), so that many short steps still
end on the whole seconds where the 1-Hz HR samples fall.

Raw data of the last step are kept in :attr:`SensorLevelPlant.last` (a
:class:`SensorFrame`) and its shortcuts ``last_rr``, ``last_acc``, ``last_belt``, for a
service simulator to stream.

References
----------
Thesis, chapter "Materials and Methods", sections "Heart Rate Measurement System",
"Exercise Rate Estimation Using the Measurement of TA", "Respiratory Rate Measurement".
R. W. Bayly, "Spectral analysis of pulse frequency modulation in the nervous systems",
IEEE Trans. Biomed. Eng. 15 (1968) 257-265.
J. Mateo and P. Laguna, "Improved heart rate variability signal analysis from the beat
occurrence times according to the IPFM model", IEEE Trans. Biomed. Eng. 47 (2000)
985-996, doi:10.1109/10.855925.
J. A. Hirsch and B. Bishop, "Respiratory sinus arrhythmia in humans: how breathing
pattern modulates heart rate", Am. J. Physiol. 241 (1981) H620-H629.
A. Nicolò, C. Massaroni and L. Passfield, "Respiratory frequency during exercise: the
neglected physiological measure", Front. Physiol. 8 (2017) 922,
doi:10.3389/fphys.2017.00922.
B. J. Whipp and S. A. Ward, "Physiological determinants of pulmonary gas exchange
kinetics during exercise", Med. Sci. Sports Exerc. 22 (1990) 62-71.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cardiopace.science._checks import check_positive, check_range
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import ErEstimate, ErEstimator
from cardiopace.science.heart_rate import HeartRateStream, to_control_samples
from cardiopace.science.presets import Exercise, exercise_spec
from cardiopace.science.respiration import RespEstimate, RespRateEstimator
from cardiopace.sim.accelerometer import (
    DEFAULT_AXIS_GAINS,
    DEFAULT_HARMONICS,
    GRAVITY,
    random_rotation,
)
from cardiopace.sim.subjects import Plant

__all__ = ["HrvParams", "RespParams", "SensorFrame", "SensorLevelPlant"]

_EPS = 1e-9
_HR_FLOOR_BPM = 20.0  # IPFM needs a positive rate; no plant should go this low
_RSA_PHASE = 0.1  # breath fraction: sin(2π(ψ − 0.1)) peaks at ψ = 0.35
_MAX_OFFSET_CYCLES = 0.3  # as in sim.respiration_belt
_N_DRIFT_TONES = 4
_DRIFT_BAND_HZ = (0.003, 0.04)  # below the estimator's 0.08 Hz band edge
_GROW = 64  # per-breath random draws are made in blocks of this many


@dataclass(frozen=True, slots=True)
class HrvParams:
    """Heart-rate variability of the IPFM beat generator (see the module docstring).

    Attributes
    ----------
    rsa_frac : float
        Respiratory sinus arrhythmia amplitude, fraction of HR, in ``[0, 0.2]``
        (default 0.03).
    lf_frac : float
        Amplitude of the low-frequency (Mayer-wave) component, fraction of HR, in
        ``[0, 0.2]`` (default 0.02).
    lf_hz : float, Hz
        Its frequency, in ``[0.04, 0.15]`` (the LF band of the Task Force 1996; default 0.1).
    fs_hz : float, Hz
        IPFM integration grid, in ``[20, 1000]`` (default 100).
    """

    rsa_frac: float = 0.03
    lf_frac: float = 0.02
    lf_hz: float = 0.1
    fs_hz: float = 100.0

    def __post_init__(self) -> None:
        check_range(self.rsa_frac, "rsa_frac", 0.0, 0.2)
        check_range(self.lf_frac, "lf_frac", 0.0, 0.2)
        check_range(self.lf_hz, "lf_hz", 0.04, 0.15, unit="Hz")
        check_range(self.fs_hz, "fs_hz", 20.0, 1000.0, unit="Hz")


@dataclass(frozen=True, slots=True)
class RespParams:
    """Breathing-rate response and respiratory-belt waveform (see the module docstring).

    Attributes
    ----------
    rest_bpm : float, breaths/min
        Breathing rate at rest, in ``[5, 30]`` (default 12).
    top_bpm : float, breaths/min
        Steady-state rate at the top of the exercise band, in ``[rest_bpm, 60]``
        (default 27).
    tau_s : float, s
        Time constant of the first-order response, > 0 (default 40).
    fs : float, Hz
        Belt sample rate, in ``[5, 200]`` (default 25, the estimator's default).
    snr_db : float or None, dB
        Breathing power over white-noise power (None: no noise; default 10).
    period_cv, amplitude_cv : float
        Breath-to-breath CV of period (``[0, 0.3]``, default 0.08) and of depth
        (``[0, 0.5]``, default 0.15).
    drift_ratio : float
        SD of the baseline drift over that of the breathing, in ``[0, 10]`` (default 0.5).
    amplitude : float, belt units
        Peak-to-peak excursion of a breath of mean depth, > 0 (default 1).
    inhale_fraction : float
        Fraction of a breath spent inhaling, in ``[0.2, 0.8]`` (default 0.4).
    harmonic2 : float
        Relative amplitude of an added second harmonic, in ``[0, 0.5]`` (default 0.1).
    """

    rest_bpm: float = 12.0
    top_bpm: float = 27.0
    tau_s: float = 40.0
    fs: float = 25.0
    snr_db: float | None = 10.0
    period_cv: float = 0.08
    amplitude_cv: float = 0.15
    drift_ratio: float = 0.5
    amplitude: float = 1.0
    inhale_fraction: float = 0.4
    harmonic2: float = 0.1

    def __post_init__(self) -> None:
        check_range(self.rest_bpm, "rest_bpm", 5.0, 30.0, unit="breaths/min")
        check_range(self.top_bpm, "top_bpm", self.rest_bpm, 60.0, unit="breaths/min")
        check_positive(self.tau_s, "tau_s", unit="s")
        check_range(self.fs, "fs", 5.0, 200.0, unit="Hz")
        if self.snr_db is not None:
            check_range(self.snr_db, "snr_db", -20.0, 100.0, unit="dB")
        check_range(self.period_cv, "period_cv", 0.0, 0.3)
        check_range(self.amplitude_cv, "amplitude_cv", 0.0, 0.5)
        check_range(self.drift_ratio, "drift_ratio", 0.0, 10.0)
        check_positive(self.amplitude, "amplitude")
        check_range(self.inhale_fraction, "inhale_fraction", 0.2, 0.8)
        check_range(self.harmonic2, "harmonic2", 0.0, 0.5)


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """The raw sensor data and estimates of one step, ``(t_start, t_end]``.

    Attributes
    ----------
    t_start, t_end : float, s
        Session time (from ``reset``) at the step's start and end.
    beat_times : ndarray, s
        R-wave times of the beats in the step.
    rr_s : ndarray, s
        R-R interval ending at each of those beats; one shorter than ``beat_times`` when
        the step holds the session's first beat (it has no interval), aligned to its end.
    hr_t, hr_1hz : ndarray, s and bpm
        The 1-Hz HR samples the stream emitted during the step (NaN where missing).
    acc_t0 : float, s
        Time of ``acc[0]`` (sample ``i`` of the session is at ``i / acc_fs``).
    acc : ndarray, shape (n, 3), m/s²
        Accelerometer samples of the step.
    cadence_hz : ndarray, shape (n,), Hz
        True cadence at each accelerometer sample.
    acc_fs : float, Hz
    belt_t0 : float, s
        Time of ``belt[0]``.
    belt : ndarray, shape (m,), belt units
        Respiratory-belt samples of the step.
    resp_rate_bpm : ndarray, shape (m,), breaths/min
        True breathing rate at each belt sample.
    belt_fs : float, Hz
    er_estimates : tuple of ErEstimate
        The ER estimator's outputs during the step.
    resp_estimates : tuple of RespEstimate
        The respiratory-rate estimator's outputs during the step.
    """

    t_start: float
    t_end: float
    beat_times: NDArray[np.float64]
    rr_s: NDArray[np.float64]
    hr_t: NDArray[np.float64]
    hr_1hz: NDArray[np.float64]
    acc_t0: float
    acc: NDArray[np.float64]
    cadence_hz: NDArray[np.float64]
    acc_fs: float
    belt_t0: float
    belt: NDArray[np.float64]
    resp_rate_bpm: NDArray[np.float64]
    belt_fs: float
    er_estimates: tuple[ErEstimate, ...]
    resp_estimates: tuple[RespEstimate, ...]


def _breath_shape(p: NDArray[np.float64], inhale: float, h2: float) -> NDArray[np.float64]:
    """Belt excursion over one breath (phase ``p`` in [0, 1)), 0 at both ends."""
    rise = 0.5 * (1.0 - np.cos(np.pi * p / inhale))
    fall = 0.5 * (1.0 + np.cos(np.pi * (p - inhale) / (1.0 - inhale)))
    out: NDArray[np.float64] = np.where(p < inhale, rise, fall) + h2 * np.sin(4.0 * np.pi * p)
    return out


def _new_index_range(t_end: float, fs: float, done: int) -> NDArray[np.float64]:
    """Session sample indices ``done ..`` whose time ``i / fs`` is before ``t_end``."""
    stop = math.ceil(t_end * fs - _EPS)
    return np.arange(done, max(done, stop), dtype=np.float64)


class SensorLevelPlant:
    """A plant measured through simulated sensors and the science core's estimators.

    Parameters
    ----------
    plant : Plant
        The wrapped virtual subject (may expose ``true_hr`` and ``er_true``).
    exercise : str or Exercise
        Sets the ER estimator's band and the top of the breathing-rate response.
    seed : int
        Seed of the sensor randomness (HRV phases, accelerometer phases, rotation and
        noise, belt); ``reset(seed)`` overrides it and passes it to the wrapped plant.
    hrv : HrvParams
    acc_snr_db : float or None, dB
        Accelerometer SNR over the full band (None: noise-free), in ``[-20, 100]``.
    acc_amplitude : float, m/s²
        Scale of the rhythmic acceleration, > 0 (default 2).
    resp : RespParams
    substep_s : float, s
        Longest sub-step of the wrapped plant, in ``(0, 10]`` (default 1).
    acc_fs : float, Hz
        Accelerometer sample rate, >= 8 x the band's top (default 50).
    estimate : bool
        Run the ER and respiratory-rate estimators on the raw data (default). False
        leaves ``er_est`` and ``resp_bpm`` unset and the frames' estimate tuples empty:
        for a device simulator that only streams raw data.

    The constructor resets the wrapped plant (through :meth:`reset`).

    Attributes
    ----------
    er_true : float, Hz
        Mean cadence performed during the last step.
    er_est : float, Hz
        Mean of the ER estimator's locked estimates during the last step (0 if none;
        see the module docstring).
    resp_bpm : float, breaths/min
        Last valid respiratory-rate estimate (see the module docstring); NaN if none.
    resp_true_bpm : float, breaths/min
        True breathing rate at the end of the last step.
    t : float, s
        Session time since ``reset``.
    last : SensorFrame or None
        Raw data of the last step.

    Examples
    --------
    >>> from cardiopace.sim.subjects import switch_model
    >>> p = SensorLevelPlant(switch_model("S1", "cycling"), "cycling", seed=1)
    >>> hr0 = p.reset()
    >>> hr = [p.step(1.0, 10.0) for _ in range(30)]
    >>> abs(hr[-1] - p.true_hr) < 2.0, p.er_true, p.last_acc.shape, p.last_belt.shape
    (True, 1.0, (500, 3), (250,))
    """

    def __init__(
        self,
        plant: Plant,
        exercise: str | Exercise,
        *,
        seed: int = 0,
        hrv: HrvParams | None = None,
        acc_snr_db: float | None = 10.0,
        acc_amplitude: float = 2.0,
        resp: RespParams | None = None,
        substep_s: float = 1.0,
        acc_fs: float = 50.0,
        estimate: bool = True,
    ) -> None:
        spec = exercise_spec(exercise)
        # a service simulator only streams the raw data (the runtime estimates ER and
        # RespR itself): it turns the two estimators off and saves most of a step's CPU
        self.estimate = bool(estimate)
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InvalidInputError(f"seed must be an integer >= 0, got {seed!r}")
        if acc_snr_db is not None:
            check_range(acc_snr_db, "acc_snr_db", -20.0, 100.0, unit="dB")
        self.plant = plant
        self.exercise = spec.exercise
        self.band = spec.band
        self.seed = int(seed)
        self.hrv = HrvParams() if hrv is None else hrv
        self.resp = RespParams() if resp is None else resp
        self.acc_snr_db = acc_snr_db
        self.acc_amplitude = check_positive(acc_amplitude, "acc_amplitude", unit="m/s^2")
        self.substep_s = check_range(substep_s, "substep_s", _EPS, 10.0, unit="s")
        self.acc_fs = check_range(acc_fs, "acc_fs", 8.0 * spec.band[1], 1000.0, unit="Hz")
        # nominal powers, for noise levels that do not depend on what a step happens to hold
        h = np.asarray(DEFAULT_HARMONICS, dtype=np.float64)
        g = np.asarray(DEFAULT_AXIS_GAINS, dtype=np.float64)
        self._harm = h
        self._gains = g
        p_acc = self.acc_amplitude**2 * float(np.sum(g**2)) * float(np.sum(h**2)) / 2.0
        self._acc_noise_sd = (
            0.0 if acc_snr_db is None else math.sqrt(p_acc / (3.0 * 10.0 ** (acc_snr_db / 10.0)))
        )
        r = self.resp
        grid = np.linspace(0.0, 1.0, 2001)
        ref = _breath_shape(grid, r.inhale_fraction, r.harmonic2)
        self._belt_scale = r.amplitude / float(ref.max() - ref.min())
        # SD of depth x shape with E[depth] = 1, CV amplitude_cv (clipping ignored)
        m1, m2 = float(np.mean(ref)), float(np.mean(ref**2))
        breath_sd = self._belt_scale * math.sqrt((1.0 + r.amplitude_cv**2) * m2 - m1 * m1)
        self._breath_sd = breath_sd
        self._belt_noise_sd = (
            0.0 if r.snr_db is None else breath_sd / math.sqrt(10.0 ** (r.snr_db / 10.0))
        )
        self.reset()

    # -- Plant protocol ---------------------------------------------------------------

    @property
    def hr_rest(self) -> float:
        """The wrapped plant's resting HR, bpm."""
        return self.plant.hr_rest

    @property
    def true_hr(self) -> float:
        """The wrapped plant's true HR at the end of the last step, bpm."""
        return self._hr_last

    def reset(self, seed: int | None = None) -> float:
        """Start a new session; returns the wrapped plant's initial HR (no beats yet).

        ``seed`` (default: the constructor's) seeds the sensors and is passed to the
        wrapped plant's ``reset``.
        """
        s = self.seed if seed is None else seed
        hr0 = float(self.plant.reset(seed))
        self._hr_last = self._plant_true_hr(hr0)
        rng_hrv, rng_acc, rng_belt, rng_noise = (
            np.random.default_rng(c) for c in np.random.SeedSequence(s).spawn(4)
        )
        self._rng_belt = rng_belt
        self._rng_noise = rng_noise
        self._rng_acc = rng_acc
        # HRV: phase of the LF component, and where in its first R-R interval we start
        self._lf_phase = float(rng_hrv.uniform(0.0, 2.0 * math.pi))
        self._beat_phase = float(rng_hrv.uniform(0.0, 1.0))
        self._last_beat: float | None = None
        # accelerometer: harmonic phases per body axis and one rotation per session
        self._acc_phases = rng_acc.uniform(0.0, 2.0 * math.pi, size=(3, self._harm.size))
        self._rot = random_rotation(rng_acc)
        self._acc_phase = 0.0
        self._n_acc = 0
        # belt: start phase, drift tones, per-breath timing offsets and depths
        self._phi = float(rng_belt.uniform(0.0, 1.0))
        self._drift_f = rng_belt.uniform(*_DRIFT_BAND_HZ, _N_DRIFT_TONES)
        self._drift_ph = rng_belt.uniform(0.0, 2.0 * math.pi, _N_DRIFT_TONES)
        w = rng_belt.uniform(0.5, 1.0, _N_DRIFT_TONES)
        w_sd = math.sqrt(float(np.sum(w**2)) / 2.0)
        self._drift_w = w * (self.resp.drift_ratio * self._breath_sd / w_sd)
        self._offsets = np.empty(0, dtype=np.float64)
        self._depths = np.empty(0, dtype=np.float64)
        self._n_belt = 0
        self._resp_rate = self.resp.rest_bpm
        # estimators
        self._hr_stream = HeartRateStream(t0=0.0)
        self._hr_tail_t = np.empty(0, dtype=np.float64)
        self._hr_tail = np.empty(0, dtype=np.float64)
        self._er_est = ErEstimator(self.acc_fs, self.band)
        self._resp_est = RespRateEstimator(fs=self.resp.fs)
        self.t = 0.0
        self.er_true = 0.0
        self.er_est = 0.0
        self.resp_bpm = math.nan
        self.resp_true_bpm = self.resp.rest_bpm
        self.last: SensorFrame | None = None
        return hr0

    def step(self, er_hz: float, dt: float) -> float:
        """Cue ``er_hz`` (Hz, >= 0) for ``dt`` s (> 0); return the measured HR (bpm).

        The measured HR is the mean of the 1-Hz HR over the step (at least the last
        second), NaN when fewer than half of its samples are present.
        """
        if not (math.isfinite(er_hz) and er_hz >= 0):
            raise InvalidInputError(f"er_hz must be finite and >= 0, got {er_hz}")
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"dt must be > 0 s, got {dt}")
        t0 = self.t
        knots_t, hr_k, cad = self._advance_plant(er_hz, dt)
        t1 = float(knots_t[-1])
        rate_k = self._breathing_rate(knots_t, cad)

        belt_t = _new_index_range(t1, self.resp.fs, self._n_belt) / self.resp.fs
        grid_t = np.linspace(t0, t1, max(2, math.ceil((t1 - t0) * self.hrv.fs_hz)) + 1)
        phi_k = self._phi + np.concatenate(
            [[0.0], np.cumsum(0.5 * (rate_k[1:] + rate_k[:-1]) / 60.0 * np.diff(knots_t))]
        )
        psi_belt = self._warp(_phase_at(belt_t, knots_t, rate_k / 60.0, phi_k))
        psi_grid = self._warp(_phase_at(grid_t, knots_t, rate_k / 60.0, phi_k))

        beats = self._beats(grid_t, knots_t, hr_k, psi_grid)
        hr_t, hr_1hz, hr_meas = self._measure_hr(beats, t1, dt)
        acc_t, acc, cad_s = self._accelerometer(t1, knots_t, cad)
        er_out = self._er_est.push(acc) if acc.shape[0] and self.estimate else []
        belt = self._belt(belt_t, psi_belt)
        resp_out = self._resp_est.push(belt) if belt.size and self.estimate else []

        self.t = t1
        self._phi = float(phi_k[-1])
        self._resp_rate = float(rate_k[-1])
        self._hr_last = float(hr_k[-1])
        self.er_true = float(np.sum(cad * np.diff(knots_t)) / (t1 - t0))
        if er_out:  # a step shorter than one estimator hop keeps the last value
            locked = [e.er_hz for e in er_out if e.locked]
            self.er_est = float(np.mean(locked)) if locked else 0.0
        if resp_out:
            valid = [e.breaths_per_min for e in resp_out if e.valid]
            self.resp_bpm = valid[-1] if valid else math.nan
        self.resp_true_bpm = self._resp_rate

        prev = [] if self._last_beat is None else [self._last_beat]
        rr = np.diff(np.concatenate([prev, beats]))
        if beats.size:
            self._last_beat = float(beats[-1])
        self.last = SensorFrame(
            t_start=t0,
            t_end=t1,
            beat_times=beats,
            rr_s=rr,
            hr_t=hr_t,
            hr_1hz=hr_1hz,
            acc_t0=float(acc_t[0]) if acc_t.size else t1,
            acc=acc,
            cadence_hz=cad_s,
            acc_fs=self.acc_fs,
            belt_t0=float(belt_t[0]) if belt_t.size else t1,
            belt=belt,
            resp_rate_bpm=np.interp(belt_t, knots_t, rate_k),
            belt_fs=self.resp.fs,
            er_estimates=tuple(er_out),
            resp_estimates=tuple(resp_out),
        )
        return hr_meas

    # -- shortcuts to the last step's raw data ----------------------------------------

    @property
    def last_rr(self) -> NDArray[np.float64]:
        """R-R intervals (s) of the last step's beats (empty before the first step)."""
        return self.last.rr_s if self.last is not None else np.empty(0)

    @property
    def last_acc(self) -> NDArray[np.float64]:
        """Accelerometer samples (n, 3), m/s², of the last step."""
        return self.last.acc if self.last is not None else np.empty((0, 3))

    @property
    def last_belt(self) -> NDArray[np.float64]:
        """Respiratory-belt samples of the last step."""
        return self.last.belt if self.last is not None else np.empty(0)

    # -- the pieces of a step -----------------------------------------------------------

    def _plant_true_hr(self, hr_meas: float) -> float:
        v = float(getattr(self.plant, "true_hr", hr_meas))
        return v if math.isfinite(v) else hr_meas

    def _advance_plant(
        self, er_hz: float, dt: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Sub-step the plant: knot times (n+1), true HR at the knots (n+1), cadence (n)."""
        n = max(1, math.ceil(dt / self.substep_s - _EPS))
        h = dt / n
        hr = np.empty(n + 1)
        cad = np.empty(n)
        hr[0] = self._hr_last
        for j in range(n):
            meas = float(self.plant.step(er_hz, h))
            hr[j + 1] = self._plant_true_hr(meas)
            c = float(getattr(self.plant, "er_true", er_hz))
            cad[j] = c if math.isfinite(c) and c >= 0 else er_hz
        knots = self.t + h * np.arange(n + 1, dtype=np.float64)
        # the session clock is kept on a 1-ns grid, so that 25 steps of 0.4 s end at
        # exactly 10 s and the 1-Hz samples fall in the windows they belong to
        t1 = round(self.t + dt, 9)
        knots[-1] = t1 if t1 > knots[-2] else self.t + dt
        return knots, hr, cad

    def _breathing_rate(
        self, knots: NDArray[np.float64], cad: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Breathing rate (breaths/min) at the knots: first-order lag to R_ss(cadence)."""
        r = self.resp
        x = np.minimum(cad / self.band[1], 1.0)
        r_ss = r.rest_bpm + (r.top_bpm - r.rest_bpm) * x
        a = np.exp(-np.diff(knots) / r.tau_s)
        out = np.empty(knots.size)
        out[0] = self._resp_rate
        for j in range(cad.size):
            out[j + 1] = r_ss[j] + (out[j] - r_ss[j]) * a[j]
        return out

    def _ensure_breaths(self, n: int) -> None:
        """Draw per-breath offsets and depths up to breath index ``n`` (in blocks)."""
        r = self.resp
        while self._offsets.size <= n + 1:
            u = self._rng_belt.normal(0.0, r.period_cv / math.sqrt(2.0), _GROW)
            d = 1.0 + r.amplitude_cv * self._rng_belt.standard_normal(_GROW)
            self._offsets = np.concatenate(
                [self._offsets, np.clip(u, -_MAX_OFFSET_CYCLES, _MAX_OFFSET_CYCLES)]
            )
            self._depths = np.concatenate([self._depths, np.clip(d, 0.2, 2.0)])

    def _warp(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Breath phase with non-accumulating timing offsets at whole nominal phases.

        The offset ``u_k`` displaces the boundary at nominal phase ``k``; in between the
        warp is linear, so its slope ``1 + u_{k+1} − u_k >= 0.4`` keeps it increasing.
        """
        if phi.size == 0:
            return phi
        self._ensure_breaths(math.ceil(float(phi[-1])) + 1)
        knots = np.arange(self._offsets.size, dtype=np.float64)
        out: NDArray[np.float64] = phi + np.interp(phi, knots, self._offsets)
        return out

    def _beats(
        self,
        grid_t: NDArray[np.float64],
        knots_t: NDArray[np.float64],
        hr_k: NDArray[np.float64],
        psi: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """IPFM beat times in ``(grid_t[0], grid_t[-1]]``, the integral carried over."""
        p = self.hrv
        hr = np.maximum(np.interp(grid_t, knots_t, hr_k), _HR_FLOOR_BPM)
        mod = 1.0 + p.rsa_frac * np.sin(2.0 * math.pi * (psi - _RSA_PHASE))
        mod += p.lf_frac * np.sin(2.0 * math.pi * p.lf_hz * grid_t + self._lf_phase)
        rate = hr * mod / 60.0
        cum = self._beat_phase + np.concatenate(
            [[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(grid_t))]
        )
        n_beats = math.floor(float(cum[-1]))
        self._beat_phase = float(cum[-1]) - n_beats
        if n_beats < 1:
            return np.empty(0, dtype=np.float64)
        out: NDArray[np.float64] = np.interp(np.arange(1, n_beats + 1), cum, grid_t)
        return out

    def _measure_hr(
        self, beats: NDArray[np.float64], t1: float, dt: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Feed the beats, emit the 1-Hz HR up to ``t1``, return it and the step's mean."""
        self._hr_stream.push_beats(beats)
        t_new, hr_new = self._hr_stream.advance(t1)
        t_all = np.concatenate([self._hr_tail_t, t_new])
        hr_all = np.concatenate([self._hr_tail, hr_new])
        w = max(dt, 1.0)
        sel = t_all > t1 - w + _EPS
        window = hr_all[sel]
        meas = float(to_control_samples(window, period=window.size)[0]) if window.size else math.nan
        # the next window reaches back at most one second before t1 (when dt < 1 s)
        keep = t_all > t1 - 1.0 - _EPS
        self._hr_tail_t, self._hr_tail = t_all[keep], hr_all[keep]
        return t_new, hr_new, meas

    def _accelerometer(
        self, t1: float, knots_t: NDArray[np.float64], cad: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Phase-continuous 3-axis samples of the step: times, acc (n, 3), cadence."""
        idx = _new_index_range(t1, self.acc_fs, self._n_acc)
        t = idx / self.acc_fs
        if t.size == 0:
            return t, np.empty((0, 3)), np.empty(0)
        j = np.clip(np.searchsorted(knots_t, t, side="right") - 1, 0, cad.size - 1)
        f = cad[j]
        # exclusive cumulative sum: the advance over a sample uses that sample's cadence
        step = 2.0 * math.pi * f / self.acc_fs
        phase = self._acc_phase + np.concatenate([[0.0], np.cumsum(step[:-1])])
        self._acc_phase = float((phase[-1] + step[-1]) % (2.0 * math.pi))
        k = np.arange(1, self._harm.size + 1, dtype=np.float64)
        arg = phase[:, None, None] * k[None, None, :] + self._acc_phases[None, :, :]
        body = self.acc_amplitude * self._gains[None, :] * (np.sin(arg) @ self._harm)
        acc = body @ self._rot.T + GRAVITY * self._rot[:, 2][None, :]
        if self._acc_noise_sd > 0:
            acc = acc + self._acc_noise_sd * self._rng_acc.standard_normal(acc.shape)
        self._n_acc += t.size
        return t, acc, f

    def _belt(self, t: NDArray[np.float64], psi: NDArray[np.float64]) -> NDArray[np.float64]:
        """Belt samples at times ``t`` with breath phase ``psi``."""
        if t.size == 0:
            return np.empty(0, dtype=np.float64)
        r = self.resp
        k = np.floor(psi).astype(np.int64)
        p = psi - k
        # psi >= phi0 - 0.3 > -1, so k + 1 >= 0 indexes the depths
        depth = self._depths[k + 1]
        breathing = self._belt_scale * depth * _breath_shape(p, r.inhale_fraction, r.harmonic2)
        drift = np.sin(2.0 * math.pi * t[:, None] * self._drift_f + self._drift_ph) @ self._drift_w
        out: NDArray[np.float64] = breathing + drift
        if self._belt_noise_sd > 0:
            out = out + self._belt_noise_sd * self._rng_noise.standard_normal(t.size)
        self._n_belt += t.size
        return out


def _phase_at(
    t: NDArray[np.float64],
    knots_t: NDArray[np.float64],
    f_k: NDArray[np.float64],
    phi_k: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Integral of a piecewise-linear frequency (cycles): exact at any time in the knots."""
    if t.size == 0:
        return t
    j = np.clip(np.searchsorted(knots_t, t, side="right") - 1, 0, knots_t.size - 2)
    h = knots_t[j + 1] - knots_t[j]
    tau = np.clip(t - knots_t[j], 0.0, None)
    slope = (f_k[j + 1] - f_k[j]) / h
    out: NDArray[np.float64] = phi_k[j] + f_k[j] * tau + 0.5 * slope * tau * tau
    return out
