"""The thesis table, transcribed once as data, against the thesis's own summary table."""

from __future__ import annotations

import numpy as np
import pytest

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import (
    MEAN_MODEL,
    SD_MODEL,
    THESIS_MODELS,
    exercise_spec,
    thesis_model,
    thesis_models_array,
)


def test_table_reproduces_statistical_properties() -> None:
    # expected: thesis Table "Statistical properties of the parameters" (printed to 4
    # decimals): mean -0.9698 0.1119 9.1032 -1.4981; SD 0.2311 0.1727 9.2870 10.0628
    rows = thesis_models_array()
    assert rows.shape == (18, 4)
    np.testing.assert_allclose(rows.mean(axis=0), [-0.9698, 0.1119, 9.1032, -1.4981], atol=5e-5)
    np.testing.assert_allclose(
        rows.std(axis=0, ddof=1), [0.2311, 0.1727, 9.2870, 10.0628], atol=5e-5
    )
    np.testing.assert_allclose(MEAN_MODEL, rows.mean(axis=0), atol=5e-5)
    np.testing.assert_allclose(SD_MODEL, rows.std(axis=0, ddof=1), atol=5e-5)


def test_mean_model_poles_and_gain() -> None:
    # expected: docs/thesis.md, "poles 0.836 and 0.134, static gain 53.5 bpm/Hz"
    a1, a2, b1, b2 = MEAN_MODEL
    poles = np.sort(np.roots([1, a1, a2]).real)
    np.testing.assert_allclose(poles, [0.134, 0.836], atol=5e-4)
    assert (b1 + b2) / (1 + a1 + a2) == pytest.approx(53.5, abs=0.05)


def test_every_subject_exercise_level_once() -> None:
    keys = {(m.subject, m.exercise, m.level) for m in THESIS_MODELS}
    assert len(keys) == 18
    assert thesis_model("S1", "walking", 2).b1 == 15.1587


def test_bands() -> None:
    # expected: docs/thesis.md, "ER bandwidth"
    assert exercise_spec("walking").band == (0.36, 1.4)
    assert exercise_spec("cycling").band == (0.36, 1.4)
    assert exercise_spec("rowing").band == (0.27, 0.666)
    with pytest.raises(InvalidInputError, match="exercise must be one of"):
        exercise_spec("swimming")
