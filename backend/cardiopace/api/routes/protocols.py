"""The protocol presets, as the new-session page shows them (``GET /api/protocols``)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException

from cardiopace.api.deps import CurrentClinician
from cardiopace.runtime.protocols import PRESET_NAMES, ProtocolError, get_protocol
from cardiopace.science.presets import exercise_spec

__all__ = ["router"]

router = APIRouter(prefix="/api/protocols", tags=["protocols"])

_DESCRIPTIONS = {
    "hr-thesis": "HR regulation (thesis): rest, warm-up 100 bpm, exercise 115 bpm, cool-down",
    "constant": "Constant intensity: rest, then one HR target",
    "prbs": "PRBS identification (thesis): 20 bits between two cadences, open loop",
    "vo2-sbf": "VO2 self-biofeedback (thesis): speed up / maintain / slow down at ±5 %",
    "vo2-control": "Model-based VO2 control: ER_T from the Hammerstein VO2 model",
}


@router.get("")
def list_protocols(
    me: CurrentClinician, exercise: Literal["walking", "cycling", "rowing"] = "cycling"
) -> list[dict[str, Any]]:
    """Every preset for ``exercise``: name, mode, description, the exercise's band and
    the phase table (the PRBS levels depend on the exercise)."""
    out = []
    for name in PRESET_NAMES:
        try:
            proto = get_protocol(name, exercise=exercise)
        except ProtocolError as exc:  # pragma: no cover - presets are checked data
            raise HTTPException(500, str(exc)) from exc
        out.append(
            {
                "name": name,
                "mode": proto.mode,
                "description": _DESCRIPTIONS.get(name, name),
                "band": list(exercise_spec(exercise).band),
                "phases": proto.as_table(),
            }
        )
    return out
