"""Tests of the synthetic respiratory-belt generator (cardiopace.sim.respiration_belt)."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.respiration_belt import belt_waveform, rate_profile

FS = 25.0


def test_rate_profile_constant_step_and_ramp() -> None:
    const = rate_profile([(0.0, 15.0)], 10.0, FS)
    assert const.shape == (250,)
    assert np.all(const == 15.0)

    step = rate_profile([(0.0, 12.0), (4.0, 20.0)], 10.0, FS, hold=True)
    assert np.all(step[:100] == 12.0)
    assert np.all(step[100:] == 20.0)

    ramp = rate_profile([(2.0, 10.0), (6.0, 30.0)], 10.0, FS)
    assert ramp[0] == 10.0  # holds before the first knot
    assert ramp[-1] == 30.0  # and after the last
    assert ramp[100] == pytest.approx(20.0)  # t = 4 s, half way up the ramp


@pytest.mark.parametrize(
    "knots",
    [[], [(0.0, 0.5)], [(0.0, 10.0), (0.0, 12.0)], [(0.0, float("nan"))], [(1.0, 2.0, 3.0)]],
)
def test_rate_profile_rejects_bad_knots(knots: list[tuple[float, ...]]) -> None:
    with pytest.raises(InvalidInputError):
        rate_profile(knots, 10.0, FS)  # type: ignore[arg-type]


def test_reproducible_with_seed_and_shapes() -> None:
    rate = rate_profile([(0.0, 15.0)], 60.0, FS)
    a = belt_waveform(rate, FS, rng=3)
    b = belt_waveform(rate, FS, rng=np.random.default_rng(3))
    c = belt_waveform(rate, FS, rng=4)
    np.testing.assert_array_equal(a.signal, b.signal)
    assert not np.array_equal(a.signal, c.signal)
    for arr in (a.t, a.signal, a.rate_bpm, a.breathing, a.drift, a.noise):
        assert arr.shape == (1500,)
    np.testing.assert_allclose(a.signal, a.breathing + a.drift + a.noise)


@pytest.mark.parametrize("bpm", [6.0, 15.0, 40.0])
def test_breath_count_follows_rate(bpm: float) -> None:
    # the timing jitter does not accumulate: the number of breaths in the record is the
    # integral of the rate to within about one breath
    w = belt_waveform(rate_profile([(0.0, bpm)], 300.0, FS), FS, rng=1, period_cv=0.1)
    expected = bpm * 300.0 / 60.0
    assert abs(w.onsets_s.size - expected) <= 1.5
    periods = np.diff(w.onsets_s)
    assert np.mean(periods) == pytest.approx(60.0 / bpm, rel=0.03)
    # period variability is present and of the requested size (period_cv = 0.1)
    cv = np.std(periods) / np.mean(periods)
    assert 0.06 < cv < 0.14


def test_step_integrates_phase() -> None:
    w = belt_waveform(rate_profile([(0.0, 10.0), (120.0, 30.0)], 240.0, FS, hold=True), FS, rng=2)
    before = np.diff(w.onsets_s[w.onsets_s < 115.0])
    after = np.diff(w.onsets_s[w.onsets_s > 125.0])
    assert np.mean(before) == pytest.approx(6.0, rel=0.05)
    assert np.mean(after) == pytest.approx(2.0, rel=0.05)
    # continuous across breath boundaries, where each breath's depth changes: the shape is 0
    # at both ends, so the step from the sample before an onset to the one after is small
    k = np.floor(w.onsets_s * FS).astype(int)
    k = k[(k >= 0) & (k + 1 < w.breathing.size)]
    assert np.max(np.abs(w.breathing[k + 1] - w.breathing[k])) < 0.05


def test_breath_shape_is_asymmetric_and_not_sinusoidal() -> None:
    w = belt_waveform(
        rate_profile([(0.0, 12.0)], 300.0, FS),
        FS,
        rng=0,
        snr_db=None,
        drift_ratio=0.0,
        amplitude_cv=0.0,
        period_cv=0.0,
    )
    x = w.breathing - np.mean(w.breathing)
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, 1.0 / FS)
    p1 = spec[np.argmin(np.abs(f - 0.2))]
    p2 = spec[np.argmin(np.abs(f - 0.4))]
    assert 0.005 < p2 / p1 < 0.5  # a real second harmonic, but the fundamental dominates
    # inhalation (onset to peak) is shorter than exhalation: inhale_fraction = 0.4
    first = int(w.onsets_s[1] * FS) + 1
    breath = w.breathing[first : first + int(5.0 * FS)]
    assert 0.3 < np.argmax(breath) / (5.0 * FS) < 0.5
    assert np.ptp(breath) == pytest.approx(1.0, rel=0.01)  # amplitude: peak to peak


def test_snr_and_drift_ratio() -> None:
    w = belt_waveform(
        rate_profile([(0.0, 15.0)], 600.0, FS), FS, rng=5, snr_db=6.0, drift_ratio=1.5
    )
    snr = 10.0 * np.log10(np.var(w.breathing) / np.var(w.noise))
    assert snr == pytest.approx(6.0, abs=0.2)
    assert np.std(w.drift) / np.std(w.breathing) == pytest.approx(1.5, rel=1e-9)
    # the drift is slow: all of its power below 0.05 Hz (Hann window against leakage)
    spec = np.abs(np.fft.rfft(w.drift * np.hanning(w.drift.size))) ** 2
    f = np.fft.rfftfreq(w.drift.size, 1.0 / FS)
    assert np.sum(spec[f < 0.05]) / np.sum(spec) > 0.99


def test_no_noise_no_drift() -> None:
    w = belt_waveform(
        rate_profile([(0.0, 15.0)], 30.0, FS), FS, snr_db=None, drift_ratio=0.0, offset=2.0
    )
    assert np.all(w.noise == 0.0)
    assert np.all(w.drift == 0.0)
    np.testing.assert_allclose(w.signal, 2.0 + w.breathing)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fs": 0.0},
        {"fs": -25.0},
        {"amplitude": 0.0},
        {"inhale_fraction": 0.9},
        {"harmonic2": -0.1},
        {"amplitude_cv": 0.6},
        {"period_cv": 0.5},
        {"snr_db": float("nan")},
        {"drift_ratio": -1.0},
        {"drift_band_hz": (0.04, 0.003)},
        {"offset": float("inf")},
    ],
)
def test_belt_rejects_bad_parameters(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidInputError):
        belt_waveform(np.full(100, 15.0), **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "rate", [np.array([15.0, np.nan]), np.full((2, 2), 15.0), np.full(10, 0.5), []]
)
def test_belt_rejects_bad_rate(rate: object) -> None:
    with pytest.raises(InvalidInputError):
        belt_waveform(rate)  # type: ignore[arg-type]
