"""The safety supervisor's data: its configuration, its state, its alarms and cues.

The rules that read and return them are in :mod:`cardiopace.science.safety`, whose
module docstring states each rule and its defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from cardiopace.science._checks import check_band, check_positive
from cardiopace.science.cues import Cue
from cardiopace.science.errors import InvalidInputError
from cardiopace.science.physiology import hr_max
from cardiopace.science.presets import TS

__all__ = [
    "CEILING_FRACTION",
    "CEILING_GUARD_RAILS",
    "CUE_TTL_S",
    "HR_VALID_RANGE",
    "MAX_STEP_HZ",
    "MISSING_KINDS",
    "PRIORITY",
    "Alarm",
    "CueReason",
    "EventAction",
    "EventKind",
    "Priority",
    "SafetyConfig",
    "SafetyEvent",
    "SafetyState",
    "SupervisedCue",
]

HR_VALID_RANGE: tuple[float, float] = (30.0, 230.0)
"""Plausible HR, bpm; values outside are treated as missing."""
MAX_STEP_HZ = 0.1
"""ER_T's largest rise per 10-s tick, Hz (rule 1): 6 steps, revolutions or strokes per
minute."""
CUE_TTL_S = 15.0
"""A cue's lifetime, session s: one tick and a half (rule 4, expiry)."""
CEILING_FRACTION = 0.85
"""Default HR ceiling as a fraction of HRmax (top of the thesis's aerobic zone)."""
CEILING_GUARD_RAILS: tuple[float, float] = (0.50, 0.95)
"""Allowed clinician ceilings as fractions of HRmax."""


class Priority(StrEnum):
    """How urgently the clinician must look."""

    HIGH = "high"
    MEDIUM = "medium"
    LOW = "low"


class EventKind(StrEnum):
    """What an alarm or a logged event is about."""

    HR_CEILING = "hr_ceiling"
    NO_HR = "no_hr"
    HR_IMPLAUSIBLE = "hr_implausible"
    FLATLINE = "flatline"
    HR_UNAVAILABLE = "hr_unavailable"
    ER_TARGET_INVALID = "er_target_invalid"
    STOPPED = "stopped"
    LOOP_ON = "loop_on"
    LOOP_OFF = "loop_off"


class EventAction(StrEnum):
    """An alarm raised or cleared, or an action logged."""

    RAISED = "raised"
    CLEARED = "cleared"
    LOGGED = "logged"


class CueReason(StrEnum):
    """Which rule chose the cue."""

    CONTROL = "control"
    HR_CEILING = "hr_ceiling"
    HR_MISSING = "hr_missing"
    ER_MISSING = "er_missing"
    NO_CONTROLLER = "no_controller"
    STOPPED = "stopped"


PRIORITY: dict[EventKind, Priority] = {
    EventKind.HR_CEILING: Priority.HIGH,
    EventKind.NO_HR: Priority.MEDIUM,
    EventKind.HR_IMPLAUSIBLE: Priority.MEDIUM,
    EventKind.FLATLINE: Priority.MEDIUM,
    EventKind.HR_UNAVAILABLE: Priority.MEDIUM,
    EventKind.ER_TARGET_INVALID: Priority.MEDIUM,
    # a stop may be the subject in distress: the clinician must see it at once
    EventKind.STOPPED: Priority.HIGH,
    EventKind.LOOP_ON: Priority.LOW,
    EventKind.LOOP_OFF: Priority.LOW,
}

MISSING_KINDS = (
    EventKind.NO_HR,
    EventKind.HR_IMPLAUSIBLE,
    EventKind.FLATLINE,
    EventKind.HR_UNAVAILABLE,
)

_UNITS = {
    "max_step_hz": "Hz",
    "ceiling_hold_s": "s",
    "ceiling_clear_s": "s",
    "no_hr_timeout_s": "s",
    "flatline_s": "s",
    "flatline_spread_bpm": "bpm",
    "cue_ttl_s": "s",
    "tick_s": "s",
    "alarm_latency_s": "s",
}


@dataclass(frozen=True, slots=True)
class Alarm:
    """An active alarm.

    Attributes
    ----------
    kind : EventKind
    priority : Priority
    raised_at : float, s
    message : str
    """

    kind: EventKind
    priority: Priority
    raised_at: float
    message: str


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """An alarm raised or cleared, or an action logged (stop, loop on / off).

    Attributes
    ----------
    kind : EventKind
    priority : Priority
    t : float, s
    message : str
    action : EventAction
    who : str or None
        Who acted (stop, loop on / off); None for alarms.
    """

    kind: EventKind
    priority: Priority
    t: float
    message: str
    action: EventAction
    who: str | None = None


@dataclass(frozen=True, slots=True)
class SupervisedCue:
    """What may go to the subject after the safety rules.

    Attributes
    ----------
    cue : Cue
    er_target : float or None, Hz
        Inside the band; None with STOP.
    beep_period_s : float or None, s
        ``1 / er_target``; None (beep off) with STOP.
    issued_at, expires_at : float, s
        The subject screen drops the cue at ``expires_at`` (:func:`is_stale`).
    deliver_to_subject : bool
        False in advisory mode (clinician only); a STOP is always delivered.
    reason : CueReason
    alarms : tuple of Alarm
        Active after this call.
    events : tuple of SafetyEvent
        Raised, cleared or logged by this call.
    """

    cue: Cue
    er_target: float | None
    beep_period_s: float | None
    issued_at: float
    expires_at: float
    deliver_to_subject: bool
    reason: CueReason
    alarms: tuple[Alarm, ...] = ()
    events: tuple[SafetyEvent, ...] = ()


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """The supervisor's limits for one session.

    Parameters
    ----------
    band : tuple of float, Hz
        Exercise band ``(lo, hi)``, ``0 < lo < hi``.
    age : float, years
        10 to 100; gives HRmax = 220 - age.
    hr_ceiling_bpm : float or None, bpm
        The clinician's ceiling, within 50-95 % of HRmax; None: 85 % of HRmax.
    max_step_hz : float, Hz
        Largest rise (and, unless ``max_fall_hz`` is set, ordinary fall) of ER_T per tick;
        default 0.1.
    max_fall_hz : float or None, Hz
        Largest ordinary fall of ER_T per tick; None (default): ``max_step_hz``.
    ceiling_hold_s : float, s
        HR above the ceiling this long raises ``hr_ceiling``; default 10.
    ceiling_clear_s : float, s
        HR at or below the ceiling this long clears ``hr_ceiling``; default 10.
    no_hr_timeout_s : float, s
        No plausible HR this long raises ``no_hr``; default 5.
    flatline_s, flatline_spread_bpm : float, s and bpm
        HR within a spread below ``flatline_spread_bpm`` for ``flatline_s`` is flat-lined;
        defaults 30 s and 0.5 bpm.
    hr_valid_range : tuple of float, bpm
        Plausible HR, inclusive; default (30, 230).
    cue_ttl_s : float, s
        Cue lifetime, > ``tick_s``; default 15.
    tick_s : float, s
        Control tick; default 10 (thesis Ts).
    alarm_latency_s : float, s
        Call :func:`check` at least this often; default 1.
    start_in_advisory : bool
        True (default): cues go to the clinician only until :func:`loop_on`.

    Raises
    ------
    InvalidInputError
        Naming the argument and its allowed range.
    """

    band: tuple[float, float]
    age: float
    hr_ceiling_bpm: float | None = None
    max_step_hz: float = MAX_STEP_HZ
    max_fall_hz: float | None = None
    ceiling_hold_s: float = 10.0
    ceiling_clear_s: float = 10.0
    no_hr_timeout_s: float = 5.0
    flatline_s: float = 30.0
    flatline_spread_bpm: float = 0.5
    hr_valid_range: tuple[float, float] = HR_VALID_RANGE
    cue_ttl_s: float = CUE_TTL_S
    tick_s: float = TS
    alarm_latency_s: float = 1.0
    start_in_advisory: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "band", check_band(self.band, "band"))
        hmax = hr_max(self.age)  # validates age
        object.__setattr__(self, "age", float(self.age))
        for name, unit in _UNITS.items():
            object.__setattr__(self, name, check_positive(getattr(self, name), name, unit=unit))
        object.__setattr__(
            self, "hr_valid_range", check_band(self.hr_valid_range, "hr_valid_range")
        )
        if self.max_fall_hz is not None:
            fall = check_positive(self.max_fall_hz, "max_fall_hz", unit="Hz")
            object.__setattr__(self, "max_fall_hz", fall)
        if self.cue_ttl_s <= self.tick_s:
            raise InvalidInputError(
                f"cue_ttl_s must be > tick_s ({self.tick_s:g} s) so that a fresh cue outlives "
                f"the tick, got {self.cue_ttl_s:g} s"
            )
        if self.hr_ceiling_bpm is not None:
            lo_f, hi_f = CEILING_GUARD_RAILS
            lo, hi = lo_f * hmax, hi_f * hmax
            try:
                v = float(self.hr_ceiling_bpm)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(
                    f"hr_ceiling_bpm must be a number, got {self.hr_ceiling_bpm!r}"
                ) from exc
            if not (math.isfinite(v) and lo <= v <= hi):
                raise InvalidInputError(
                    f"hr_ceiling_bpm must lie within the guard rails {lo_f:.0%} to {hi_f:.0%} "
                    f"of HRmax ({lo:.1f} to {hi:.1f} bpm at age {self.age:g}), got {v}"
                )
            object.__setattr__(self, "hr_ceiling_bpm", v)
        vlo, vhi = self.hr_valid_range
        if not vlo <= self.ceiling_bpm < vhi:
            raise InvalidInputError(
                f"the HR ceiling ({self.ceiling_bpm:.1f} bpm) must lie inside hr_valid_range "
                f"[{vlo:g}, {vhi:g}) bpm, or it could never be seen"
            )

    @property
    def hr_max_bpm(self) -> float:
        """Age-predicted HRmax, bpm."""
        return hr_max(self.age)

    @property
    def ceiling_bpm(self) -> float:
        """The ceiling in force, bpm: the clinician's, else 85 % of HRmax."""
        if self.hr_ceiling_bpm is not None:
            return self.hr_ceiling_bpm
        return CEILING_FRACTION * self.hr_max_bpm

    @property
    def midpoint_hz(self) -> float:
        """The band's midpoint, Hz: the highest ER_T cued on missing HR."""
        return 0.5 * (self.band[0] + self.band[1])


@dataclass(frozen=True, slots=True)
class SafetyState:
    """The supervisor's memory (frozen; each call returns a new one).

    Attributes
    ----------
    config : SafetyConfig
    started_at : float, s
        Reference of the no-HR watchdog before the first sample.
    last_hr_t, last_hr_bpm : float or None
        Last plausible sample, s and bpm.
    last_sample_t : float or None, s
        Last sample of any kind (samples must come in time order).
    hr_history : tuple of (t, bpm)
        Plausible samples of the last ``flatline_s`` (plus the one just before).
    above_ceiling_since : float or None, s
        Start of the current run of samples above the ceiling.
    below_ceiling_since : float or None, s
        Start of the current run of samples at or below it.
    last_tick_t : float or None, s
    last_er_target : float or None, Hz
        Last supervised ER_T (the rate limit's reference).
    last_cue : Cue or None
        Last controller-chosen cue (the HAS hysteresis).
    loop_on : bool
        Cues go to the subject.
    stopped_at : float or None, s
    stopped_by : str or None
    alarms : tuple of Alarm
        Active alarms, in the order raised.
    """

    config: SafetyConfig
    started_at: float
    last_hr_t: float | None = None
    last_hr_bpm: float | None = None
    last_sample_t: float | None = None
    hr_history: tuple[tuple[float, float], ...] = ()
    above_ceiling_since: float | None = None
    below_ceiling_since: float | None = None
    last_tick_t: float | None = None
    last_er_target: float | None = None
    last_cue: Cue | None = None
    loop_on: bool = False
    stopped_at: float | None = None
    stopped_by: str | None = None
    alarms: tuple[Alarm, ...] = ()

    @property
    def stopped(self) -> bool:
        """True once :func:`stop` was called."""
        return self.stopped_at is not None

    def alarm(self, kind: EventKind) -> Alarm | None:
        """The active alarm of ``kind``, or None."""
        for a in self.alarms:
            if a.kind is kind:
                return a
        return None

    def has_alarm(self, kind: EventKind) -> bool:
        """True if an alarm of ``kind`` is active."""
        return self.alarm(kind) is not None
