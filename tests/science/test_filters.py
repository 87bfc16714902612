"""Tests of the streaming filters against scipy.signal on whole signals."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sps

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.filters import (
    CausalMedianFilter,
    SosFilter,
    butter_lowpass_sos,
    causal_median,
)

FS = 50.0


def _chunks(n: int, seed: int) -> list[slice]:
    rng = np.random.default_rng(seed)
    out, i = [], 0
    while i < n:
        k = int(rng.choice([0, 1, 2, 5, 17, 100, 400]))
        out.append(slice(i, i + k))
        i += k
    return out


@pytest.mark.parametrize("cutoff", [2.0, 4.2, 10.0])
def test_butter_lowpass_minus_3db_at_cutoff(cutoff: float) -> None:
    # reference: a Butterworth low-pass is -3 dB (|H| = 1/sqrt(2)) at its cut-off, 1 at DC
    sos = butter_lowpass_sos(cutoff, FS, order=8)
    assert sos.shape == (4, 6)
    _, h = sps.sosfreqz(sos, worN=[0.0, cutoff, 2 * cutoff], fs=FS)
    mag = np.abs(h)
    np.testing.assert_allclose(mag[0], 1.0, atol=1e-9)
    np.testing.assert_allclose(mag[1], 1 / np.sqrt(2), atol=1e-6)
    # order 8: 48 dB per octave, so an octave above the cut-off is below -45 dB
    assert 20 * np.log10(mag[2]) < -45.0


def test_sos_filter_streaming_equals_sosfilt_first_sample_init() -> None:
    # reference: scipy.signal.sosfilt on the whole signal with zi = sosfilt_zi * x[0]
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2000, 3)) + np.array([0.0, 9.81, -3.0])
    sos = butter_lowpass_sos(4.2, FS)
    zi = sps.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    expected, _ = sps.sosfilt(sos, x, axis=0, zi=zi)
    for seed in range(3):
        f = SosFilter(sos, 3)
        y = np.concatenate([f.process(x[s]) for s in _chunks(len(x), seed)], axis=0)
        np.testing.assert_array_equal(y, expected)


def test_sos_filter_zero_init_prime_and_1d() -> None:
    # reference: scipy.signal.sosfilt with zero state / a given steady-state level
    rng = np.random.default_rng(1)
    x = rng.standard_normal(500) + 5.0
    sos = butter_lowpass_sos(2.0, FS)
    f = SosFilter(sos, 1, init="zero")
    y = np.concatenate([f.process(x[:123]), f.process(x[123:])])
    assert y.ndim == 1
    np.testing.assert_array_equal(y, sps.sosfilt(sos, x))
    g = SosFilter(sos, 1)
    g.prime([5.0])
    expected, _ = sps.sosfilt(sos, x, zi=sps.sosfilt_zi(sos) * 5.0)
    np.testing.assert_array_equal(g.process(x), expected)
    g.reset()
    assert g.process(np.empty(0)).shape == (0,)


def test_sos_filter_first_sample_init_has_no_dc_transient() -> None:
    # reference: a constant input is its own steady state: output == input
    f = SosFilter(butter_lowpass_sos(2.0, FS), 3)
    x = np.tile([0.1, 9.81, -2.0], (300, 1))
    np.testing.assert_allclose(f.process(x), x, rtol=1e-12, atol=1e-12)


def test_causal_median_streaming_equals_batch_and_medfilt() -> None:
    # reference: scipy.signal.medfilt (centred, odd kernel) shifted by (k-1)/2 samples
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1000, 3))
    x[rng.random(x.shape) < 0.02] += 50.0  # spikes
    k = 5
    batch = causal_median(x, k)
    for seed in range(3):
        f = CausalMedianFilter(k, 3)
        y = np.concatenate([f.process(x[s]) for s in _chunks(len(x), seed)], axis=0)
        np.testing.assert_array_equal(y, batch)
    half = (k - 1) // 2
    for ch in range(3):
        centred = sps.medfilt(x[:, ch], k)
        np.testing.assert_array_equal(batch[k - 1 :, ch], centred[half : len(x) - half])
    # start-up: the window is padded with the first sample
    np.testing.assert_array_equal(batch[0], x[0])
    np.testing.assert_array_equal(batch[1], np.median(np.stack([x[0]] * 4 + [x[1]]), axis=0))
    # a single spike is removed
    spike = np.zeros(20)
    spike[10] = 100.0
    assert np.all(causal_median(spike, 5) == 0.0)


def test_median_kernel_one_is_identity_and_1d_shape() -> None:
    # reference: a 1-sample median is the identity
    x = np.arange(10.0)
    np.testing.assert_array_equal(causal_median(x, 1), x)
    assert CausalMedianFilter(3).process(x).shape == (10,)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: butter_lowpass_sos(30.0, FS), "cutoff_hz"),
        (lambda: butter_lowpass_sos(0.0, FS), "cutoff_hz"),
        (lambda: butter_lowpass_sos(4.0, -1.0), "fs"),
        (lambda: butter_lowpass_sos(4.0, FS, order=0), "order"),
        (lambda: SosFilter(np.zeros((2, 5))), "sos"),
        (lambda: SosFilter(butter_lowpass_sos(4.0, FS), init="bad"), "init"),  # type: ignore[arg-type]
        (lambda: SosFilter(butter_lowpass_sos(4.0, FS), 2).process(np.zeros((4, 3))), "x"),
        (lambda: SosFilter(butter_lowpass_sos(4.0, FS), 1).process([np.nan]), "finite"),
        (lambda: SosFilter(butter_lowpass_sos(4.0, FS), 2).prime([1.0]), "level"),
        (lambda: CausalMedianFilter(0), "kernel_size"),
        (lambda: CausalMedianFilter(2.5), "kernel_size"),  # type: ignore[arg-type]
        (lambda: causal_median(np.zeros((2, 2, 2)), 3), "x"),
    ],
)
def test_bad_arguments_raise(call: object, match: str) -> None:
    # reference: the documented argument ranges
    with pytest.raises(InvalidInputError, match=match):
        call()  # type: ignore[operator]
