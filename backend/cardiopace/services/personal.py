"""Personal models: identified from a recorded session, listed by subject."""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.runtime.personal import IdentifyError, identify_session, model_out
from cardiopace.services.access import owned_session, owned_subject
from cardiopace.services.audit import audit
from cardiopace.services.errors import Conflict, Invalid
from cardiopace.store import models as m

__all__ = ["identify", "subject_models"]


def identify(db: Session, me: m.Clinician, session_id: int) -> list[dict[str, Any]]:
    """Fit and store the subject's personal models from this recorded session.

    Raises
    ------
    Conflict
        The session is live (created or running).
    Invalid
        The data do not support a model.
    """
    row = owned_session(db, me, session_id)
    if row.state in ("created", "running"):
        raise Conflict(f"session {session_id} is {row.state}: identify a recorded one")
    try:
        models = identify_session(db, row)
    except IdentifyError as exc:
        db.rollback()
        raise Invalid(str(exc)) from exc
    audit(
        db, me, "subject.model.identify", "session", session_id, {"models": [p.id for p in models]}
    )
    db.commit()
    return [model_out(p) for p in models]


def subject_models(db: Session, me: m.Clinician, subject_id: int) -> list[dict[str, Any]]:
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
