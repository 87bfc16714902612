"""Session protocols: named sequences of phases with durations and HR targets.

A protocol starts with a rest phase (no target, ER = 0), in which the runtime measures
HR_rest and RespR_rest, followed by control phases, each with a constant HR target.
Presets:

- ``hr-thesis``: the thesis's HR regulation protocol (section "Exercising Protocol"):
  rest 5 min, warm-up 10 min at 100 bpm, exercise 10 min at 115 bpm, cool-down 10 min at
  100 bpm;
- ``constant``: rest 5 min, then one phase of 20 min at 110 bpm (the target and duration
  can be edited).

A clinician may pass the phases as a table instead (:func:`protocol_from_phases`), checked
here: durations 10 s to 2 h, targets 40 to 220 bpm, at most 50 phases, the rest phase at
least 60 s so that HR_rest rests on a minute of data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from cardiopace.science.profile import HrProfile, Segment

__all__ = [
    "MAX_PHASES",
    "MIN_REST_S",
    "PRESETS",
    "Phase",
    "Protocol",
    "ProtocolError",
    "get_protocol",
    "protocol_from_phases",
]

MIN_REST_S = 60.0
"""Shortest rest phase, s."""
MAX_PHASES = 50
"""Most phases in one protocol."""
_DURATION_RANGE = (10.0, 7200.0)
_TARGET_RANGE = (40.0, 220.0)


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
        None for the rest phase.
    """

    name: str
    duration_s: float
    target_bpm: float | None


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
    def rest_s(self) -> float:
        """Duration of the rest phase, s."""
        return self.phases[0].duration_s

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return sum(p.duration_s for p in self.phases)

    @property
    def profile(self) -> HrProfile:
        """The control phases as an :class:`HrProfile` (t = 0 at the end of rest)."""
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
            {"name": p.name, "duration_s": p.duration_s, "target_bpm": p.target_bpm}
            for p in self.phases
        ]


def _check_phase(i: int, name: object, duration: object, target: object, rest: bool) -> Phase:
    if not isinstance(name, str) or not 1 <= len(name.strip()) <= 40:
        raise ProtocolError(f"phase {i}: name must be a string of 1 to 40 characters")
    try:
        d = float(duration)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"phase {i} ({name}): duration_s must be a number") from exc
    lo, hi = (MIN_REST_S, _DURATION_RANGE[1]) if rest else _DURATION_RANGE
    if not (math.isfinite(d) and lo <= d <= hi):
        raise ProtocolError(
            f"phase {i} ({name}): duration_s must satisfy {lo:g} <= duration_s <= {hi:g} s, "
            f"got {duration}"
        )
    if rest:
        if target is not None:
            raise ProtocolError(f"phase 0 ({name}) is the rest phase: its target_bpm must be null")
        return Phase(name.strip(), d, None)
    try:
        tg = float(target)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"phase {i} ({name}): target_bpm must be a number") from exc
    tlo, thi = _TARGET_RANGE
    if not (math.isfinite(tg) and tlo <= tg <= thi):
        raise ProtocolError(
            f"phase {i} ({name}): target_bpm must satisfy {tlo:g} <= target_bpm <= {thi:g} "
            f"bpm, got {target}"
        )
    return Phase(name.strip(), d, tg)


def protocol_from_phases(name: str, phases: Sequence[object]) -> Protocol:
    """Build and check a protocol from rows ``{"name", "duration_s", "target_bpm"}``.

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
    out = []
    for i, row in enumerate(phases):
        if isinstance(row, Phase):
            row = {"name": row.name, "duration_s": row.duration_s, "target_bpm": row.target_bpm}
        if not isinstance(row, dict):
            raise ProtocolError(f"phase {i} must be an object with name, duration_s, target_bpm")
        out.append(
            _check_phase(i, row.get("name"), row.get("duration_s"), row.get("target_bpm"), i == 0)
        )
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
}
"""The preset protocols by name."""


def get_protocol(name: str, phases: Sequence[object] | None = None) -> Protocol:
    """The preset ``name``, or ``phases`` checked under that name when given.

    Raises
    ------
    ProtocolError
        For an unknown preset without phases, or a bad table.
    """
    if phases is not None:
        return protocol_from_phases(name, phases)
    try:
        return PRESETS[name]
    except KeyError:
        raise ProtocolError(
            f"protocol must be one of {', '.join(PRESETS)} (or give phases), got {name!r}"
        ) from None
