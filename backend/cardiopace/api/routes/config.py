"""The rules the pages show, from where the service keeps them (``GET /api/config``).

The pages draw a session's band, say when a cue has expired and hint at the HR ceiling.
They read those numbers here, at sign-in, so that they never keep a copy of their own:
the bands come from :mod:`cardiopace.science.presets`, the rate limit, the cue's lifetime
and the ceiling's fractions of HRmax from :mod:`cardiopace.science.safety_types`.
"""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from cardiopace.api.deps import CurrentClinician
from cardiopace.science.presets import Exercise, exercise_spec
from cardiopace.science.safety_types import (
    CEILING_FRACTION,
    CEILING_GUARD_RAILS,
    CUE_TTL_S,
    MAX_STEP_HZ,
)

__all__ = ["ExerciseRules", "ServiceRules", "router", "service_rules"]

router = APIRouter(prefix="/api/config", tags=["config"])


class ExerciseRules(BaseModel):
    """One exercise's band."""

    band_hz: tuple[float, float] = Field(description="ER_T's band (lo, hi), Hz")


class ServiceRules(BaseModel):
    """The numbers the safety rules and the presets hold, as the pages need them."""

    exercises: dict[str, ExerciseRules]
    max_step_hz: float = Field(description="ER_T's largest rise per 10-s tick, Hz")
    cue_ttl_s: float = Field(description="a cue's lifetime, session seconds")
    hr_ceiling_fraction: float = Field(description="the default HR ceiling, a fraction of HRmax")
    hr_ceiling_range: tuple[float, float] = Field(
        description="the fractions of HRmax a clinician's ceiling may lie between"
    )


def service_rules() -> ServiceRules:
    """The rules, read from the science core."""
    return ServiceRules(
        exercises={e.value: ExerciseRules(band_hz=exercise_spec(e).band) for e in Exercise},
        max_step_hz=MAX_STEP_HZ,
        cue_ttl_s=CUE_TTL_S,
        hr_ceiling_fraction=CEILING_FRACTION,
        hr_ceiling_range=CEILING_GUARD_RAILS,
    )


@router.get("")
def get_config(me: CurrentClinician) -> ServiceRules:
    """The bands, the rate limit, the cue's lifetime and the HR ceiling's fractions."""
    return service_rules()
