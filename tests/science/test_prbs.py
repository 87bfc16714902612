"""Tests of cardiopace.science.prbs.

References: the thesis's 20-bit code and levels as printed in ``docs/thesis.md``
("Identification data": 48/60 pedals/min, 28/30 strokes/min), converted by hand (/60).
"""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.prbs import PRBS_BITS, prbs_levels, prbs_phases, prbs_signal
from cardiopace.science.presets import exercise_spec


def test_bits_are_the_thesis_code() -> None:
    # expected: docs/thesis.md, "1 0 0 1 0 1 1 1 0 1 1 0 0 0 1 1 1 1 1 0"
    assert " ".join(str(b) for b in PRBS_BITS) == "1 0 0 1 0 1 1 1 0 1 1 0 0 0 1 1 1 1 1 0"


@pytest.mark.parametrize(
    ("exercise", "low", "high"),
    [("cycling", 48 / 60, 60 / 60), ("rowing", 28 / 60, 30 / 60), ("walking", 0.96, 1.2)],
)
def test_default_levels(exercise: str, low: float, high: float) -> None:
    lo, hi = prbs_levels(exercise)
    assert lo == pytest.approx(low, abs=1e-12)
    assert hi == pytest.approx(high, abs=1e-12)
    b_lo, b_hi = exercise_spec(exercise).band
    assert b_lo <= lo < hi <= b_hi


def test_phases_follow_the_code() -> None:
    phases = prbs_phases("rowing", bit_s=30.0)
    assert len(phases) == 20
    assert [p["bit"] for p in phases] == list(PRBS_BITS)
    assert [p["name"] for p in phases[:2]] == ["bit 1", "bit 2"]
    for p in phases:
        assert p["duration_s"] == 30.0
        assert p["er_hz"] == pytest.approx(0.5 if p["bit"] else 28 / 60)
    assert set(phases[0]) == {"name", "duration_s", "er_hz", "bit"}


def test_overridden_levels_and_band_check() -> None:
    phases = prbs_phases("cycling", low_hz=0.9, high_hz=1.1)
    assert {p["er_hz"] for p in phases} == {0.9, 1.1}
    with pytest.raises(InvalidInputError, match="band"):
        prbs_phases("rowing", high_hz=0.8)  # above the rowing band's top, 0.666 Hz
    with pytest.raises(InvalidInputError, match="low_hz < high_hz"):
        prbs_phases("cycling", low_hz=1.0, high_hz=0.9)
    with pytest.raises(InvalidInputError, match="bit_s"):
        prbs_phases("cycling", bit_s=0.0)
    with pytest.raises(InvalidInputError, match="exercise"):
        prbs_phases("swimming")
    with pytest.raises(InvalidInputError, match="low_hz"):
        prbs_phases("cycling", low_hz=float("nan"))


def test_signal_repeats_each_bit() -> None:
    u = prbs_signal("cycling", ts=10.0, bit_s=60.0)
    assert u.size == 120
    # hand: bit 1 is 1 (1.0 Hz) for samples 0-5, bit 2 is 0 (0.8 Hz) for samples 6-11
    np.testing.assert_allclose(u[:12], [1.0] * 6 + [0.8] * 6)
    np.testing.assert_allclose(u[::6], [1.0 if b else 0.8 for b in PRBS_BITS])
    with pytest.raises(InvalidInputError, match="multiple"):
        prbs_signal("cycling", ts=10.0, bit_s=25.0)
