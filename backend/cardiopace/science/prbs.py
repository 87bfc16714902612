"""The thesis's pseudo-random binary sequence (PRBS) for identification sessions.

The identification protocol of the VO2 chapter switches the cued exercise rate between
two levels according to a fixed 20-bit binary code (0: the low level, 1: the high level),
cued by beep and LED. The code and the levels of cycling and rowing are the thesis's; a
bit lasts ``bit_s`` seconds (60 s by default, a choice: the thesis does not print the bit
length; 60 s is six control samples, long enough for ΔHR to move most of the way towards
its new level, whose dominant time constant is about 50 s for the mean model, pole 0.836
at Ts = 10 s).

Default levels (Hz = per minute / 60):

- cycling: 48 and 60 pedals/min = 0.8 and 1.0 Hz (thesis);
- rowing: 28 and 30 strokes/min = 0.4667 and 0.5 Hz (thesis);
- walking: the thesis has no PRBS walking session. This module uses 0.96 and 1.2 Hz,
  the mean cadences of the 4.5 km/h and 6.5 km/h bouts (``exercise_spec("walking")
  .intensity_er``, rounded), which are inside the walking band 0.36-1.4 Hz and have the
  same high/low ratio (1.25) as the cycling levels.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption", section on the
identification data ("pseudo random binary sequence (PRBS) signal at two different levels
of intensity"), after Su et al. 2007; ``docs/thesis.md``, "VO2 estimation".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.presets import TS, Exercise, exercise_spec

__all__ = [
    "PRBS_BITS",
    "PRBS_LEVELS_HZ",
    "prbs_levels",
    "prbs_phases",
    "prbs_signal",
]

PRBS_BITS: tuple[int, ...] = (1, 0, 0, 1, 0, 1, 1, 1, 0, 1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 0)
"""The thesis's 20-bit code (``docs/thesis.md``): 1 = high ER, 0 = low ER."""

PRBS_LEVELS_HZ: dict[Exercise, tuple[float, float]] = {
    Exercise.CYCLING: (48.0 / 60.0, 60.0 / 60.0),
    Exercise.ROWING: (28.0 / 60.0, 30.0 / 60.0),
    Exercise.WALKING: (0.96, 1.2),
}
"""Default ``(low, high)`` ER per exercise, Hz (module docstring)."""


def prbs_levels(
    exercise: str | Exercise, *, low_hz: float | None = None, high_hz: float | None = None
) -> tuple[float, float]:
    """The ``(low, high)`` ER levels of ``exercise``, defaults overridden and checked.

    Parameters
    ----------
    exercise : str or Exercise
        'walking', 'cycling' or 'rowing'.
    low_hz, high_hz : float, optional, Hz
        Override the default levels; must satisfy ``band_lo <= low < high <= band_hi``
        with the exercise's band.

    Returns
    -------
    tuple of float, Hz

    Raises
    ------
    InvalidInputError
        Unknown exercise, levels not finite, not increasing, or outside the band.

    References
    ----------
    Thesis, chapter "Estimation and Control of Oxygen Consumption" (the PRBS levels).
    """
    spec = exercise_spec(exercise)
    d_lo, d_hi = PRBS_LEVELS_HZ[spec.exercise]
    lo = d_lo if low_hz is None else _as_float(low_hz, "low_hz")
    hi = d_hi if high_hz is None else _as_float(high_hz, "high_hz")
    b_lo, b_hi = spec.band
    if not (b_lo <= lo < hi <= b_hi):
        raise InvalidInputError(
            f"PRBS levels must satisfy {b_lo} <= low_hz < high_hz <= {b_hi} Hz "
            f"(the {spec.exercise.value} band), got low_hz={lo}, high_hz={hi}"
        )
    return lo, hi


def _as_float(x: Any, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {x!r}") from exc
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} must be finite, got {v}")
    return v


def prbs_phases(
    exercise: str | Exercise,
    *,
    bit_s: float = 60.0,
    low_hz: float | None = None,
    high_hz: float | None = None,
) -> list[dict[str, Any]]:
    """The PRBS identification protocol as a list of phases, one per bit.

    Parameters
    ----------
    exercise : str or Exercise
    bit_s : float, s
        Duration of one bit (> 0; default 60 s, see the module docstring).
    low_hz, high_hz : float, optional, Hz
        ER of bit 0 and bit 1 (defaults: :data:`PRBS_LEVELS_HZ`), inside the band.

    Returns
    -------
    list of dict
        ``{"name": "bit 1", "duration_s": bit_s, "er_hz": ..., "bit": 0 | 1}`` for the
        20 bits of :data:`PRBS_BITS`, in order.

    References
    ----------
    Thesis, chapter "Estimation and Control of Oxygen Consumption" (the PRBS code).

    Examples
    --------
    >>> [p["er_hz"] for p in prbs_phases("cycling")[:3]]
    [1.0, 0.8, 0.8]
    """
    bit = check_positive(bit_s, "bit_s", unit="s")
    lo, hi = prbs_levels(exercise, low_hz=low_hz, high_hz=high_hz)
    return [
        {"name": f"bit {i}", "duration_s": bit, "er_hz": hi if b else lo, "bit": b}
        for i, b in enumerate(PRBS_BITS, start=1)
    ]


def prbs_signal(
    exercise: str | Exercise,
    *,
    ts: float = TS,
    bit_s: float = 60.0,
    low_hz: float | None = None,
    high_hz: float | None = None,
) -> NDArray[np.float64]:
    """The cued ER per control period over the 20 bits, Hz.

    Element ``k`` is the ER cued over ``[k ts, (k + 1) ts)`` from the start of the
    sequence; ``bit_s`` must be a whole multiple of ``ts`` so every period has one level.

    Parameters
    ----------
    exercise : str or Exercise
    ts : float, s
        Control period (> 0).
    bit_s : float, s
    low_hz, high_hz : float, optional, Hz

    Returns
    -------
    ndarray, Hz
        ``20 bit_s / ts`` samples.
    """
    step = check_positive(ts, "ts", unit="s")
    bit = check_positive(bit_s, "bit_s", unit="s")
    per_bit = round(bit / step)
    if per_bit < 1 or not math.isclose(per_bit * step, bit, rel_tol=1e-9):
        raise InvalidInputError(
            f"bit_s must be a whole multiple of ts = {step} s, got bit_s = {bit} s"
        )
    phases = prbs_phases(exercise, bit_s=bit, low_hz=low_hz, high_hz=high_hz)
    return np.repeat(np.array([p["er_hz"] for p in phases], dtype=np.float64), per_bit)
