"""The cohort sampler and the ARX subject (cardiopace.sim.cohort)."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import (
    MEAN_MODEL,
    SD_MODEL,
    exercise_spec,
    thesis_model,
    thesis_models_array,
)
from cardiopace.science.profile import HrProfile, Segment
from cardiopace.sim.cohort import (
    HR_REST_LIMITS,
    ArxSubject,
    CohortError,
    DriftParams,
    accept,
    draw_parameters,
    parameter_distribution,
    sample_cohort,
)
from cardiopace.sim.subjects import Plant, SwitchModelPlant

EXERCISES = ("walking", "cycling", "rowing")


def _params(subjects: list[ArxSubject]) -> np.ndarray:
    return np.array([[*s.theta, s.hr_rest] for s in subjects])


def test_reproducible_and_prefix_stable() -> None:
    a = sample_cohort(30, seed=4)
    b = sample_cohort(30, seed=4)
    c = sample_cohort(30, seed=5)
    assert np.array_equal(_params(a), _params(b))
    assert not np.allclose(_params(a), _params(c))
    assert np.array_equal(_params(sample_cohort(10, seed=4)), _params(a)[:10])
    assert [s.name for s in a[:2]] == ["cohort-cycling-0", "cohort-cycling-1"]
    assert isinstance(a[0], Plant)


@pytest.mark.parametrize("exercise", EXERCISES)
def test_every_subject_is_stable_positive_and_reaches_the_profile(exercise: str) -> None:
    lo, hi = exercise_spec(exercise).band
    subjects = sample_cohort(200, seed=1, exercise=exercise)
    for s in subjects:
        assert np.all(np.abs(s.poles) < 1.0)
        assert s.gain > 0.0
        assert HR_REST_LIMITS[0] <= s.hr_rest <= HR_REST_LIMITS[1]
        # rule: 100 bpm reachable at or above the band's bottom, 115 at or below its top
        assert s.gain * lo <= 100.0 - s.hr_rest + 1e-9
        assert s.gain * hi >= 115.0 - s.hr_rest - 1e-9
    # the simulated steady state agrees with the gain: at the band's top the subject
    # reaches 115 bpm (expected: HR_rest + gain * ER, the LTI steady state)
    for s in subjects[:5]:
        s.reset()
        for _ in range(400):
            hr = s.step(hi, 10.0)
        assert hr == pytest.approx(s.hr_rest + s.gain * hi, abs=1e-3)
        assert hr >= 115.0 - 1e-6


def test_unconditional_draws_match_the_thesis_statistics() -> None:
    n = 40_000
    x = draw_parameters(n, np.random.default_rng(0))
    mean, sd = np.array(MEAN_MODEL), np.array(SD_MODEL)
    # expected: thesis Table "Statistical properties of the parameters" (presets). The
    # tolerances are 4 standard errors: SD / sqrt(n) for the mean, SD / sqrt(2 n) for the SD
    assert np.all(np.abs(x.mean(axis=0) - mean) < 4.0 * sd / np.sqrt(n))
    assert np.all(np.abs(x.std(axis=0, ddof=1) - sd) < 4.0 * sd / np.sqrt(2.0 * n))
    # and the correlations of the 18 rows of Table "2nd-order LTI model" (standard error
    # of a correlation at most 1 / sqrt(n) = 0.005)
    r_rows = np.corrcoef(thesis_models_array(), rowvar=False)
    assert np.allclose(np.corrcoef(x, rowvar=False), r_rows, atol=0.02)
    assert r_rows[0, 1] < -0.85 and r_rows[2, 3] < -0.85  # why a joint distribution
    m, cov = parameter_distribution()
    assert np.allclose(np.sqrt(np.diag(cov)), sd, atol=1e-4)  # table SDs, printed digits
    assert np.allclose(m, mean)


def test_acceptance_rule_and_rejection_rate() -> None:
    rng = np.random.default_rng(3)
    x = draw_parameters(20_000, rng)
    band = exercise_spec("cycling").band
    ok = accept(x, 70.0, band)
    # stated check after rejection: every accepted draw satisfies the rule with
    # HR_rest = 70 (gain * lo <= 30, gain * hi >= 45), and the rejection rate is the
    # documented one for this band (about 42 % at HR_rest = 70; measured 42.4 % on 2e5)
    a1, a2, b1, b2 = x[ok].T
    gain = (b1 + b2) / (1 + a1 + a2)
    assert np.all(gain * band[0] <= 30.0) and np.all(gain * band[1] >= 45.0)
    assert 0.38 < 1.0 - ok.mean() < 0.47
    # the thesis rows: which of the 18 fits would pass as cycling subjects
    rows = thesis_models_array()
    ok_rows = accept(rows, 70.0, band)
    k_rows = (rows[:, 2] + rows[:, 3]) / (1 + rows[:, 0] + rows[:, 1])
    assert np.array_equal(ok_rows, (k_rows * 0.36 <= 30) & (k_rows * 1.4 >= 45))


def test_arx_subject_steps_like_the_switch_model() -> None:
    # expected: SwitchModelPlant with the same row three times (an LTI model)
    th = thesis_model("S2", "cycling", 2).theta
    sw = SwitchModelPlant(np.tile(th, (3, 1)), 0.85, 1.013)
    arx = ArxSubject((th[0], th[1], th[2], th[3]))
    assert sw.reset() == arx.reset() == 70.0
    rng = np.random.default_rng(0)
    for _ in range(200):
        er, dt = float(rng.uniform(0.3, 1.4)), float(rng.choice([1.0, 3.7, 10.0, 25.0]))
        assert arx.step(er, dt) == pytest.approx(sw.step(er, dt), abs=1e-9)
        assert arx.true_hr == pytest.approx(sw.true_hr, abs=1e-9)


def test_measurement_noise_is_optional_and_seeded() -> None:
    a = sample_cohort(2, seed=2, noise=True)
    b = sample_cohort(2, seed=2, noise=True)
    for sa, sb in zip(a, b, strict=True):
        sa.reset()
        sb.reset()
        meas_a = [sa.step(0.9, 10.0) for _ in range(30)]
        meas_b = [sb.step(0.9, 10.0) for _ in range(30)]
        assert meas_a == meas_b
        assert meas_a[-1] != sa.true_hr
        assert abs(meas_a[-1] - sa.true_hr) < 6.0  # 1-bpm sinusoid + SD 1 noise


def test_drift_raises_hr_at_high_intensity_over_time() -> None:
    band = exercise_spec("cycling").band
    base = sample_cohort(1, seed=7)[0]
    theta, hr_rest = base.theta, base.hr_rest
    params = DriftParams()
    high = band[0] + 0.8 * (band[1] - band[0])  # above the threshold (band middle)
    low = band[0] + 0.2 * (band[1] - band[0])  # below it

    def run(er: float, drift: DriftParams | None) -> np.ndarray:
        s = ArxSubject(theta, hr_rest=hr_rest, band=band, drift=drift)
        s.reset()
        return np.array([s.step(er, 10.0) for _ in range(240)])  # 40 min

    plain, drifting = run(high, None), run(high, params)
    # without drift the HR has settled by 15 min; with drift it keeps rising
    assert abs(plain[-1] - plain[89]) < 0.05
    assert drifting[-1] - drifting[89] > 1.0
    assert np.all(np.diff(drifting[90:]) > 0)
    # expected: the gain scaled by 1 + rate * T_high, here T_high = 40 min; the HR lags
    # the scale by the plant's settling (a few time constants, under 5 min)
    d_plain = plain[-1] - hr_rest
    d_drift = drifting[-1] - hr_rest
    assert 1.0 + params.rate_per_min * 35.0 < d_drift / d_plain <= 1.0 + params.rate_per_min * 40
    # below the threshold: no drift
    assert np.allclose(run(low, params), run(low, None))
    # reset clears it
    s = ArxSubject(theta, hr_rest=hr_rest, band=band, drift=params)
    for _ in range(60):
        s.step(high, 10.0)
    assert s.drift_scale > 1.0
    s.reset()
    assert s.drift_scale == 1.0


def test_drift_flag_on_the_cohort() -> None:
    subjects = sample_cohort(3, seed=1, drift=True)
    assert all(s.drift == DriftParams() for s in subjects)
    assert all(s.drift is None for s in sample_cohort(3, seed=1))


def test_rejects_bad_arguments() -> None:
    with pytest.raises(InvalidInputError, match="n must be"):
        sample_cohort(-1)
    with pytest.raises(InvalidInputError, match="exercise"):
        sample_cohort(1, exercise="swimming")
    with pytest.raises(InvalidInputError, match="rate_per_min"):
        DriftParams(rate_per_min=-0.1)
    with pytest.raises(InvalidInputError, match="theta"):
        ArxSubject((1.0, 2.0, float("nan"), 0.0))
    # a profile no cycling subject can follow inside the band: 60 bpm needs
    # gain <= (60 - HR_rest) / 0.36 and 115 bpm gain >= (115 - HR_rest) / 1.4, which
    # only HR_rest <= 41 bpm allows (HR_rest is at least 50)
    impossible = HrProfile((Segment("a", 600.0, 60.0), Segment("b", 600.0, 115.0)))
    with pytest.raises(CohortError, match="accepted"):
        sample_cohort(1, profile=impossible)
    assert sample_cohort(0) == []
