"""Tests of the switch-model virtual subjects and the human actuation model."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import thesis_model
from cardiopace.sim.human import HumanActuation, HumanParams
from cardiopace.sim.subjects import MeasurementNoise, Plant, switch_model


def test_switch_model_follows_the_table_rows() -> None:
    # reference: the ARX recursion by hand with the row the thresholds of docs/thesis.md select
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
    # docs/thesis.md: row 2 if lo < ER <= hi; rowing hi = 0.42 Hz exactly must be row 2
    p = switch_model("S1", "rowing")
    q = switch_model("S1", "rowing")
    p.reset()
    q.reset()
    q.theta_rows[2] = q.theta_rows[1]  # a plant whose row 3 is row 2: the two must agree
    for _ in range(5):
        assert p.step(0.42, 10.0) == q.step(0.42, 10.0)


# The two rowing switch models, as docs/thesis.md prints them (a1, a2, b1, b2 of rows 1-3;
# row 1 if ER <= 0.33 Hz, row 2 if 0.33 < ER <= 0.42 Hz, row 3 above), typed here as the
# independent reference of the two tests below. They check the plant facts behind the
# "Why 3 % is hard" (docs/measured.md): what makes a 3-% overshoot hard on rowing for a
# controller that does not know the rows' switching.
_ROWING_ROWS = {
    "S1": ((-1.2193, 0.4385, -0.4637, 14.7858), (-1.1367, 0.2768, 9.7000, 3.2166),
           (-1.1703, 0.2243, 33.7415, -27.3794)),
    "S2": ((-0.9212, 0.1268, 22.9027, -11.2361), (-1.2824, 0.3249, 19.6925, -13.1839),
           (-1.0602, 0.1497, 2.0681, 11.2466)),
}  # fmt: skip


def _rowing_row(er: float) -> int:
    return 0 if er <= 0.33 else (1 if er <= 0.42 else 2)


def _steady_hr(subject: str, er: float) -> float:
    a1, a2, b1, b2 = _ROWING_ROWS[subject][_rowing_row(er)]
    return 70.0 + (b1 + b2) / (1.0 + a1 + a2) * er


def _hold(subject: str, ers: list[float]) -> list[float]:
    p = switch_model(subject, "rowing")
    p.reset(0)
    return [p.step(er, 10.0) for er in ers]


def test_s2_rowing_holds_no_constant_cadence_within_3_percent_of_either_target() -> None:
    # By the rows' static gains: 88.7 bpm at 0.33 Hz (row 1), 120.5 bpm just above (row 2),
    # and higher from there. No cadence in the band (0.27-0.666 Hz) holds 100 or 115 bpm
    # within 3 %, so any controller must alternate rows to hold either, and HR oscillates.
    assert _steady_hr("S2", 0.33) == pytest.approx(88.73, abs=0.01)
    assert _steady_hr("S2", 0.3301) == pytest.approx(120.55, abs=0.01)
    # the plant agrees once settled (its slowest pole, 0.935 per tick, is gone in 300 ticks)
    for er in (0.33, 0.3301, 0.5):
        assert _hold("S2", [er] * 300)[-1] == pytest.approx(_steady_hr("S2", er), abs=1e-3)
    grid = np.linspace(0.27, 0.666, 3961)  # 0.1-mHz steps
    hr = np.array([_steady_hr("S2", float(er)) for er in grid])
    for target in (100.0, 115.0):
        assert not np.any(np.abs(hr - target) <= 0.03 * target)


def test_s1_rowing_after_a_band_top_first_cue_no_constant_cue_climbs_within_3_percent() -> None:
    # The first cue of the climb from rest (70 -> 100 bpm) is the band's top (0.666 Hz) for
    # every controller whose model says that more cadence means more HR. By hand: it lifts
    # dHR to 33.7415 * 0.666 = 22.47 bpm; the next tick's dHR is then, by the row of the
    # next cue c, 22.47 * 1.2193 - 0.4637 c + 14.7858 * 0.666 (row 1: about 37.1),
    # 22.47 * 1.1367 + 9.7 c + 3.2166 * 0.666 (row 2: 30.9 to 31.8), or
    # 22.47 * 1.1703 + 33.7415 c - 27.3794 * 0.666 (row 3: 22.2 to 30.5). Dropping the cue
    # into row 1 or 2 raises HR; only a cue just above 0.42 Hz brakes, which a monotone
    # model does not suggest.
    d1 = 33.7415 * 0.666
    by_hand = {
        0.3: d1 * 1.2193 - 0.4637 * 0.3 + 14.7858 * 0.666,
        0.4: d1 * 1.1367 + 9.7 * 0.4 + 3.2166 * 0.666,
        0.5: d1 * 1.1703 + 33.7415 * 0.5 - 27.3794 * 0.666,
    }
    for c, d2 in by_hand.items():
        hrs = _hold("S1", [0.666, c])
        assert hrs[0] == pytest.approx(70.0 + d1, abs=1e-9)
        assert hrs[1] == pytest.approx(70.0 + d2, abs=1e-9)
    # held at any one cue after the first, HR passes 103 bpm, if only just: the least
    # peak, 103.4 bpm, is just above 0.33 Hz (row 2, whose steady state there is 100.5)
    peaks = {c: max(_hold("S1", [0.666] + [c] * 40)) for c in np.linspace(0.27, 0.666, 397)}
    assert min(peaks.values()) > 103.0
    c_best = min(peaks, key=peaks.__getitem__)
    assert 0.33 < c_best <= 0.34
