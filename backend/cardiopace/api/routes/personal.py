"""Personal models: identify them from a recorded session, list a subject's."""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, status

from cardiopace.api.deps import (
    CurrentClinician,
    DbSession,
    IdPath,
    audit,
    owned_session,
    owned_subject,
)
from cardiopace.api.openapi import conflict
from cardiopace.runtime.personal import IdentifyError, identify_session, model_out
from cardiopace.store import models as m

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
    row = owned_session(db, me, session_id)
    if row.state in ("created", "running"):
        raise HTTPException(409, f"session {session_id} is {row.state}: identify a recorded one")
    try:
        models = identify_session(db, row)
    except IdentifyError as exc:
        db.rollback()
        raise HTTPException(422, str(exc)) from exc
    audit(
        db, me, "subject.model.identify", "session", session_id, {"models": [p.id for p in models]}
    )
    db.commit()
    return [model_out(p) for p in models]


@router.get("/subjects/{subject_id}/models")
def subject_models(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> list[dict[str, Any]]:
    """The subject's personal models, newest first."""
    owned_subject(db, me, subject_id)
    rows = db.scalars(
        sa.select(m.PersonalModel)
        .where(m.PersonalModel.subject_id == subject_id)
        .order_by(m.PersonalModel.id.desc())
    )
    out = [model_out(p) for p in rows]
    audit(db, me, "subject.models.read", "subject", subject_id)
    db.commit()
    return out
