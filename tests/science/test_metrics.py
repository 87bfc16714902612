"""Tests of cardiopace.science.metrics against hand calculations and numpy/scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.metrics import (
    d_er_rms,
    e_rms,
    er_correlation,
    overshoot_pct,
    quality_of_fit,
    settling_time,
)


def test_e_rms_hand_value() -> None:
    # expected: sqrt((1 + 4 + 0 + 9) / 4) = sqrt(3.5), by hand
    assert e_rms([100, 100, 115, 115], [99, 102, 115, 112]) == pytest.approx(math.sqrt(3.5))


def test_d_er_rms_is_rms_of_differences_over_n_minus_1() -> None:
    # docs/thesis.md: sqrt(sum_{t>=2}(u[t]-u[t-1])^2/(N-1)); by hand for [1, 1.1, 1.0, 1.0]
    expected = math.sqrt((0.1**2 + 0.1**2 + 0.0) / 3)
    assert d_er_rms([1.0, 1.1, 1.0, 1.0]) == pytest.approx(expected)


def test_er_correlation_matches_scipy_pearson() -> None:
    # expected: scipy.stats.pearsonr, an independent implementation
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    b = 0.7 * a + rng.normal(size=200)
    assert er_correlation(a, b) == pytest.approx(stats.pearsonr(a, b).statistic, rel=1e-12)


def test_er_correlation_constant_is_nan() -> None:
    assert math.isnan(er_correlation([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]))


def test_overshoot_and_settling_of_second_order_step() -> None:
    # expected: a standard second-order system with zeta = 0.5 overshoots by
    # exp(-pi zeta / sqrt(1 - zeta^2)) = 16.30 %; its 2 % settling time is close to
    # 4 / (zeta wn) (Ogata, Modern Control Engineering, section 5-3)
    zeta, wn = 0.5, 1.0
    t = np.linspace(0, 40, 40001)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)
    )
    assert overshoot_pct(y, 1.0) == pytest.approx(16.303, abs=0.01)
    assert settling_time(t, y, 1.0) == pytest.approx(4 / (zeta * wn), rel=0.15)


def test_overshoot_downward_step_and_none() -> None:
    # a step down from 115 to 100 that dips to 97 overshoots by 3/15 = 20 %
    assert overshoot_pct([115, 105, 97, 100], 100.0, y0=115.0) == pytest.approx(20.0)
    assert overshoot_pct([0.0, 0.5, 0.9, 1.0], 1.0) == 0.0


def test_settling_time_never_settles_is_inf() -> None:
    assert settling_time([0, 1, 2], [0.0, 0.5, 0.7], 1.0) == math.inf


def test_quality_of_fit_perfect_and_mean() -> None:
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert quality_of_fit(y, y) == pytest.approx(100.0)
    # predicting the mean gives NRMSE = 1, so 0 %
    assert quality_of_fit(y, np.full(4, y.mean())) == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: e_rms([1, 2], [1]), "same length"),
        (lambda: e_rms([1, float("nan")], [1, 2]), "finite"),
        (lambda: d_er_rms([1.0]), "at least 2"),
        (lambda: quality_of_fit([1, 1, 1], [1, 2, 3]), "constant"),
        (lambda: overshoot_pct([1, 2], 0.0, y0=0.0), "differ"),
    ],
)
def test_bad_input_is_named(call: object, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        call()  # type: ignore[operator]
