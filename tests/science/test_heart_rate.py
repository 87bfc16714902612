"""Tests of cardiopace.science.heart_rate.

References: beats are generated from a known HR trajectory (IPFM, sim/rr_intervals.py),
so the true HR is known; artefacts are inserted at known places, so the rejection count
is known.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.heart_rate import (
    HeartRateStream,
    hr_from_beats,
    hr_from_rr,
    to_control_samples,
)
from cardiopace.sim.rr_intervals import beat_times_from_hr


def test_constant_rr_gives_exact_hr() -> None:
    # expected: 60 / 0.8 s = 75 bpm, by definition
    s = hr_from_rr(np.full(100, 0.8))
    assert s.n_rejected == 0
    np.testing.assert_allclose(s.hr, 75.0)
    assert s.t[0] == 1.0 and np.all(np.diff(s.t) == 1.0)


def test_tracks_a_slow_ramp_within_one_bpm() -> None:
    # reference: the HR trajectory that generated the beats (70 -> 130 bpm over 5 min);
    # the causal 2-s average of a beat-held HR lags by about one beat plus 0.5 s
    fs = 200.0
    t = np.arange(0, 300, 1 / fs)
    hr_true = 70 + 60 * t / 300
    beats = beat_times_from_hr(hr_true, fs)
    s = hr_from_beats(beats, t0=0.0)
    truth = np.interp(s.t - 1.0, t, hr_true)  # the lag noted above, ~1 s
    ok = s.t > 5
    assert s.n_rejected == 0
    assert np.max(np.abs(s.hr[ok] - truth[ok])) < 1.0


def test_missed_and_extra_beats_are_rejected_and_counted() -> None:
    rr = np.full(200, 0.75)  # 80 bpm
    rr_bad = list(rr)
    # a missed beat at 50: two intervals merge into 1.5 s (one interval, one rejection)
    rr_bad[50:52] = [1.5]
    # an extra beat at 120: one interval splits into 0.3 + 0.45 (two rejections)
    rr_bad[119:120] = [0.3, 0.45]
    # an out-of-range interval at 170: 2.5 s replaces 0.75 s (range rule)
    rr_bad[169] = 2.5
    s = hr_from_rr(rr_bad)
    assert s.rejected_jump == 3
    assert s.rejected_range == 1
    assert s.n_beats == len(rr_bad)
    valid = ~np.isnan(s.hr)
    # every reported HR is the true 80 bpm: no artefact leaked into the output
    np.testing.assert_allclose(s.hr[valid], 80.0)
    assert valid.mean() > 0.98


def test_sustained_change_of_rhythm_is_accepted_after_four_beats() -> None:
    # 70 bpm then an abrupt, sustained 105 bpm (a 33 % shorter interval): the first
    # three new intervals are rejected as jumps, then the median has moved
    rr = np.concatenate([np.full(30, 60 / 70), np.full(30, 60 / 105)])
    s = hr_from_rr(rr)
    assert s.rejected_jump == 3
    assert s.hr[-1] == pytest.approx(105.0)


def test_dropout_gives_missing_samples_not_invented_ones() -> None:
    beats = np.concatenate([np.arange(1, 20, 1.0), np.arange(30, 50, 1.0)])  # 10-s gap
    s = HeartRateStream(t0=0.0)
    s.push_beats(beats)
    t, hr = s.advance(49.0)
    gap = (t > 19 + 3) & (t < 30)
    assert np.all(np.isnan(hr[gap]))
    assert np.all(np.isfinite(hr[(t > 32)]))


def test_streaming_equals_batch() -> None:
    rng = np.random.default_rng(7)
    fs = 100.0
    hr_true = 90 + 20 * np.sin(np.arange(0, 600, 1 / fs) * 2 * np.pi / 200)
    beats = beat_times_from_hr(hr_true, fs, rsa_frac=0.05, lf_frac=0.03, rng=rng)
    beats = np.delete(beats, [100, 250, 400])  # missed beats, to exercise rejection
    batch = hr_from_beats(beats, t0=0.0)
    s = HeartRateStream(t0=0.0)
    ts, hrs = [], []
    i = 0
    while i < beats.size:
        n = int(rng.integers(1, 25))
        s.push_beats(beats[i : i + n])
        i += n
        t, h = s.advance(float(beats[min(i, beats.size) - 1]))
        ts.append(t)
        hrs.append(h)
    np.testing.assert_array_equal(np.concatenate(ts), batch.t)
    np.testing.assert_array_equal(np.concatenate(hrs), batch.hr)
    assert s.n_rejected == batch.n_rejected > 0


def test_control_samples_block_means() -> None:
    hr = np.arange(1.0, 26.0)  # 25 s
    hr[12:18] = np.nan  # block 1 has 4 of 10 valid -> missing
    out = to_control_samples(hr)
    assert out.shape == (2,)
    assert out[0] == pytest.approx(5.5)  # mean of 1..10, by hand
    assert math.isnan(out[1])


def test_bad_input() -> None:
    with pytest.raises(InvalidInputError, match="increasing"):
        hr_from_beats([1.0, 0.5, 2.0])
    with pytest.raises(InvalidInputError, match="finite"):
        hr_from_rr([0.8, float("nan")])
    with pytest.raises(InvalidInputError, match="> 0"):
        hr_from_rr([0.8, -0.1])
    s = HeartRateStream()
    s.push_beats([1.0, 2.0])
    with pytest.raises(InvalidInputError, match="across pushes"):
        s.push_beats([1.5])
    with pytest.raises(InvalidInputError, match="period"):
        to_control_samples([1.0] * 20, period=0)


def test_late_beats_are_counted() -> None:
    s = HeartRateStream(t0=0.0)
    s.push_beats([0.5, 1.3, 2.1])
    s.advance(5.0)  # promises no beat before t = 5 s will come
    s.push_beats([2.9])  # breaks the promise: its 1-Hz sample (t = 3 s) is out already
    s.push_beats([5.7])
    assert s.late_beats == 1


def test_timed_rr_keeps_each_beats_own_interval_across_lost_beats() -> None:
    # 75 bpm (0.8 s) for 60 s, every other beat lost in transport: time stamps 1.6 s apart.
    # Differences of time stamps would read 37.5 bpm; the belt's intervals say 75.
    times = np.arange(1, 76) * 0.8
    kept = times[::2]
    s = HeartRateStream()
    s.push_timed_rr(kept, np.full(kept.size, 0.8))
    _, hr = s.advance(float(kept[-1]))
    valid = hr[np.isfinite(hr)]
    assert valid.size > 40
    np.testing.assert_allclose(valid, 75.0)
    # the same beats by time stamps alone: the lost beats halve the rate (the defect avoided)
    t = HeartRateStream()
    t.push_beats(kept)
    _, hr_t = t.advance(float(kept[-1]))
    assert np.nanmax(hr_t) == pytest.approx(37.5)


def test_timed_rr_refuses_bad_input() -> None:
    s = HeartRateStream()
    with pytest.raises(InvalidInputError, match="same length"):
        s.push_timed_rr([1.0, 2.0], [0.8])
    with pytest.raises(InvalidInputError, match="> 0"):
        s.push_timed_rr([1.0], [0.0])
    s.push_timed_rr([1.0, 1.8], [0.8, 0.8])
    with pytest.raises(InvalidInputError, match="increasing"):
        s.push_timed_rr([1.5], [0.8])
