"""Physiology formulas: HRmax, VO2max, VO2rest, Karvonen targets and %HRmax zones.

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption", section "Estimating Rest
and Maximum VO2", with the corrections of ``docs/thesis.md``:

- HRmax = 220 - age (Fox et al. 1971).
- VO2max = 15.33 * HRmax / HRrest, ml/min/kg (Uth et al., Eur J Appl Physiol 2004,
  doi:10.1007/s00421-003-0988-y).
- VO2rest from the Harris-Benedict equations (Harris & Benedict 1918), which give a basal
  energy expenditure in kcal/day, not l/min as the thesis prints. It is converted to
  oxygen with an energy equivalent of 4.825 kcal per litre of O2 (the value for a
  respiratory exchange ratio of about 0.82, a mixed diet at rest; Weir 1949), then divided
  by body mass.
- Karvonen heart-rate reserve targets (Karvonen et al. 1957): HR_T = HRrest + k (HRmax -
  HRrest).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from cardiopace.science._checks import check_range
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "AGE_RANGE",
    "HEIGHT_RANGE",
    "HR_REST_RANGE",
    "KCAL_PER_LITRE_O2",
    "MASS_RANGE",
    "Sex",
    "Zone",
    "hr_max",
    "hr_zones",
    "karvonen_target",
    "pct_hr_max",
    "vo2_max",
    "vo2_rest",
]

AGE_RANGE = (10.0, 100.0)
"""Accepted age, years."""
MASS_RANGE = (20.0, 250.0)
"""Accepted body mass, kg."""
HEIGHT_RANGE = (100.0, 230.0)
"""Accepted height, cm."""
HR_REST_RANGE = (30.0, 120.0)
"""Accepted resting heart rate, bpm."""

KCAL_PER_LITRE_O2 = 4.825
"""Energy equivalent of oxygen, kcal per litre (RER ~0.82)."""

_UTH_FACTOR = 15.33
_MIN_PER_DAY = 1440.0


class Sex(StrEnum):
    """Sex as the Harris-Benedict equations distinguish it."""

    MALE = "male"
    FEMALE = "female"


def _age(age: float) -> float:
    return check_range(age, "age", *AGE_RANGE, unit="years")


def hr_max(age: float) -> float:
    """Age-predicted maximal heart rate ``220 - age``.

    Parameters
    ----------
    age : float, years
        10 to 100.

    Returns
    -------
    float, bpm
    """
    return 220.0 - _age(age)


def vo2_max(age: float, hr_rest: float) -> float:
    """Maximal oxygen uptake from the heart-rate ratio (Uth et al. 2004).

    Parameters
    ----------
    age : float, years
        10 to 100.
    hr_rest : float, bpm
        Resting heart rate, 30 to 120.

    Returns
    -------
    float, ml/min/kg
        ``15.33 * HRmax / HRrest``.

    Examples
    --------
    >>> round(vo2_max(25, 60), 2)
    49.82
    """
    hr_r = check_range(hr_rest, "hr_rest", *HR_REST_RANGE, unit="bpm")
    return _UTH_FACTOR * hr_max(age) / hr_r


def vo2_rest(sex: str | Sex, age: float, mass_kg: float, height_cm: float) -> float:
    """Resting oxygen uptake from the Harris-Benedict basal energy expenditure.

    Parameters
    ----------
    sex : {'male', 'female'}
    age : float, years
        10 to 100.
    mass_kg : float, kg
        20 to 250.
    height_cm : float, cm
        100 to 230.

    Returns
    -------
    float, ml/min/kg
        ``BEE / 1440 / 4.825 * 1000 / mass``, BEE in kcal/day.

    Examples
    --------
    Thesis subject S1 (male, 25 years, 75 kg, 175 cm): BEE = 1804.4 kcal/day,

    >>> round(vo2_rest("male", 25, 75, 175), 3)
    3.463
    """
    try:
        s = Sex(sex)
    except ValueError as exc:
        raise InvalidInputError(f"sex must be 'male' or 'female', got {sex!r}") from exc
    a = _age(age)
    m = check_range(mass_kg, "mass_kg", *MASS_RANGE, unit="kg")
    h = check_range(height_cm, "height_cm", *HEIGHT_RANGE, unit="cm")
    if s is Sex.MALE:
        bee = 66.5 + 13.75 * m + 5.003 * h - 6.755 * a
    else:
        bee = 655.1 + 9.563 * m + 1.850 * h - 4.676 * a
    ml_o2_per_min = bee / _MIN_PER_DAY / KCAL_PER_LITRE_O2 * 1000.0
    return ml_o2_per_min / m


def karvonen_target(intensity: float, age: float, hr_rest: float) -> float:
    """Target heart rate at a fraction of the heart-rate reserve (Karvonen).

    Parameters
    ----------
    intensity : float
        Fraction of the heart-rate reserve, 0 to 1 (0.6 means 60 %).
    age : float, years
        10 to 100.
    hr_rest : float, bpm
        Resting heart rate, 30 to 120.

    Returns
    -------
    float, bpm
        ``HRrest + intensity * (HRmax - HRrest)``.

    References
    ----------
    M. J. Karvonen, E. Kentala and O. Mustala, "The effects of training on heart rate; a
    longitudinal study", Ann. Med. Exp. Biol. Fenn. 35 (1957) 307-315.
    """
    k = check_range(intensity, "intensity", 0.0, 1.0)
    hr_r = check_range(hr_rest, "hr_rest", *HR_REST_RANGE, unit="bpm")
    hmax = hr_max(age)
    if hmax <= hr_r:
        raise InvalidInputError(f"hr_rest must be below HRmax = {hmax} bpm, got {hr_r}")
    return hr_r + k * (hmax - hr_r)


def pct_hr_max(hr: float, age: float) -> float:
    """Heart rate as a fraction of the age-predicted maximum.

    Parameters
    ----------
    hr : float, bpm
        0 to 260.
    age : float, years
        10 to 100.

    Returns
    -------
    float
        ``hr / (220 - age)``; 0.7 means 70 % of HRmax.

    References
    ----------
    Thesis, chapter "Estimation and Control of Oxygen Consumption" (Δ%HRmax as an input of
    the VO2 estimator) and chapter "Modelling and Control of Heart Rate", Introduction (the
    aerobic zone, 35-85 % HRmax).
    """
    h = check_range(hr, "hr", 0.0, 260.0, unit="bpm")
    return h / hr_max(age)


@dataclass(frozen=True, slots=True)
class Zone:
    """A training zone as a band of heart rate.

    Attributes
    ----------
    name : str
    lo_pct, hi_pct : float, % HRmax
    lo_bpm, hi_bpm : float, bpm
    """

    name: str
    lo_pct: float
    hi_pct: float
    lo_bpm: float
    hi_bpm: float


_ZONES: tuple[tuple[str, float, float], ...] = (
    ("very light", 50.0, 60.0),
    ("light", 60.0, 70.0),
    ("moderate", 70.0, 80.0),
    ("hard", 80.0, 90.0),
    ("maximum", 90.0, 100.0),
)


def hr_zones(age: float) -> tuple[Zone, ...]:
    """The five conventional %HRmax zones (50-60-70-80-90-100 %) in bpm for ``age``.

    The thesis's aerobic zone (35-85 % HRmax, chapter "Modelling and Control of Heart
    Rate", Introduction) spans the first four.
    """
    hmax = hr_max(age)
    return tuple(Zone(n, lo, hi, hmax * lo / 100.0, hmax * hi / 100.0) for n, lo, hi in _ZONES)
