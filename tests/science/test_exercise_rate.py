"""Acceptance tests of the streaming exercise-rate estimator.

Every reference below is the *known true cadence* that the synthetic accelerometer
(``cardiopace.sim.accelerometer``) was generated from: fundamental at the cadence plus
harmonics with random phases, axes mixed by a random rotation, white noise at the stated
SNR (full band, rhythmic power over noise power). The true cadence of an output at time t
is the trajectory's value at the sample ``round(t * fs)`` (the last sample it used).

Definitions used throughout:

- *locked* (lock time): the first output from which all later outputs, until the next
  cadence step or the end, are within 3 % of the true cadence (5 % in the 0-dB lock
  test); the lock time is its time minus the start (or the step) time.
- *after lock* statistics: outputs from 5 s after the start (the lock-time requirement).
- *octave error*: an output whose ratio to the truth is outside [0.7, 1.4] (near ½ or 2).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.exercise_rate import CHANNELS, ErEstimate, ErEstimator, estimate_er
from cardiopace.science.presets import exercise_spec
from cardiopace.sim.accelerometer import (
    cadence_constant,
    cadence_ramp,
    cadence_steps,
    synth_rest_acc,
    synth_rhythmic_acc,
)

FS = 50.0
EXERCISES = ("walking", "cycling", "rowing")
FRACTIONS = (0.02, 0.5, 0.98)  # band edges and middle: f = lo + frac (hi - lo)


def _band(name: str) -> tuple[float, float]:
    return exercise_spec(name).band


def _run(acc: NDArray[np.float64], band: tuple[float, float]) -> list[ErEstimate]:
    return ErEstimator(FS, band).push(acc)


def _arrays(
    out: list[ErEstimate], cadence: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    t = np.array([o.t for o in out])
    er = np.array([o.er_hz for o in out])
    locked = np.array([o.locked for o in out])
    truth = cadence[np.round(t * FS).astype(int)]
    return t, er, truth, locked


def _lock_time(
    t: NDArray[np.float64],
    er: NDArray[np.float64],
    truth: NDArray[np.float64],
    t0: float,
    t1: float,
    tol: float = 0.03,
) -> float:
    """Seconds from t0 to the first output after which all outputs before t1 are within tol."""
    sel = np.flatnonzero((t >= t0) & (t < t1))
    ok = np.abs(er[sel] - truth[sel]) <= tol * truth[sel]
    bad = np.flatnonzero(~ok)
    if bad.size == 0:
        return float(t[sel[0]] - t0)
    if bad[-1] == sel.size - 1:
        return float("inf")
    return float(t[sel[bad[-1] + 1]] - t0)


def _constant_runs(
    snr_db: float, harmonics: tuple[float, ...] = (1.0, 0.5, 0.25)
) -> Iterator[tuple[str, float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """(exercise, f, t, er, truth) for constant cadences at band edges and middle, 3 seeds."""
    for name in EXERCISES:
        lo, hi = _band(name)
        for frac in FRACTIONS:
            f = lo + frac * (hi - lo)
            for seed in range(3):
                rng = np.random.default_rng([seed, int(frac * 100), len(name), int(snr_db)])
                rec = synth_rhythmic_acc(
                    cadence_constant(f, 30.0, FS), FS, rng, snr_db=snr_db, harmonics=harmonics
                )
                t, er, truth, _ = _arrays(_run(rec.acc, (lo, hi)), rec.cadence_hz)
                yield name, f, t, er, truth


def _step_sequences(lo: float, hi: float) -> tuple[list[float], ...]:
    """20 % steps up and down from and back to each band edge, and around mid-band."""
    mid = 0.5 * (lo + hi)
    return (
        [lo, 1.2 * lo, 1.44 * lo, 1.2 * lo, lo],
        [hi, hi / 1.2, hi / 1.44, hi / 1.2, hi],
        [mid, 1.2 * mid, mid, mid / 1.2, mid],
    )


def _octave_rate(ratios: NDArray[np.float64]) -> float:
    return float(np.mean((ratios < 0.7) | (ratios > 1.4)))


# -- accuracy, lock and octave errors at constant cadence ----------------------------------


def test_constant_cadence_10db_accuracy_lock_and_octaves() -> None:
    # reference: the generator's constant true cadence, 3 exercises x 3 cadences x 3 seeds
    errs, ratios = [], []
    for name, f, t, er, truth in _constant_runs(10.0):
        lock = _lock_time(t, er, truth, 0.0, np.inf)
        assert lock <= 5.0, f"{name} at {f:.3f} Hz locked after {lock} s (> 5 s)"
        after = t >= 5.0
        errs.append(np.abs(er[after] - truth[after]) / truth[after])
        ratios.append(er[after] / truth[after])
    e = np.concatenate(errs)
    assert np.median(e) <= 0.01
    assert np.percentile(e, 95) <= 0.03
    assert _octave_rate(np.concatenate(ratios)) <= 0.005


def test_constant_cadence_0db_looser_bounds() -> None:
    # reference: the generator's constant true cadence, SNR 0 dB (noise power = signal power)
    # At 0 dB we assert looser, statistical bounds instead of the strict 3 % lock: median
    # error <= 1 %, 95th percentile <= 5 %, >= 97 % of outputs from 5 s on within 5 %, and
    # octave errors <= 0.5 %. (Measured: median 0.5 %, p95 2.0 %, 100 % within 5 %.)
    errs, ratios = [], []
    for _name, _f, t, er, truth in _constant_runs(0.0):
        after = t >= 5.0
        errs.append(np.abs(er[after] - truth[after]) / truth[after])
        ratios.append(er[after] / truth[after])
    e = np.concatenate(errs)
    assert np.median(e) <= 0.01
    assert np.percentile(e, 95) <= 0.05
    assert np.mean(e <= 0.05) >= 0.97
    assert _octave_rate(np.concatenate(ratios)) <= 0.005


def test_0db_starts_and_20_percent_steps_lock_within_5s_at_5_percent() -> None:
    # reference: the generator's true cadence at SNR 0 dB (noise power = signal power).
    # Lock as defined at the top with a 5 % tolerance: every output from the lock until
    # the end (start) or the next step is within 5 % of the truth. Grid: 3 exercises x
    # 3 cadences (band edges and middle) x 3 seeds from rest, 30 s each; and the 20 %
    # steps of test_twenty_percent_steps_lock_within_5s, 15 s per level, x 3 seeds. Seeds
    # are distinct from the other tests'. At least 95 % of the starts and of the steps must
    # lock within 5 s. The steps include those back to each band edge (down to the
    # bottom of the band, the hardest). (Measured: 100 % and 97 %; 100 % and 98 % on
    # seeds 3-9. Before the continuous AMDF window, the submultiple-only dip choice and
    # the vector-anchored fusion: 70 % and 89 % of the steps without the returns to the
    # edges, from isolated late excursions and octave re-locks.)
    starts, steps = [], []
    for name in EXERCISES:
        lo, hi = _band(name)
        for frac in FRACTIONS:
            f = lo + frac * (hi - lo)
            for seed in range(3):
                rng = np.random.default_rng([seed, int(frac * 100), len(name), 0, 5])
                rec = synth_rhythmic_acc(cadence_constant(f, 30.0, FS), FS, rng, snr_db=0.0)
                t, er, truth, _ = _arrays(_run(rec.acc, (lo, hi)), rec.cadence_hz)
                starts.append(_lock_time(t, er, truth, 0.0, np.inf, tol=0.05))
        for k, levels in enumerate(_step_sequences(lo, hi)):
            for seed in range(3):
                cad = cadence_steps(levels, 15.0, FS)
                rng = np.random.default_rng([k, seed, 7, 0])
                rec = synth_rhythmic_acc(cad, FS, rng, snr_db=0.0)
                t, er, truth, _ = _arrays(_run(rec.acc, (lo, hi)), cad)
                for i in range(1, len(levels)):
                    steps.append(_lock_time(t, er, truth, i * 15.0, (i + 1) * 15.0, tol=0.05))
    assert len(starts) == 27 and len(steps) == 108
    assert np.mean(np.array(starts) <= 5.0) >= 0.95, sorted(starts)[-5:]
    assert np.mean(np.array(steps) <= 5.0) >= 0.95, sorted(steps)[-5:]


def test_strong_second_harmonic_does_not_halve_the_period() -> None:
    # reference: true cadence; the 2nd harmonic is 1.5 x the fundamental, so the AMDF has a
    # deep dip at T/2 (the classic "too high" octave error), at 10 dB
    ratios = []
    for name, f, t, er, truth in _constant_runs(10.0, harmonics=(1.0, 1.5, 0.5)):
        after = t >= 5.0
        ratios.append(er[after] / truth[after])
        assert np.median(np.abs(er[after] / truth[after] - 1.0)) <= 0.01, (name, f)
    assert _octave_rate(np.concatenate(ratios)) <= 0.005


# -- steps and ramps ------------------------------------------------------------------------


@pytest.mark.parametrize("name", EXERCISES)
def test_twenty_percent_steps_lock_within_5s(name: str) -> None:
    # reference: the piecewise-constant true cadence, 15 s per level, 10 dB, 4 seeds: 20 %
    # steps away from each band edge and back to it (down to the very bottom of the band,
    # the slowest case: 3.7 s periods for rowing), and around mid-band. Every level,
    # including the first (the start), must lock within 5 s at 3 % (definition at the top).
    # (Measured: at most 4.78 s on these seeds; on seeds 4-11, 358 of 360 levels within
    # 5 s, the other two 5.18 s, both steps down to the rowing bottom, the method's limit
    # there. Before the tapered 5.8-s window such steps took 5.2-5.6 s.)
    lo, hi = _band(name)
    seg = 15.0
    errs = []
    for k, levels in enumerate(_step_sequences(lo, hi)):
        for seed in range(4):
            rng = np.random.default_rng([k, seed, 7])
            cad = cadence_steps(levels, seg, FS)
            rec = synth_rhythmic_acc(cad, FS, rng, snr_db=10.0)
            t, er, truth, _ = _arrays(_run(rec.acc, (lo, hi)), cad)
            for i in range(len(levels)):
                t0 = i * seg
                lock = _lock_time(t, er, truth, t0, t0 + seg)
                assert lock <= 5.0, f"{levels}, seed {seed}: level {i} locked after {lock} s"
                sel = (t >= t0 + 5.0) & (t < t0 + seg)
                errs.append(np.abs(er[sel] - truth[sel]) / truth[sel])
    e = np.concatenate(errs)
    assert np.median(e) <= 0.01
    assert np.percentile(e, 95) <= 0.03


@pytest.mark.parametrize("name", EXERCISES)
def test_ramps_across_the_band(name: str) -> None:
    # reference: the linear true cadence ramp lo -> hi and hi -> lo over 600 s, 10 dB.
    # The estimator lags a ramp by about 2.5 s (walking) to 3 s (rowing), so
    # the error grows with the ramp rate: 600 s across the band is an incremental test
    # (about 0.5 %/s relative at the bottom of the walking band). Faster ramps are worse:
    # over 120 s the median error is about 2.5 % (see the ErEstimator docstring).
    lo, hi = _band(name)
    errs = []
    for k, (f0, f1) in enumerate(((lo, hi), (hi, lo))):
        cad = cadence_ramp(f0, f1, 600.0, FS)
        rec = synth_rhythmic_acc(cad, FS, np.random.default_rng([k, 11]), snr_db=10.0)
        t, er, truth, _ = _arrays(_run(rec.acc, (lo, hi)), cad)
        assert _lock_time(t, er, truth, 0.0, 60.0) <= 5.0
        after = t >= 5.0
        errs.append(np.abs(er[after] - truth[after]) / truth[after])
    e = np.concatenate(errs)
    assert np.median(e) <= 0.01
    assert np.percentile(e, 95) <= 0.03


# -- rest -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", EXERCISES)
def test_rest_is_reported_as_rest(name: str) -> None:
    # reference: no rhythmic movement (gravity with slow posture drift plus white noise);
    # the true cadence is 0, so >= 99 % of outputs after 2 s must be er 0 and not locked
    band = _band(name)
    for seed, (noise_sd, drift_deg) in enumerate(((0.01, 0.0), (0.05, 10.0), (0.5, 30.0))):
        rec = synth_rest_acc(
            int(60 * FS),
            FS,
            np.random.default_rng([seed, 3]),
            noise_sd=noise_sd,
            drift_deg=drift_deg,
        )
        out = _run(rec.acc, band)
        t = np.array([o.t for o in out])
        after = t >= 2.0
        er = np.array([o.er_hz for o in out])[after]
        locked = np.array([o.locked for o in out])[after]
        assert np.mean((er == 0.0) & ~locked) >= 0.99


def test_rest_then_exercise_then_rest() -> None:
    # reference: rest 20 s (truth 0), cycling at 1.0 Hz for 30 s, rest 20 s
    rng = np.random.default_rng(21)
    rest1 = synth_rest_acc(int(20 * FS), FS, rng, rotation=None).acc
    move = synth_rhythmic_acc(cadence_constant(1.0, 30.0, FS), FS, rng, rotation=None).acc
    rest2 = synth_rest_acc(int(20 * FS), FS, rng, rotation=None).acc
    t, er = estimate_er(np.concatenate([rest1, move, rest2]), FS, _band("cycling"))
    assert np.all(er[(t >= 2.0) & (t < 20.0)] == 0.0)
    moving = (t >= 25.0) & (t < 50.0)
    assert np.all(np.abs(er[moving] - 1.0) <= 0.03)
    assert np.all(er[t >= 56.0] == 0.0)


# -- invariance, streaming, properties ------------------------------------------------------


@pytest.mark.parametrize("name", EXERCISES)
def test_axis_invariance(name: str) -> None:
    # reference: the same body-frame movement (on one body axis) rotated onto sensor x, y
    # or z by a permutation matrix, same phases and noise; true cadence at mid-band
    lo, hi = _band(name)
    f = 0.5 * (lo + hi)
    perms = (np.eye(3), np.eye(3)[[1, 2, 0]], np.eye(3)[[2, 0, 1]])
    ests = []
    for perm in perms:
        assert np.argmax(np.abs(perm[:, 0])) in (0, 1, 2)
        rec = synth_rhythmic_acc(
            cadence_constant(f, 30.0, FS),
            FS,
            np.random.default_rng(5),
            axis_gains=(1.0, 0.0, 0.0),
            rotation=perm,
            snr_db=10.0,
        )
        t, er, truth, locked = _arrays(_run(rec.acc, (lo, hi)), rec.cadence_hz)
        after = t >= 5.0
        assert np.all(locked[after])
        assert np.median(np.abs(er[after] / truth[after] - 1.0)) <= 0.01
        ests.append(er[after])
    for other in ests[1:]:
        assert np.median(np.abs(other - ests[0])) / f <= 0.005
        assert np.max(np.abs(other - ests[0])) / f <= 0.03


def test_streaming_equals_batch_exactly() -> None:
    # reference: the batch call on the same samples (chunking must not matter at all)
    cad = cadence_steps([0.5, 0.6, 1.2, 1.0], 10.0, FS)
    rng = np.random.default_rng(9)
    acc = np.concatenate(
        [synth_rhythmic_acc(cad, FS, rng, snr_db=0.0).acc, synth_rest_acc(500, FS, rng).acc]
    )
    band = _band("walking")
    batch = ErEstimator(FS, band).push(acc)
    for chunk_seed in range(3):
        crng = np.random.default_rng(chunk_seed)
        est = ErEstimator(FS, band)
        stream: list[ErEstimate] = []
        i = 0
        while i < acc.shape[0]:
            n = int(crng.choice([0, 1, 2, 7, 10, 33, 250, 1000]))
            stream.extend(est.push(acc[i : i + n]))
            i += n
        assert len(stream) == len(batch)
        np.testing.assert_array_equal([o.t for o in stream], [o.t for o in batch])
        np.testing.assert_array_equal([o.er_hz for o in stream], [o.er_hz for o in batch])
        np.testing.assert_array_equal([o.locked for o in stream], [o.locked for o in batch])
        np.testing.assert_array_equal([o.periods_s for o in stream], [o.periods_s for o in batch])
        np.testing.assert_array_equal([o.clarity for o in stream], [o.clarity for o in batch])
    t, er = estimate_er(acc, FS, band)
    np.testing.assert_array_equal(er, [o.er_hz for o in batch])
    np.testing.assert_array_equal(t, [o.t for o in batch])


def test_output_rate_and_time_stamps() -> None:
    # reference: one output per 0.2-s hop (10 samples at 50 Hz); t is the last sample's time
    est = ErEstimator(FS, _band("rowing"))
    out = est.push(np.zeros((1000, 3)))
    assert est.hop_samples == 10
    assert len(out) == 100
    np.testing.assert_allclose([o.t for o in out], (np.arange(1, 101) * 10 - 1) / FS)
    assert all(o.er_hz == 0.0 and not o.locked for o in out)
    assert len(CHANNELS) == 4
    est.reset()
    assert len(est.push(np.zeros((9, 3)))) == 0


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 1500),
    f=st.floats(0.05, 5.0),
    amp=st.floats(0.0, 1e3),
    noise=st.floats(0.0, 1e3),
    exercise=st.sampled_from(EXERCISES),
)
def test_output_in_band_or_zero_for_any_signal(
    seed: int, n: int, f: float, amp: float, noise: float, exercise: str
) -> None:
    # reference: the band itself: every output is 0.0 or inside it, never NaN
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    acc = amp * np.sin(2 * np.pi * f * t)[:, None] * rng.normal(size=3)[None, :]
    acc = acc + noise * rng.standard_normal((n, 3)) + rng.normal(scale=10.0, size=3)
    spikes = rng.random((n, 3)) < 0.01
    acc[spikes] += rng.normal(scale=1e3, size=int(spikes.sum()))
    lo, hi = _band(exercise)
    for o in ErEstimator(FS, (lo, hi)).push(acc):
        assert np.isfinite(o.er_hz)
        assert o.er_hz == 0.0 or lo <= o.er_hz <= hi
        assert o.locked == (o.er_hz != 0.0)


@settings(max_examples=30, deadline=None)
@given(
    acc=hnp.arrays(
        np.float64,
        st.tuples(st.integers(0, 400), st.just(3)),
        elements=st.floats(-1e6, 1e6, allow_nan=False),
    )
)
def test_arbitrary_finite_input_gives_band_or_zero(acc: NDArray[np.float64]) -> None:
    # reference: the band itself (arbitrary finite values, constant runs, extremes)
    lo, hi = _band("walking")
    t, er = estimate_er(np.tile(acc, (3, 1)), FS, (lo, hi))
    assert t.shape == er.shape
    assert np.all(np.isfinite(er))
    assert np.all((er == 0.0) | ((er >= lo) & (er <= hi)))


# -- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fs": 0.0}, "fs"),
        ({"fs": -50.0}, "fs"),
        ({"fs": float("nan")}, "fs"),
        ({"band": (1.4, 0.36)}, "band"),
        ({"band": (0.0, 1.0)}, "band"),
        ({"band": (-1.0, 1.0)}, "band"),
        ({"band": (0.36, 10.0)}, "band"),
        ({"band": (0.001, 1.0)}, "band"),
        ({"band": (0.36,)}, "band"),
        ({"hop_s": 0.0}, "hop_s"),
        ({"hop_s": 5.0}, "hop_s"),
        ({"span_s": 0.5}, "span_s"),
        ({"cutoff_hz": 1.0}, "cutoff_hz"),
        ({"on_threshold": 1.5}, "on_threshold"),
        ({"off_threshold": 0.6}, "off_threshold"),
        ({"off_hops": 0}, "off_hops"),
    ],
)
def test_bad_parameters_raise(kwargs: dict[str, object], match: str) -> None:
    # reference: the documented ranges of ErEstimator's parameters
    with pytest.raises(InvalidInputError, match=match):
        ErEstimator(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((10, 2)),
        np.zeros(30),
        np.zeros((10, 3, 1)),
        np.array([[0.0, np.nan, 0.0]]),
        np.array([[0.0, np.inf, 0.0]]),
        [["a", "b", "c"]],
    ],
)
def test_bad_samples_raise(bad: object) -> None:
    # reference: push / estimate_er accept only finite (n, 3) arrays
    with pytest.raises(InvalidInputError, match="samples"):
        ErEstimator().push(bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="acc"):
        estimate_er(bad)  # type: ignore[arg-type]


def test_for_exercise_uses_the_preset_band() -> None:
    # reference: presets.exercise_spec("rowing").band == (0.27, 0.666) Hz
    est = ErEstimator.for_exercise("rowing")
    assert est.band == (0.27, 0.666)
    d_lo, d_hi = est.lag_range
    assert d_lo <= FS / 0.666 and d_hi >= FS / 0.27
    with pytest.raises(InvalidInputError, match="exercise"):
        ErEstimator.for_exercise("swimming")


def test_noise_free_single_axis_and_constant_axes() -> None:
    # reference: a pure 1.0 Hz sine on x, y exactly 0 and z exactly gravity (no noise): the
    # constant axes have rounding-level AMDFs and must not vote (they once pulled ER to 1.06)
    t = np.arange(1500) / FS
    acc = np.stack([np.sin(2 * np.pi * 1.0 * t), 0 * t, 0 * t + 9.8], axis=1)
    out = ErEstimator.for_exercise("cycling").push(acc)
    late = [o for o in out if o.t >= 5.0]
    assert all(o.locked and abs(o.er_hz - 1.0) <= 0.002 for o in late)
    assert all(type(o.er_hz) is float for o in out)
    assert np.isnan(late[-1].periods_s[1]) and np.isnan(late[-1].periods_s[2])


def _random_jerks(
    n: int, rng: np.random.Generator, per_10min: float, shape: str
) -> NDArray[np.float64]:
    """Isolated transients: Poisson times, 0.5-s bumps of 1-3 m/s², random sign and axis.

    ``shape`` 'sine' is a half-sine of 0.5 s, 'gauss' a Gaussian of SD 0.5/6 s centred in
    its 0.5 s. No two bumps are related: there is no rhythm in the signal.
    """
    t = np.arange(n) / FS
    acc = np.zeros((n, 3))
    for t0 in rng.uniform(0.0, n / FS, rng.poisson(per_10min * n / FS / 600.0)):
        amp = rng.uniform(1.0, 3.0) * rng.choice([-1.0, 1.0])
        axis = int(rng.integers(3))
        if shape == "sine":
            sel = (t >= t0) & (t < t0 + 0.5)
            acc[sel, axis] += amp * np.sin(np.pi * (t[sel] - t0) / 0.5)
        else:
            acc[:, axis] += amp * np.exp(-0.5 * ((t - t0 - 0.25) / (0.5 / 6.0)) ** 2)
    return acc


@pytest.mark.parametrize("name", EXERCISES)
@pytest.mark.parametrize("per_10min", [30, 60, 120, 200])
def test_random_jerks_at_rest_are_not_a_rhythm(name: str, per_10min: int) -> None:
    # reference: no rhythmic movement (true cadence 0): gravity on z plus 0.05 m/s² white
    # noise (no drift, no rotation) plus random jerks (_random_jerks), 120 s per run,
    # half-sine and Gaussian bumps x seeds 0-2 (rng [seed, per_10min, len(name),
    # len(shape)]). Pooled over the 6 runs, >= 99 % of the outputs after 2 s must be
    # er 0 and not locked. (Before the split-window lock check the rowing band was
    # locked for 5.7-15.7 % of these outputs, walking and cycling 0-2.1 %; after it, at
    # most 0.99 % (rowing at 120 and 200 per 10 min): the 99 % has little margin.)
    band = _band(name)
    ok = []
    for shape in ("sine", "gauss"):
        for seed in range(3):
            rng = np.random.default_rng([seed, per_10min, len(name), len(shape)])
            n = int(120 * FS)
            rest = synth_rest_acc(n, FS, rng, noise_sd=0.05, drift_deg=0.0, rotation=None)
            out = _run(rest.acc + _random_jerks(n, rng, per_10min, shape), band)
            after = np.array([o.t for o in out]) >= 2.0
            ok.append(np.array([o.er_hz == 0.0 and not o.locked for o in out])[after])
    assert np.mean(np.concatenate(ok)) >= 0.99
