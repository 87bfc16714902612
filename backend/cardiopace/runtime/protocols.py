"""Session protocols: named sequences of phases with durations and targets.

A protocol starts with a rest phase (no target, ER = 0), in which the runtime measures
HR_rest and RespR_rest, followed by phases whose meaning depends on the protocol's mode:

- ``hr``: each phase has an HR target; the HR controller chooses ER_T;
- ``prbs``: each phase is one bit of the identification sequence with a fixed ER (open
  loop: ER_T is the bit's level, cued by the metronome and an on/off indicator);
- ``vo2-sbf``: each phase has a VO2 target; the thesis's self-biofeedback rule cues;
- ``vo2-control``: each phase has a VO2 target; a model-based VO2 controller chooses ER_T.

The mode follows from the protocol's name (``prbs``, ``vo2-sbf``, ``vo2-control``; any
other name is an HR protocol). Presets:

- ``hr-thesis``: the thesis's HR regulation protocol (section "Exercising Protocol"):
  rest 5 min, warm-up 10 min at 100 bpm, exercise 10 min at 115 bpm, cool-down 10 min at
  100 bpm;
- ``constant``: rest 5 min, then one phase of 20 min at 110 bpm (the target and duration
  can be edited);
- ``prbs``: rest 5 min, then the thesis's 20-bit PRBS (section "Experimental Protocols" of
  the VO2 chapter), 60 s per bit, between the exercise's two levels
  (:func:`cardiopace.science.prbs.prbs_phases`);
- ``vo2-sbf`` and ``vo2-control``: rest 5 min, high 10 min at 20 ml/min/kg, low 10 min at
  10 ml/min/kg (the thesis's SBF experiment).

A clinician may pass the phases as a table instead (:func:`protocol_from_phases`), checked
here: durations 10 s to 2 h, HR targets 40 to 220 bpm, VO2 targets 3 to 80 ml/min/kg,
PRBS levels inside the exercise's band, at most 50 phases, the rest phase at least 60 s so
that HR_rest rests on a minute of data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from cardiopace.science.prbs import prbs_phases
from cardiopace.science.presets import exercise_spec
from cardiopace.science.profile import HrProfile, Segment

__all__ = [
    "MAX_PHASES",
    "MIN_REST_S",
    "MODES",
    "PRESETS",
    "PRESET_NAMES",
    "Phase",
    "Protocol",
    "ProtocolError",
    "ProtocolMode",
    "get_protocol",
    "mode_of",
    "protocol_from_phases",
]

MIN_REST_S = 60.0
"""Shortest rest phase, s."""
MAX_PHASES = 50
"""Most phases in one protocol."""
_DURATION_RANGE = (10.0, 7200.0)
_TARGET_RANGE = (40.0, 220.0)
_VO2_RANGE = (3.0, 80.0)


class ProtocolMode(StrEnum):
    """What a protocol's phase targets mean (see the module docstring); each value is the
    string the API and the store use."""

    HR = "hr"
    PRBS = "prbs"
    VO2_SBF = "vo2-sbf"
    VO2_CONTROL = "vo2-control"

    @property
    def is_vo2(self) -> bool:
        """True for the VO2 modes (``vo2-sbf``, ``vo2-control``)."""
        return self in (ProtocolMode.VO2_SBF, ProtocolMode.VO2_CONTROL)


MODES = tuple(mode.value for mode in ProtocolMode)
"""What the phases' targets mean (see the module docstring)."""
_NAMED_MODES = {mode.value: mode for mode in ProtocolMode if mode is not ProtocolMode.HR}
_TARGET_FIELD = {
    ProtocolMode.HR: "target_bpm",
    ProtocolMode.PRBS: "er_hz",
    ProtocolMode.VO2_SBF: "target_vo2",
    ProtocolMode.VO2_CONTROL: "target_vo2",
}
"""The phase field that holds a control phase's target, by mode."""


def mode_of(name: str) -> ProtocolMode:
    """The mode of a protocol called ``name``: ``prbs``, ``vo2-sbf``, ``vo2-control`` or
    ``hr``."""
    return _NAMED_MODES.get(name, ProtocolMode.HR)


class ProtocolError(ValueError):
    """A protocol or a phase table is not acceptable; the message says why."""


@dataclass(frozen=True, slots=True)
class Phase:
    """One phase.

    Attributes
    ----------
    name : str
    duration_s : float, s
    target_bpm : float or None, bpm
        HR target (``hr`` mode); None for the rest phase.
    target_vo2 : float or None, ml/min/kg
        VO2 target (``vo2-*`` modes).
    er_hz : float or None, Hz
        The fixed ER of a PRBS bit (``prbs`` mode).
    bit : int or None
        The PRBS bit, 0 (low level) or 1 (high level).
    """

    name: str
    duration_s: float
    target_bpm: float | None
    target_vo2: float | None = None
    er_hz: float | None = None
    bit: int | None = None

    @property
    def is_rest(self) -> bool:
        """True for the rest phase (no target of any kind)."""
        return self.target_bpm is None and self.target_vo2 is None and self.er_hz is None


@dataclass(frozen=True, slots=True)
class Protocol:
    """A rest phase then control phases.

    Attributes
    ----------
    name : str
    phases : tuple of Phase
        ``phases[0]`` is the rest phase.
    """

    name: str
    phases: tuple[Phase, ...]

    @property
    def mode(self) -> ProtocolMode:
        """``hr``, ``prbs``, ``vo2-sbf`` or ``vo2-control``."""
        return mode_of(self.name)

    def vo2_target(self, t_prof: float) -> float | None:
        """VO2 target (ml/min/kg) at profile time ``t_prof`` (s since the end of rest);
        None outside a VO2 protocol; the last phase's target holds after the end."""
        if not self.mode.is_vo2:
            return None
        _, phase, _ = self.phase_at(self.rest_s + max(t_prof, 0.0))
        return phase.target_vo2

    @property
    def rest_s(self) -> float:
        """Duration of the rest phase, s."""
        return self.phases[0].duration_s

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return sum(p.duration_s for p in self.phases)

    @property
    def profile(self) -> HrProfile:
        """The control phases as an :class:`HrProfile` (t = 0 at the end of rest); the
        targets are 0 outside the ``hr`` mode."""
        return HrProfile(
            tuple(
                Segment(p.name, p.duration_s, float(p.target_bpm or 0.0)) for p in self.phases[1:]
            )
        )

    def phase_at(self, t: float) -> tuple[int, Phase, float]:
        """``(index, phase, seconds left in it)`` at session time ``t``; the last phase
        holds (with 0 s left) after the end."""
        acc = 0.0
        for i, p in enumerate(self.phases):
            acc += p.duration_s
            if t < acc:
                return i, p, acc - t
        return len(self.phases) - 1, self.phases[-1], 0.0

    def as_table(self) -> list[dict[str, object]]:
        """The phases as JSON-ready rows."""
        return [
            {
                "name": p.name,
                "duration_s": p.duration_s,
                "target_bpm": p.target_bpm,
                "target_vo2": p.target_vo2,
                "er_hz": p.er_hz,
                "bit": p.bit,
            }
            for p in self.phases
        ]


def _number(i: int, name: str, field: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"phase {i} ({name}): {field} must be a number") from exc
    if not math.isfinite(x):
        raise ProtocolError(f"phase {i} ({name}): {field} must be finite, got {value}")
    return x


def _check_phase(
    i: int,
    row: dict[str, object],
    rest: bool,
    mode: ProtocolMode,
    band: tuple[float, float] | None,
) -> Phase:
    name, duration = row.get("name"), row.get("duration_s")
    if not isinstance(name, str) or not 1 <= len(name.strip()) <= 40:
        raise ProtocolError(f"phase {i}: name must be a string of 1 to 40 characters")
    name = name.strip()
    d = _number(i, name, "duration_s", duration)
    lo, hi = (MIN_REST_S, _DURATION_RANGE[1]) if rest else _DURATION_RANGE
    if not lo <= d <= hi:
        raise ProtocolError(
            f"phase {i} ({name}): duration_s must satisfy {lo:g} <= duration_s <= {hi:g} s, "
            f"got {duration}"
        )
    needed = _TARGET_FIELD[mode]
    for other in ("target_bpm", "target_vo2", "er_hz"):
        if other != needed and row.get(other) is not None:
            raise ProtocolError(
                f"phase {i} ({name}): a {mode} protocol takes {needed}, not {other}"
            )
    if rest:
        if row.get(needed) is not None:
            raise ProtocolError(f"phase 0 ({name}) is the rest phase: its {needed} must be null")
        return Phase(name, d, None)
    if row.get(needed) is None:
        raise ProtocolError(f"phase {i} ({name}): {needed} must be a number")
    x = _number(i, name, needed, row.get(needed))
    if needed == "target_bpm":
        tlo, thi = _TARGET_RANGE
        if not tlo <= x <= thi:
            raise ProtocolError(
                f"phase {i} ({name}): target_bpm must satisfy {tlo:g} <= target_bpm <= "
                f"{thi:g} bpm, got {row.get(needed)}"
            )
        return Phase(name, d, x)
    if needed == "target_vo2":
        vlo, vhi = _VO2_RANGE
        if not vlo <= x <= vhi:
            raise ProtocolError(
                f"phase {i} ({name}): target_vo2 must satisfy {vlo:g} <= target_vo2 <= "
                f"{vhi:g} ml/min/kg, got {row.get(needed)}"
            )
        return Phase(name, d, None, target_vo2=x)
    blo, bhi = band if band is not None else (0.1, 5.0)
    if not blo <= x <= bhi:
        raise ProtocolError(
            f"phase {i} ({name}): er_hz must lie in the exercise's band [{blo:g}, {bhi:g}] Hz, "
            f"got {row.get(needed)}"
        )
    bit = row.get("bit")
    if bit is not None and bit not in (0, 1):
        raise ProtocolError(f"phase {i} ({name}): bit must be 0 or 1, got {bit!r}")
    return Phase(name, d, None, er_hz=x, bit=None if bit is None else int(bit))


def protocol_from_phases(
    name: str, phases: Sequence[object], *, exercise: str | None = None
) -> Protocol:
    """Build and check a protocol from rows ``{"name", "duration_s", "target_bpm"}`` (or
    ``target_vo2``, or ``er_hz`` and ``bit``, by the mode of ``name``).

    ``exercise`` gives the band a PRBS level must lie in.

    Raises
    ------
    ProtocolError
        Naming the phase and the field.
    """
    if not isinstance(phases, Sequence) or isinstance(phases, str | bytes):
        raise ProtocolError("phases must be a list of {name, duration_s, target_bpm}")
    if not 2 <= len(phases) <= MAX_PHASES:
        raise ProtocolError(
            f"phases must hold a rest phase and 1 to {MAX_PHASES - 1} control phases, "
            f"got {len(phases)} phases"
        )
    mode = mode_of(name)
    band = exercise_spec(exercise).band if exercise is not None else None
    out = []
    for i, row in enumerate(phases):
        if isinstance(row, Phase):
            row = {
                "name": row.name,
                "duration_s": row.duration_s,
                "target_bpm": row.target_bpm,
                "target_vo2": row.target_vo2,
                "er_hz": row.er_hz,
                "bit": row.bit,
            }
        if not isinstance(row, dict):
            raise ProtocolError(f"phase {i} must be an object with name, duration_s and a target")
        out.append(_check_phase(i, row, i == 0, mode, band))
    return Protocol(name, tuple(out))


PRESETS: dict[str, Protocol] = {
    "hr-thesis": protocol_from_phases(
        "hr-thesis",
        [
            Phase("rest", 300.0, None),
            Phase("warm-up", 600.0, 100.0),
            Phase("exercise", 600.0, 115.0),
            Phase("cool-down", 600.0, 100.0),
        ],
    ),
    "constant": protocol_from_phases(
        "constant", [Phase("rest", 300.0, None), Phase("exercise", 1200.0, 110.0)]
    ),
    **{
        name: protocol_from_phases(
            name,
            [
                Phase("rest", 300.0, None),
                Phase("high", 600.0, None, target_vo2=20.0),
                Phase("low", 600.0, None, target_vo2=10.0),
            ],
        )
        for name in ("vo2-sbf", "vo2-control")
    },
}
"""The preset protocols by name (``prbs`` depends on the exercise: :func:`get_protocol`)."""
PRESET_NAMES = (*PRESETS, "prbs")


def get_protocol(
    name: str, phases: Sequence[object] | None = None, *, exercise: str | None = None
) -> Protocol:
    """The preset ``name``, or ``phases`` checked under that name when given.

    ``prbs`` without phases is built for ``exercise`` (the thesis's levels, 60 s a bit).

    Raises
    ------
    ProtocolError
        For an unknown preset without phases, or a bad table.
    """
    if phases is not None:
        return protocol_from_phases(name, phases, exercise=exercise)
    if name == "prbs":
        if exercise is None:
            raise ProtocolError("the prbs preset needs the exercise (its ER levels depend on it)")
        return protocol_from_phases(
            name,
            [{"name": "rest", "duration_s": 300.0}, *prbs_phases(exercise)],
            exercise=exercise,
        )
    try:
        return PRESETS[name]
    except KeyError:
        raise ProtocolError(
            f"protocol must be one of {', '.join(PRESET_NAMES)} (or give phases), got {name!r}"
        ) from None
