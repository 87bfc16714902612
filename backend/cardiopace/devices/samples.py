"""Typed sample records that every device adapter produces.

Each record is a frozen dataclass stamped with ``t``, the time in seconds on the device's
own clock (the ingest layer maps it to session time). Fields are validated on
construction: a record that exists is finite and inside a plausible physiological range,
so downstream code need not check again. Invalid values raise
:class:`~cardiopace.devices.errors.InvalidSampleError` naming the field and its range.

The ranges are deliberately wider than the science core's beat-rejection rules
(:mod:`cardiopace.science.heart_rate`): they reject values no sensor should report, and
leave artefact rejection to the science core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cardiopace.devices.errors import InvalidSampleError

__all__ = [
    "ACC_MAX_MS2",
    "BPM_MAX",
    "CADENCE_MAX_HZ",
    "RR_MAX_S",
    "RR_MIN_S",
    "AccSample",
    "CadenceSample",
    "HrSample",
    "RespSample",
    "RrSample",
    "Sample",
]

BPM_MAX = 300.0
"""Highest heart rate a sample may carry, bpm (0 is allowed: many sensors send 0 for no
contact; the safety rules treat it as missing)."""
RR_MIN_S = 0.2
"""Shortest R-R interval a sample may carry, s (300 bpm)."""
RR_MAX_S = 3.0
"""Longest R-R interval a sample may carry, s (20 bpm)."""
ACC_MAX_MS2 = 16 * 9.80665
"""Largest magnitude of one accelerometer axis, m/s² (±16 g, the widest common range)."""
CADENCE_MAX_HZ = 5.0
"""Highest cadence or stroke rate a sample may carry, Hz (300 /min)."""


def _finite(name: str, value: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidSampleError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(x):
        raise InvalidSampleError(f"{name} must be finite, got {value!r}")
    return x


def _in_range(name: str, value: float, lo: float, hi: float, unit: str) -> None:
    x = _finite(name, value)
    if not lo <= x <= hi:
        raise InvalidSampleError(
            f"{name} must satisfy {lo:g} <= {name} <= {hi:g} {unit}, got {x:g}"
        )


def _check_t(t: float) -> None:
    if _finite("t", t) < 0.0:
        raise InvalidSampleError(f"t must be >= 0 s, got {t!r}")


@dataclass(frozen=True, slots=True)
class HrSample:
    """One heart-rate reading.

    Attributes
    ----------
    t : float, s
        Device clock, >= 0.
    bpm : float, bpm
        Heart rate, in ``[0, BPM_MAX]``.
    """

    t: float
    bpm: float

    def __post_init__(self) -> None:
        _check_t(self.t)
        _in_range("bpm", self.bpm, 0.0, BPM_MAX, "bpm")


@dataclass(frozen=True, slots=True)
class RrSample:
    """One R-R interval, stamped at the beat that ends it.

    Attributes
    ----------
    t : float, s
        Device clock, >= 0.
    rr_s : float, s
        Interval, in ``[RR_MIN_S, RR_MAX_S]``.
    """

    t: float
    rr_s: float

    def __post_init__(self) -> None:
        _check_t(self.t)
        _in_range("rr_s", self.rr_s, RR_MIN_S, RR_MAX_S, "s")


@dataclass(frozen=True, slots=True)
class AccSample:
    """One three-axis accelerometer reading.

    Attributes
    ----------
    t : float, s
        Device clock, >= 0.
    ax, ay, az : float, m/s²
        Acceleration per axis, each in ``[-ACC_MAX_MS2, ACC_MAX_MS2]``.
    """

    t: float
    ax: float
    ay: float
    az: float

    def __post_init__(self) -> None:
        _check_t(self.t)
        for name in ("ax", "ay", "az"):
            _in_range(name, getattr(self, name), -ACC_MAX_MS2, ACC_MAX_MS2, "m/s²")


@dataclass(frozen=True, slots=True)
class RespSample:
    """One respiratory-belt reading.

    Attributes
    ----------
    t : float, s
        Device clock, >= 0.
    value : float, arbitrary units
        Belt signal (stretch or pressure, device units); any finite value.
    """

    t: float
    value: float

    def __post_init__(self) -> None:
        _check_t(self.t)
        _finite("value", self.value)


@dataclass(frozen=True, slots=True)
class CadenceSample:
    """One cadence or stroke-rate reading from an ergometer or rower.

    Attributes
    ----------
    t : float, s
        Device clock, >= 0.
    hz : float, Hz
        Pedal revolutions, strokes or steps per second, in ``[0, CADENCE_MAX_HZ]``.
    """

    t: float
    hz: float

    def __post_init__(self) -> None:
        _check_t(self.t)
        _in_range("hz", self.hz, 0.0, CADENCE_MAX_HZ, "Hz")


Sample = HrSample | RrSample | AccSample | RespSample | CadenceSample
"""Any sample record."""
