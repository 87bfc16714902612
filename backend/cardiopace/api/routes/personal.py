"""Personal models: identify them from a recorded session, list a subject's
(:mod:`cardiopace.services.personal`)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, status

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath
from cardiopace.api.openapi import conflict
from cardiopace.services import personal as service

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["personal models"])


@router.post(
    "/sessions/{session_id}/identify",
    status_code=status.HTTP_201_CREATED,
    responses=conflict("The session is live: a model is identified from a recorded one"),
)
def identify(session_id: IdPath, db: DbSession, me: CurrentClinician) -> list[dict[str, Any]]:
    """Fit the subject's personal models from this recorded session: the ARX HR model
    (orders by AIC) and, with measured VO2 attached, a Hammerstein VO2 model; stored with
    the subject. 409 for a live session, 422 when the data do not support a model."""
    return service.identify(db, me, session_id)


@router.get("/subjects/{subject_id}/models")
def subject_models(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> list[dict[str, Any]]:
    """The subject's personal models, newest first."""
    return service.subject_models(db, me, subject_id)
