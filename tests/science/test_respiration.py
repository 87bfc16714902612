"""Tests of the respiratory-rate estimator (cardiopace.science.respiration).

The reference for every accuracy test is the synthetic belt's known true rate: the
trajectory passed to :func:`cardiopace.sim.respiration_belt.belt_waveform` (expected: the
generator's ``rate_bpm``, tolerance +-1 breath/min, the acceptance criterion of the task).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.respiration import BAND_BPM, RespEstimate, RespRateEstimator, resp_rate
from cardiopace.sim.respiration_belt import belt_waveform, rate_profile

FS = 25.0
TOL_BPM = 1.0


def _as_tuples(est: list[RespEstimate]) -> list[tuple[float, float, float, bool, float]]:
    return [(e.t, e.breaths_per_min, e.quality, e.valid, e.window_s) for e in est]


def _assert_same(a: list[RespEstimate], b: list[RespEstimate]) -> None:
    # exact equality, NaN == NaN
    assert len(a) == len(b)
    for x, y in zip(_as_tuples(a), _as_tuples(b), strict=True):
        np.testing.assert_array_equal(np.array(x, dtype=float), np.array(y, dtype=float))


def _needed_window_s(bpm: float) -> float:
    # the estimator's window: 6 breaths, clipped to [30, 60] s (module docstring)
    return min(max(6.0 * 60.0 / bpm, 30.0), 60.0)


# --- accuracy on constant rates --------------------------------------------------------


@pytest.mark.parametrize("snr_db", [10.0, 0.0])
def test_constant_rates_within_one_bpm(snr_db: float) -> None:
    # 6..40 breaths/min in steps of 1, three seeds each, drift as large as the breathing
    # (drift_ratio 1), 8 % period and 15 % depth variability (generator defaults)
    worst = 0.0
    for bpm in np.arange(6.0, 40.5, 1.0):
        for seed in range(3):
            w = belt_waveform(rate_profile([(0.0, bpm)], 120.0, FS), FS, rng=seed, snr_db=snr_db)
            out = RespRateEstimator(fs=FS).push(w.signal)
            assert [e.t for e in out] == [10.0 * k for k in range(1, 13)]
            for e in out:
                if not e.valid and e.window_s > e.t:
                    continue  # the window the rate asks for has not filled yet
                # measured once the window has filled; expected: generator's true rate
                assert e.valid, (bpm, seed, e)
                err = abs(e.breaths_per_min - bpm)
                assert err <= TOL_BPM, (bpm, seed, e)
                worst = max(worst, err)
            # every estimate from 60 s (the longest window) on is valid
            assert all(e.valid for e in out if e.t >= 60.0), (bpm, seed)
            if bpm >= 12.0:  # 30 s suffices from 12 breaths/min
                assert all(e.valid for e in out if e.t >= 30.0), (bpm, seed)
    print(f"snr {snr_db} dB: max abs error {worst:.2f} breaths/min")


@pytest.mark.parametrize("bpm", [6.0, 7.0, 8.0, 10.0])
def test_slow_rates_with_large_drift(bpm: float) -> None:
    # slow breathing is where the drift hurts: drift three times the breathing, at 5 dB
    for seed in range(3):
        w = belt_waveform(
            rate_profile([(0.0, bpm)], 150.0, FS), FS, rng=10 + seed, snr_db=5.0, drift_ratio=3.0
        )
        t, est = resp_rate(w.signal, FS)
        sel = t >= 60.0
        assert np.all(np.abs(est[sel] - bpm) <= TOL_BPM), (seed, est[sel])


def test_strong_harmonic_is_not_taken_for_the_rate() -> None:
    # short sharp inhalation and a strong second harmonic; expected: the fundamental
    for bpm in (6.0, 12.0, 25.0):
        w = belt_waveform(
            rate_profile([(0.0, bpm)], 120.0, FS), FS, rng=3, inhale_fraction=0.25, harmonic2=0.4
        )
        t, est = resp_rate(w.signal, FS)
        assert np.all(np.abs(est[t >= 60.0] - bpm) <= TOL_BPM), (bpm, est)


def test_large_offset_and_other_fs() -> None:
    w = belt_waveform(rate_profile([(0.0, 18.0)], 90.0, 10.0), 10.0, rng=4, offset=2.5e3)
    t, est = resp_rate(w.signal, 10.0)
    assert np.all(np.abs(est[t >= 30.0] - 18.0) <= TOL_BPM)


# --- step response ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("before", "after"),
    [(12.0, 20.0), (20.0, 12.0), (6.0, 15.0), (15.0, 6.0), (10.0, 30.0), (40.0, 6.0), (25.0, 35.0)],
)
def test_step_settles_within_window_plus_update(before: float, after: float) -> None:
    # Stated (module docstring): within +-1 breath/min of the new rate no later than
    # W + update_s after the step, W the window the new rate needs (30 s at >= 12
    # breaths/min, 60 s at 6). Observed on these belts: at most 30 s and 52.5 s.
    # Steps at three phases of the 10-s update grid; expected: generator's true rate.
    for seed, t_step in ((0, 120.0), (1, 123.0), (2, 127.5)):
        w = belt_waveform(
            rate_profile([(0.0, before), (t_step, after)], 260.0, FS, hold=True),
            FS,
            rng=seed,
            snr_db=5.0,
        )
        out = RespRateEstimator(fs=FS).push(w.signal)
        for e in out:
            if 60.0 <= e.t <= t_step:
                assert e.valid and abs(e.breaths_per_min - before) <= TOL_BPM, e
        bound = _needed_window_s(after) + 10.0
        late = [e for e in out if e.t >= t_step + bound]
        assert late
        for e in late:
            assert e.valid and abs(e.breaths_per_min - after) <= TOL_BPM, (t_step, e)
        settled = [
            e.t - t_step
            for k, e in enumerate(out)
            if e.t > t_step
            and all(x.valid and abs(x.breaths_per_min - after) <= TOL_BPM for x in out[k:])
        ]
        print(f"{before}->{after} step at {t_step}: settled after {settled[0]:.1f} s")


# --- no breathing ----------------------------------------------------------------------


@pytest.mark.parametrize("level", [0.0, 3.7, -1e6])
def test_flat_input_is_invalid(level: float) -> None:
    out = RespRateEstimator(fs=FS).push(np.full(int(120 * FS), level))
    assert len(out) == 12
    assert all(not e.valid and math.isnan(e.breaths_per_min) for e in out)


def test_white_noise_is_invalid() -> None:
    for seed in range(10):
        x = np.random.default_rng(100 + seed).standard_normal(int(150 * FS))
        out = RespRateEstimator(fs=FS).push(x)
        assert all(not e.valid for e in out), seed


def test_rates_outside_band_are_invalid_not_misreported() -> None:
    # 3 breaths/min has its second harmonic at 6; 70 is above the band
    for bpm in (3.0, 70.0):
        w = belt_waveform(rate_profile([(0.0, bpm)], 150.0, FS), FS, rng=0)
        _, est = resp_rate(w.signal, FS)
        assert np.all(np.isnan(est)), (bpm, est)


# --- streaming == batch ----------------------------------------------------------------


def test_streaming_equals_batch_for_any_chunking() -> None:
    w = belt_waveform(rate_profile([(0.0, 8.0), (80.0, 22.0), (140.0, 14.0)], 200.0, FS), FS, rng=7)
    batch = RespRateEstimator(fs=FS).push(w.signal)
    rng = np.random.default_rng(0)
    for _ in range(5):
        est = RespRateEstimator(fs=FS)
        got: list[RespEstimate] = []
        i = 0
        while i < w.signal.size:
            n = int(rng.choice([0, 1, 2, 7, 250, 251, 999]))
            got += est.push(w.signal[i : i + n])
            i += n
        _assert_same(got, batch)
        assert est.n_samples == w.signal.size
    t, bpm = resp_rate(w.signal, FS)
    np.testing.assert_array_equal(t, [e.t for e in batch])
    np.testing.assert_array_equal(bpm, [e.breaths_per_min for e in batch])


def test_bad_push_leaves_state_unchanged() -> None:
    w = belt_waveform(rate_profile([(0.0, 15.0)], 60.0, FS), FS, rng=1)
    ref = RespRateEstimator(fs=FS).push(w.signal)
    est = RespRateEstimator(fs=FS)
    got = est.push(w.signal[:600])
    with pytest.raises(InvalidInputError):
        est.push(np.array([1.0, np.nan]))
    got += est.push(w.signal[600:])
    _assert_same(got, ref)


# --- bad input -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "samples",
    [
        np.array([0.0, np.nan, 1.0]),
        np.array([0.0, np.inf]),
        np.zeros((10, 2)),
        np.array([1e101]),
        "belt",
    ],
)
def test_bad_samples_raise(samples: object) -> None:
    with pytest.raises(InvalidInputError):
        RespRateEstimator(fs=FS).push(samples)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError):
        resp_rate(samples, FS)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fs": 0.0},
        {"fs": -25.0},
        {"fs": 2.0},
        {"fs": float("nan")},
        {"fs": 5000.0},
        {"update_s": 0.0},
        {"window_s": 5.0},
        {"window_s": 40.0, "long_window_s": 30.0},
        {"min_cycles": 0.0},
        {"min_quality": 1.5},
    ],
)
def test_bad_parameters_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidInputError):
        RespRateEstimator(**kwargs)


def test_fs_message_names_argument_and_range() -> None:
    with pytest.raises(InvalidInputError, match=r"fs must satisfy 2\.0 < fs <= 1000\.0 Hz"):
        resp_rate(np.zeros(100), 0.0)


def test_empty_push() -> None:
    est = RespRateEstimator(fs=FS)
    assert est.push([]) == []
    t, bpm = resp_rate([], FS)
    assert t.size == 0 and bpm.size == 0


# --- property --------------------------------------------------------------------------

_FS_PROP = 4.0  # low rate so that hypothesis can afford several windows


@settings(max_examples=60, deadline=None)
@given(
    x=hnp.arrays(
        np.float64,
        st.integers(0, 1200),
        elements=st.floats(-1e100, 1e100, allow_nan=False, allow_infinity=False),
    ),
    cut=st.integers(0, 1200),
)
def test_any_finite_input_gives_in_band_or_invalid(x: np.ndarray, cut: int) -> None:
    est = RespRateEstimator(fs=_FS_PROP)
    out = est.push(x[:cut]) + est.push(x[cut:])
    for e in out:
        assert math.isfinite(e.t)
        assert 0.0 <= e.quality <= 1.0
        if e.valid:
            assert math.isfinite(e.breaths_per_min)
            assert BAND_BPM[0] <= e.breaths_per_min <= BAND_BPM[1]
        else:
            assert math.isnan(e.breaths_per_min)
    _assert_same(out, RespRateEstimator(fs=_FS_PROP).push(x))
