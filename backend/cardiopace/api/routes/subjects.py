"""``/api/subjects``: a clinician's subjects (exercisers) and their sessions.

A clinician sees only their own subjects: another clinician's subject is a 404, the same as
a missing one. Every read and write is audited (:mod:`cardiopace.services.subjects`).
"""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath, LimitQuery, OffsetQuery
from cardiopace.api.openapi import conflict
from cardiopace.api.schemas import SessionSummary, SubjectIn, SubjectOut, SubjectPatch
from cardiopace.services import subjects as service

__all__ = ["router"]

router = APIRouter(prefix="/api/subjects", tags=["subjects"])


@router.get("")
def list_subjects(
    db: DbSession, me: CurrentClinician, offset: OffsetQuery = 0, limit: LimitQuery = 200
) -> list[SubjectOut]:
    """The clinician's subjects, oldest first."""
    return [SubjectOut.model_validate(s) for s in service.list_subjects(db, me, offset, limit)]


@router.post("", status_code=status.HTTP_201_CREATED)
def create_subject(body: SubjectIn, db: DbSession, me: CurrentClinician) -> SubjectOut:
    """Register a subject."""
    return SubjectOut.model_validate(service.create_subject(db, me, body.model_dump()))


@router.get("/{subject_id}")
def read_subject(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> SubjectOut:
    """One subject."""
    return SubjectOut.model_validate(service.read_subject(db, me, subject_id))


@router.patch("/{subject_id}")
def update_subject(
    subject_id: IdPath, body: SubjectPatch, db: DbSession, me: CurrentClinician
) -> SubjectOut:
    """Change the fields given; ``hr_rest`` and ``resp_rest`` may be set to null."""
    changes = body.model_dump(exclude_unset=True)
    return SubjectOut.model_validate(service.update_subject(db, me, subject_id, changes))


@router.delete(
    "/{subject_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=conflict("The subject has recorded sessions"),
)
def delete_subject(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """Delete a subject without sessions (recorded sessions are never deleted with it)."""
    service.delete_subject(db, me, subject_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{subject_id}/sessions")
def list_subject_sessions(
    subject_id: IdPath,
    db: DbSession,
    me: CurrentClinician,
    offset: OffsetQuery = 0,
    limit: LimitQuery = 200,
) -> list[SessionSummary]:
    """The subject's sessions, newest first."""
    rows = service.list_subject_sessions(db, me, subject_id, offset, limit)
    return [SessionSummary.model_validate(s) for s in rows]
