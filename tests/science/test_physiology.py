"""Tests of cardiopace.science.physiology against hand calculations.

docs/thesis.md: the thesis's VO2rest column cannot be reproduced with one constant, so
the references here are hand calculations written out in the comments.
"""

from __future__ import annotations

import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.physiology import (
    hr_max,
    hr_zones,
    karvonen_target,
    pct_hr_max,
    vo2_max,
    vo2_rest,
)


def test_hr_max() -> None:
    # expected: 220 - 25 = 195 (thesis subject S1)
    assert hr_max(25) == 195.0


def test_vo2_max_uth() -> None:
    # expected: 15.33 * (220 - 38) / 70 = 39.858 (S2's age, HR_rest 70 bpm), by hand
    assert vo2_max(38, 70) == pytest.approx(15.33 * 182 / 70)
    assert vo2_max(38, 70) == pytest.approx(39.858, abs=1e-3)


def test_vo2_rest_male_hand_calculation() -> None:
    # S1: male, 25 y, 75 kg, 175 cm.
    # BEE = 66.5 + 13.75*75 + 5.003*175 - 6.755*25 = 1804.4 kcal/day
    # -> 1804.4 / 1440 / 4.825 * 1000 = 259.70 ml O2/min -> / 75 = 3.4627 ml/min/kg
    assert vo2_rest("male", 25, 75, 175) == pytest.approx(3.4627, abs=1e-4)


def test_vo2_rest_female_hand_calculation() -> None:
    # female, 30 y, 60 kg, 165 cm:
    # BEE = 655.1 + 573.78 + 305.25 - 140.28 = 1393.85 kcal/day
    # -> 1393.85 / 1440 / 4.825 * 1000 = 200.612 ml/min -> / 60 = 3.3435 ml/min/kg
    assert vo2_rest("female", 30, 60, 165) == pytest.approx(3.3435, abs=1e-4)


def test_karvonen() -> None:
    # expected: 70 + 0.6 * (195 - 70) = 145 bpm
    assert karvonen_target(0.6, 25, 70) == pytest.approx(145.0)


def test_zones_and_pct() -> None:
    zones = hr_zones(40)  # HRmax 180
    assert [z.lo_bpm for z in zones] == pytest.approx([90, 108, 126, 144, 162])
    assert zones[-1].hi_bpm == pytest.approx(180)
    assert pct_hr_max(126, 40) == pytest.approx(0.7)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: hr_max(5), "age"),
        (lambda: hr_max(101), "age"),
        (lambda: vo2_max(30, 25), "hr_rest"),
        (lambda: vo2_max(30, 121), "hr_rest"),
        (lambda: vo2_rest("other", 30, 70, 170), "sex"),
        (lambda: vo2_rest("male", 30, 19, 170), "mass_kg"),
        (lambda: vo2_rest("male", 30, 251, 170), "mass_kg"),
        (lambda: vo2_rest("male", 30, 70, 99), "height_cm"),
        (lambda: vo2_rest("male", 30, 70, 231), "height_cm"),
        (lambda: vo2_rest("male", float("nan"), 70, 170), "age"),
        (lambda: karvonen_target(1.5, 30, 70), "intensity"),
    ],
)
def test_bad_input_names_the_argument(call: object, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        call()  # type: ignore[operator]
