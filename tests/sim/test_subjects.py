"""Tests of the switch-model virtual subjects and the human actuation model."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import thesis_model
from cardiopace.sim.human import HumanActuation, HumanParams
from cardiopace.sim.subjects import MeasurementNoise, Plant, switch_model


def test_switch_model_follows_the_table_rows() -> None:
    # reference: the ARX recursion by hand with the row of thesis-facts.md's thresholds
    p = switch_model("S1", "walking")
    assert isinstance(p, Plant)
    assert p.reset() == 70.0
    ers = [1.0, 1.0, 1.2, 0.9, 0.9]
    y, u = [0.0, 0.0], [0.0, 0.0]
    for er in ers:
        level = 1 if er <= 0.95 else (2 if er <= 1.05 else 3)
        m = thesis_model("S1", "walking", level)
        yn = -m.a1 * y[0] - m.a2 * y[1] + m.b1 * er + m.b2 * u[0]
        y, u = [yn, y[0]], [er, u[0]]
        assert p.step(er, 10.0) == pytest.approx(70.0 + yn, abs=1e-12)


def test_fine_steps_equal_one_sample_step() -> None:
    a, b = switch_model("S2", "cycling"), switch_model("S2", "cycling")
    a.reset()
    b.reset()
    for er in (0.9, 1.1, 0.7):
        ha = a.step(er, 10.0)
        for _ in range(10):
            hb = b.step(er, 1.0)
        assert hb == pytest.approx(ha, abs=1e-12)


def test_noise_is_seeded_and_true_hr_is_noise_free() -> None:
    p = switch_model("S1", "rowing", noise=True)
    clean = switch_model("S1", "rowing")
    p.reset(seed=3)
    clean.reset()
    m1, truth = [], []
    for _ in range(200):
        m1.append(p.step(0.5, 10.0))
        truth.append(clean.step(0.5, 10.0))
        assert p.true_hr == clean.true_hr
    p.reset(seed=3)
    m2 = [p.step(0.5, 10.0) for _ in range(200)]
    assert m1 == m2
    # the measurement error is the benchmark's: a 1-bpm sinusoid plus N(0, 1)
    resid = np.array(m1) - np.array(truth)
    assert np.std(resid) == pytest.approx(np.sqrt(1.0 + 0.5), rel=0.15)
    n = MeasurementNoise(sd=0.0)
    assert n.sample(30.0) == pytest.approx(np.sin(2 * np.pi * 30 / 120))  # the sinusoid


def test_human_lags_and_wanders_but_follows() -> None:
    p = HumanActuation(switch_model("S1", "cycling"), HumanParams(), seed=0)
    p.reset()
    ers = []
    for _ in range(30):
        p.step(1.0, 10.0)
        ers.append(p.er_true)
    # first period: 2 s delay then an 8 s lag -> well below the cue
    assert ers[0] < 0.6
    # later: around the cue within the wander (3 %) and the estimate near the truth
    late = np.array(ers[10:])
    assert abs(late.mean() - 1.0) < 0.03
    assert 0.005 < late.std() < 0.06


def test_bad_arguments() -> None:
    p = switch_model("S1", "walking")
    with pytest.raises(InvalidInputError, match="er_hz"):
        p.step(-0.1, 10.0)
    with pytest.raises(InvalidInputError, match="dt"):
        p.step(1.0, 0.0)
    with pytest.raises(InvalidInputError, match="subject"):
        switch_model("S9", "walking")
    with pytest.raises(InvalidInputError, match="tau_s"):
        HumanParams(tau_s=0.0)


def test_er_exactly_on_a_threshold_selects_the_lower_row() -> None:
    # thesis-facts.md: row 2 if lo < ER <= hi; rowing hi = 0.42 Hz exactly must be row 2
    p = switch_model("S1", "rowing")
    q = switch_model("S1", "rowing")
    p.reset()
    q.reset()
    q.theta_rows[2] = q.theta_rows[1]  # a plant whose row 3 is row 2: the two must agree
    for _ in range(5):
        assert p.step(0.42, 10.0) == q.step(0.42, 10.0)
