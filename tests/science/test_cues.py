"""Tests of the HAS and SBF cue rules (cardiopace.science.cues).

References: the rules as the thesis states them (SBF: ±5 % of the VO2 target) and as the
module documents them (HAS: ±5 % with release at ±2.5 %).
"""

from __future__ import annotations

import math

import pytest

from cardiopace.science.cues import Cue, beep_period_s, has_cue, sbf_cue
from cardiopace.science.errors import InvalidInputError


def test_beep_period_is_inverse_target() -> None:
    assert beep_period_s(0.8) == pytest.approx(1.25)
    with pytest.raises(InvalidInputError, match="er_target"):
        beep_period_s(0.0)


@pytest.mark.parametrize(
    ("er_est", "expected"),
    [(0.90, Cue.SPEED_UP), (0.96, Cue.MAINTAIN), (1.04, Cue.MAINTAIN), (1.06, Cue.SLOW_DOWN)],
)
def test_has_dead_band(er_est: float, expected: Cue) -> None:
    assert has_cue(1.0, er_est) is expected


def test_has_hysteresis_holds_until_release_band() -> None:
    # 3 % below target: inside the 5 % dead band, but a standing SPEED_UP holds until 2.5 %
    assert has_cue(1.0, 0.97, Cue.SPEED_UP) is Cue.SPEED_UP
    assert has_cue(1.0, 0.98, Cue.SPEED_UP) is Cue.MAINTAIN
    assert has_cue(1.0, 1.03, Cue.SLOW_DOWN) is Cue.SLOW_DOWN
    assert has_cue(1.0, 0.97, Cue.MAINTAIN) is Cue.MAINTAIN


def test_has_never_speeds_up_on_missing_data() -> None:
    assert has_cue(1.2, None, Cue.SPEED_UP) is Cue.MAINTAIN
    assert has_cue(1.2, math.nan) is Cue.MAINTAIN


def test_sbf_thesis_rule() -> None:
    # thesis: speed up below 0.95 target, slow down above 1.05 target
    assert sbf_cue(18.9, 20.0) is Cue.SPEED_UP
    assert sbf_cue(19.1, 20.0) is Cue.MAINTAIN
    assert sbf_cue(20.9, 20.0) is Cue.MAINTAIN
    assert sbf_cue(21.1, 20.0) is Cue.SLOW_DOWN
    assert sbf_cue(None, 20.0) is Cue.MAINTAIN


def test_bad_arguments() -> None:
    with pytest.raises(InvalidInputError, match="release_band"):
        has_cue(1.0, 1.0, dead_band=0.02, release_band=0.05)
    with pytest.raises(InvalidInputError, match="er_est"):
        has_cue(1.0, -0.5)
    with pytest.raises(InvalidInputError, match="vo2_target"):
        sbf_cue(10.0, 0.0)
