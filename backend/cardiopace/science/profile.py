"""Target heart-rate profiles: piecewise-constant HR_T over time.

The thesis's real-time protocol (section "Exercising Protocol"): 5 min rest to measure
HR_rest, then warm-up 10 min at HR_T = 100 bpm, exercise 10 min at 115 bpm, cool-down
10 min at 100 bpm. ``docs/thesis.md`` fixes the same profile for the benchmark.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from cardiopace.science.errors import InvalidInputError

__all__ = ["THESIS_PROFILE", "THESIS_REST_S", "HrProfile", "Segment"]

THESIS_REST_S = 300.0
"""Rest phase before the profile, s."""


@dataclass(frozen=True, slots=True)
class Segment:
    """One phase of a profile.

    Attributes
    ----------
    name : str
    duration_s : float, s
    hr_target : float, bpm
    """

    name: str
    duration_s: float
    hr_target: float


@dataclass(frozen=True, slots=True)
class HrProfile:
    """A sequence of constant-target segments, starting at t = 0."""

    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        if not self.segments:
            raise InvalidInputError("a profile needs at least one segment")
        for s in self.segments:
            if not (math.isfinite(s.duration_s) and s.duration_s > 0):
                raise InvalidInputError(f"segment {s.name!r}: duration_s must be > 0")
            if not (30.0 <= s.hr_target <= 230.0):
                raise InvalidInputError(
                    f"segment {s.name!r}: hr_target must satisfy 30 <= hr_target <= 230 bpm, "
                    f"got {s.hr_target}"
                )

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return sum(s.duration_s for s in self.segments)

    def _ends(self) -> list[float]:
        ends, acc = [], 0.0
        for s in self.segments:
            acc += s.duration_s
            ends.append(acc)
        return ends

    def segment_at(self, t: float) -> Segment:
        """The segment in force at ``t`` (s); the last one holds after the end."""
        i = bisect.bisect_right(self._ends(), t)
        return self.segments[min(i, len(self.segments) - 1)]

    def target(self, t: float) -> float:
        """HR_T at ``t`` (s from the profile start), bpm."""
        return self.segment_at(t).hr_target


THESIS_PROFILE = HrProfile(
    (
        Segment("warm-up", 600.0, 100.0),
        Segment("exercise", 600.0, 115.0),
        Segment("cool-down", 600.0, 100.0),
    )
)
"""The thesis's 30-min profile 100 / 115 / 100 bpm."""
