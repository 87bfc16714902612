"""Thesis presets as data: exercise bands, switch thresholds and the 18 ARX models.

Callers get copies (frozen dataclasses and tuples), never shared mutable state.

Every number here is transcribed from ``docs/thesis.md`` (which corrects
the thesis's sign and order slips), checked row by row against the thesis's Table
"2nd-order LTI model". The convention is ``A(q) y = B(q) u`` with y = ΔHR (bpm) and
u = ER (Hz)::

    y[t] = -a1 y[t-1] - a2 y[t-2] + b1 u[t-1] + b2 u[t-2]

References
----------
Thesis, chapter "Modelling and Control of Heart Rate During Rhythmic Exercises",
Tables "2nd-order LTI model", "Statistical properties of the parameters", and the
switch-model tables of section "Simulation Study".
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from cardiopace.science.errors import InvalidInputError

__all__ = [
    "BENCHMARK_CAUSAL_REF_BPM",
    "BENCHMARK_FLOOR_BPM",
    "MEAN_MODEL",
    "SD_MODEL",
    "THESIS_MODELS",
    "TS",
    "Exercise",
    "ExerciseSpec",
    "ThesisModel",
    "exercise_spec",
    "thesis_model",
    "thesis_models_array",
]

TS: float = 10.0
"""Control and identification sample time, s."""


class Exercise(StrEnum):
    """The rhythmic exercises of the thesis."""

    WALKING = "walking"
    CYCLING = "cycling"
    ROWING = "rowing"


@dataclass(frozen=True, slots=True)
class ExerciseSpec:
    """What the controller and the ER estimator need to know about one exercise.

    Attributes
    ----------
    exercise : Exercise
    band : tuple of float, Hz
        ER bandwidth ``(lo, hi)``: the controller's output must stay inside.
    switch_lo, switch_hi : float, Hz
        Switch-model thresholds: row 1 if ER <= lo, row 2 if lo < ER <= hi, else row 3.
    intensity_er : tuple of float, Hz
        Mean ER at the three intensities of the identification bouts.
    unit : str
        How a person counts this cadence (pedals/min, strokes/min, steps/min).
    """

    exercise: Exercise
    band: tuple[float, float]
    switch_lo: float
    switch_hi: float
    intensity_er: tuple[float, float, float]
    unit: str


_SPECS: dict[Exercise, ExerciseSpec] = {
    Exercise.WALKING: ExerciseSpec(
        Exercise.WALKING, (0.36, 1.4), 0.95, 1.05, (0.9596, 1.050, 1.2), "steps/min"
    ),
    Exercise.CYCLING: ExerciseSpec(
        Exercise.CYCLING, (0.36, 1.4), 0.85, 1.013, (0.8520, 1.013, 1.2), "pedals/min"
    ),
    Exercise.ROWING: ExerciseSpec(
        Exercise.ROWING, (0.27, 0.666), 0.33, 0.42, (0.333, 0.42, 0.5), "strokes/min"
    ),
}


def exercise_spec(exercise: str | Exercise) -> ExerciseSpec:
    """Return the :class:`ExerciseSpec` of ``exercise`` ('walking', 'cycling' or 'rowing')."""
    try:
        key = Exercise(exercise)
    except ValueError as exc:
        names = ", ".join(e.value for e in Exercise)
        raise InvalidInputError(f"exercise must be one of {names}, got {exercise!r}") from exc
    return _SPECS[key]


@dataclass(frozen=True, slots=True)
class ThesisModel:
    """One row of the thesis's Table "2nd-order LTI model".

    Attributes
    ----------
    subject : str
        'S1' or 'S2'.
    exercise : Exercise
    intensity : str
        As printed ('4.5 km/h', '48 /min', ...).
    level : int
        1, 2 or 3 (the intensity's rank; the switch-model row).
    a1, a2, b1, b2 : float
        ARX parameters, convention of the module docstring.
    """

    subject: str
    exercise: Exercise
    intensity: str
    level: int
    a1: float
    a2: float
    b1: float
    b2: float

    @property
    def theta(self) -> NDArray[np.float64]:
        """``[a1, a2, b1, b2]`` as a new array."""
        return np.array([self.a1, self.a2, self.b1, self.b2])


_W, _C, _R = Exercise.WALKING, Exercise.CYCLING, Exercise.ROWING

THESIS_MODELS: tuple[ThesisModel, ...] = (
    ThesisModel("S1", _W, "4.5 km/h", 1, -1.0323, 0.1640, 0.1172, 4.1769),
    ThesisModel("S1", _W, "5.5 km/h", 2, -0.8034, -0.0700, 15.1587, -8.7281),
    ThesisModel("S1", _W, "6.5 km/h", 3, -0.9046, 0.0142, 6.0322, 0.4490),
    ThesisModel("S1", _C, "48 /min", 1, -1.1005, 0.2361, 0.1023, 3.3537),
    ThesisModel("S1", _C, "60 /min", 2, -1.1143, 0.1795, 2.0004, 0.0938),
    ThesisModel("S1", _C, "72 /min", 3, -1.0917, 0.1300, 6.0985, -4.6899),
    ThesisModel("S1", _R, "20 /min", 1, -1.2193, 0.4385, -0.4637, 14.7858),
    ThesisModel("S1", _R, "25 /min", 2, -1.1367, 0.2768, 9.7000, 3.2166),
    ThesisModel("S1", _R, "30 /min", 3, -1.1703, 0.2243, 33.7415, -27.3794),
    ThesisModel("S2", _W, "4.5 km/h", 1, -0.4696, -0.0737, 8.1702, 6.5464),
    ThesisModel("S2", _W, "5.5 km/h", 2, -0.7084, 0.0100, 13.3070, -1.3237),
    ThesisModel("S2", _W, "6.5 km/h", 3, -0.4836, -0.3032, 2.9962, 7.3352),
    ThesisModel("S2", _C, "48 /min", 1, -1.1084, 0.1821, 0.7262, 2.1152),
    ThesisModel("S2", _C, "60 /min", 2, -0.9604, 0.0327, 13.6206, -10.8870),
    ThesisModel("S2", _C, "72 /min", 3, -0.8887, -0.0285, 7.8862, -2.8568),
    ThesisModel("S2", _R, "20 /min", 1, -0.9212, 0.1268, 22.9027, -11.2361),
    ThesisModel("S2", _R, "25 /min", 2, -1.2824, 0.3249, 19.6925, -13.1839),
    ThesisModel("S2", _R, "30 /min", 3, -1.0602, 0.1497, 2.0681, 11.2466),
)
"""The 18 LS fits of the thesis (2 subjects x 3 exercises x 3 intensities)."""

MEAN_MODEL: tuple[float, float, float, float] = (-0.9698, 0.1119, 9.1032, -1.4981)
"""Thesis Table "Statistical properties of the parameters": mean ``(a1, a2, b1, b2)``."""

SD_MODEL: tuple[float, float, float, float] = (0.2311, 0.1727, 9.2870, 10.0628)
"""Thesis Table "Statistical properties of the parameters": sample SD ``(a1, a2, b1, b2)``."""


def thesis_models_array() -> NDArray[np.float64]:
    """The 18 rows as an ``(18, 4)`` array of ``[a1, a2, b1, b2]`` (a new copy)."""
    return np.array([m.theta for m in THESIS_MODELS])


def thesis_model(subject: str, exercise: str | Exercise, level: int) -> ThesisModel:
    """Return one row of the table by subject ('S1'/'S2'), exercise and level (1-3)."""
    ex = exercise_spec(exercise).exercise
    for m in THESIS_MODELS:
        if m.subject == subject and m.exercise == ex and m.level == level:
            return m
    raise InvalidInputError(
        f"no thesis model for subject={subject!r} (S1 or S2), level={level!r} (1, 2 or 3)"
    )


BENCHMARK_FLOOR_BPM: dict[tuple[str, str], float] = {
    ("S1", "walking"): 2.856,
    ("S1", "cycling"): 3.237,
    ("S1", "rowing"): 2.382,
    ("S2", "walking"): 2.707,
    ("S2", "cycling"): 2.905,
    ("S2", "rowing"): 4.127,
}
"""``docs/thesis.md``, "The switch-model benchmark": the noise-free floor (best-known
open-loop ER sequence with full knowledge of plant and profile), bpm."""

BENCHMARK_CAUSAL_REF_BPM: dict[tuple[str, str], float] = {
    ("S1", "walking"): 3.485,
    ("S1", "cycling"): 4.970,
    ("S1", "rowing"): 4.628,
    ("S2", "walking"): 3.215,
    ("S2", "cycling"): 4.155,
    ("S2", "rowing"): 4.665,
}
"""``docs/thesis.md``: receding-horizon control (30 samples) that knows the plant exactly
but not the future targets, bpm."""
