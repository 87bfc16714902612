"""Tests of the synthetic accelerometer generator."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.sim.accelerometer import (
    GRAVITY,
    cadence_constant,
    cadence_ramp,
    cadence_steps,
    random_rotation,
    synth_rest_acc,
    synth_rhythmic_acc,
)

FS = 50.0


def test_cadence_helpers() -> None:
    # reference: the definitions (samples = round(duration * fs))
    c = cadence_constant(1.2, 10.0, FS)
    assert c.shape == (500,) and np.all(c == 1.2)
    s = cadence_steps([0.5, 0.6], [2.0, 3.0], FS)
    assert s.shape == (250,) and np.all(s[:100] == 0.5) and np.all(s[100:] == 0.6)
    assert cadence_steps([0.5, 0.6, 0.7], 1.0, FS).shape == (150,)
    r = cadence_ramp(0.4, 1.4, 10.0, FS)
    assert r[0] == 0.4 and r[-1] == 1.4 and np.all(np.diff(r) > 0)


def test_random_rotation_is_a_rotation() -> None:
    # reference: R R^T = I and det R = +1
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = random_rotation(rng)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_deterministic_for_a_seed() -> None:
    # reference: equal seeds give equal signals
    cad = cadence_constant(1.0, 5.0, FS)
    a = synth_rhythmic_acc(cad, FS, np.random.default_rng(3))
    b = synth_rhythmic_acc(cad, FS, np.random.default_rng(3))
    np.testing.assert_array_equal(a.acc, b.acc)
    np.testing.assert_array_equal(a.rotation, b.rotation)
    assert a.acc.shape == (250, 3)
    np.testing.assert_array_equal(a.t, np.arange(250) / FS)


@pytest.mark.parametrize("f", [0.3, 0.9, 1.4])
def test_fundamental_is_the_cadence(f: float) -> None:
    # reference: the true cadence f; the spectrum's largest non-DC peak is at f
    rec = synth_rhythmic_acc(cadence_constant(f, 100.0, FS), FS, np.random.default_rng(1))
    x = rec.acc - rec.acc.mean(axis=0)
    spec = np.sum(np.abs(np.fft.rfft(x, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(x.shape[0], 1 / FS)
    assert abs(freqs[np.argmax(spec[1:]) + 1] - f) <= 0.011


def test_snr_is_as_requested() -> None:
    # reference: 10 log10(P_rhythmic / P_noise) = snr_db; the noiseless signal from the
    # same seed is the rhythmic part plus gravity (noise is drawn last)
    cad = cadence_constant(0.8, 200.0, FS)
    for snr in (10.0, 0.0):
        noisy = synth_rhythmic_acc(cad, FS, np.random.default_rng(4), snr_db=snr).acc
        clean = synth_rhythmic_acc(cad, FS, np.random.default_rng(4), snr_db=None).acc
        rhythmic = clean - clean.mean(axis=0)
        p_sig = np.mean(np.sum(rhythmic**2, axis=1))
        p_noise = np.mean(np.sum((noisy - clean) ** 2, axis=1))
        assert 10 * np.log10(p_sig / p_noise) == pytest.approx(snr, abs=0.1)


def test_gravity_and_rotation() -> None:
    # reference: gravity of magnitude g along the rotated body z axis (the signal's mean)
    rec = synth_rhythmic_acc(
        cadence_constant(1.0, 60.0, FS), FS, np.random.default_rng(5), snr_db=None
    )
    np.testing.assert_allclose(rec.acc.mean(axis=0), GRAVITY * rec.rotation[:, 2], atol=0.02)


def test_phase_is_integrated_from_the_cadence() -> None:
    # reference: a pure fundamental completes ∫ f dt cycles; for a step 0.5 -> 1.0 Hz over
    # 10 s + 10 s that is 15 cycles (upward zero crossings), with no phase jump at the step
    cad = cadence_steps([0.5, 1.0], 10.0, FS)
    rec = synth_rhythmic_acc(
        cad,
        FS,
        np.random.default_rng(6),
        harmonics=(1.0,),
        axis_gains=(1.0, 0.0, 0.0),
        rotation=None,
        snr_db=None,
        gravity=0.0,
    )
    x = rec.acc[:, 0]
    crossings = np.count_nonzero((x[:-1] < 0) & (x[1:] >= 0))
    assert crossings in (14, 15, 16)
    # continuity: no sample-to-sample jump bigger than the fastest slope allows
    assert np.max(np.abs(np.diff(x))) <= 2 * np.pi * 1.0 * 2.0 / FS * 1.01
    ramp = cadence_ramp(0.5, 1.5, 20.0, FS)
    rec2 = synth_rhythmic_acc(
        ramp, FS, np.random.default_rng(6), harmonics=(1.0,), rotation=None, snr_db=None
    )
    phase_cycles = np.sum(ramp[:-1]) / FS
    x2 = rec2.acc[:, 0] - rec2.acc[:, 0].mean()
    n2 = np.count_nonzero((x2[:-1] < 0) & (x2[1:] >= 0))
    assert abs(n2 - phase_cycles) <= 1.0


def test_zero_cadence_holds_still() -> None:
    # reference: cadence 0 means no movement: the phase stops, the signal is constant
    rec = synth_rhythmic_acc(np.zeros(100), FS, np.random.default_rng(7), snr_db=None)
    assert np.ptp(rec.acc, axis=0).max() == 0.0


def test_rest_signal() -> None:
    # reference: |gravity| = g at every sample without noise; no rhythm: cadence 0
    rec = synth_rest_acc(3000, FS, np.random.default_rng(8), noise_sd=0.0, drift_deg=20.0)
    assert rec.acc.shape == (3000, 3)
    assert np.all(rec.cadence_hz == 0.0)
    np.testing.assert_allclose(np.linalg.norm(rec.acc, axis=1), GRAVITY, rtol=1e-12)
    # the drift is slow: sample-to-sample change far below the noise-free rhythmic case
    assert np.max(np.abs(np.diff(rec.acc, axis=0))) < 0.05
    noisy = synth_rest_acc(3000, FS, np.random.default_rng(8), noise_sd=0.1, drift_deg=0.0)
    assert np.std(noisy.acc - noisy.acc.mean(axis=0)) == pytest.approx(0.1, rel=0.05)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: cadence_constant(-1.0, 1.0, FS), "f_hz"),
        (lambda: cadence_constant(1.0, 0.0, FS), "duration_s"),
        (lambda: cadence_steps([1.0, 2.0], [1.0, 2.0, 3.0], FS), "segment_s"),
        (lambda: cadence_steps([-1.0], 1.0, FS), "levels_hz"),
        (lambda: cadence_ramp(1.0, 2.0, 1.0, 0.0), "fs"),
        (lambda: synth_rhythmic_acc([1.0, np.nan], FS, np.random.default_rng()), "cadence"),
        (lambda: synth_rhythmic_acc([30.0], FS, np.random.default_rng()), "cadence"),
        (
            lambda: synth_rhythmic_acc([1.0], FS, np.random.default_rng(), harmonics=(0.0,)),
            "harmonics",
        ),
        (
            lambda: synth_rhythmic_acc([1.0], FS, np.random.default_rng(), axis_gains=(1.0,)),
            "axis_gains",
        ),
        (
            lambda: synth_rhythmic_acc([1.0], FS, np.random.default_rng(), rotation=np.ones(3)),
            "rotation",
        ),
        (
            lambda: synth_rhythmic_acc([1.0], FS, np.random.default_rng(), rotation=2 * np.eye(3)),
            "orthogonal",
        ),
        (lambda: synth_rest_acc(0, FS, np.random.default_rng()), "n_samples"),
        (lambda: synth_rest_acc(10, FS, np.random.default_rng(), noise_sd=-1.0), "noise_sd"),
    ],
)
def test_bad_arguments_raise(call: object, match: str) -> None:
    # reference: the documented argument ranges
    with pytest.raises(InvalidInputError, match=match):
        call()  # type: ignore[operator]
