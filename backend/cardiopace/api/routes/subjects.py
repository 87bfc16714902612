"""``/api/subjects``: a clinician's subjects (exercisers) and their sessions.

A clinician sees only their own subjects: another clinician's subject is a 404, the same as
a missing one. Every read and write is written to the audit log as ``clinician:<id>``; the
log records ids and the names of changed fields, not the values.
"""

from __future__ import annotations

import sqlalchemy as sa
from fastapi import APIRouter, HTTPException, Response, status

from cardiopace.api.deps import (
    CurrentClinician,
    DbSession,
    IdPath,
    LimitQuery,
    OffsetQuery,
    audit,
    owned_subject,
)
from cardiopace.api.openapi import conflict
from cardiopace.api.schemas import SessionSummary, SubjectIn, SubjectOut, SubjectPatch
from cardiopace.store.models import ExerciseSession, Subject

__all__ = ["router"]

router = APIRouter(prefix="/api/subjects", tags=["subjects"])


@router.get("")
def list_subjects(
    db: DbSession, me: CurrentClinician, offset: OffsetQuery = 0, limit: LimitQuery = 200
) -> list[SubjectOut]:
    """The clinician's subjects, oldest first."""
    subjects = db.scalars(
        sa.select(Subject)
        .where(Subject.owner_id == me.id)
        .order_by(Subject.id)
        .offset(offset)
        .limit(limit)
    ).all()
    audit(db, me, "subject.list", "subject", None, {"ids": [s.id for s in subjects]})
    db.commit()
    return [SubjectOut.model_validate(s) for s in subjects]


@router.post("", status_code=status.HTTP_201_CREATED)
def create_subject(body: SubjectIn, db: DbSession, me: CurrentClinician) -> SubjectOut:
    """Register a subject."""
    subject = Subject(owner_id=me.id, **body.model_dump())
    db.add(subject)
    db.flush()
    audit(db, me, "subject.create", "subject", subject.id)
    db.commit()
    return SubjectOut.model_validate(subject)


@router.get("/{subject_id}")
def read_subject(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> SubjectOut:
    """One subject."""
    subject = owned_subject(db, me, subject_id)
    audit(db, me, "subject.read", "subject", subject.id)
    db.commit()
    return SubjectOut.model_validate(subject)


@router.patch("/{subject_id}")
def update_subject(
    subject_id: IdPath, body: SubjectPatch, db: DbSession, me: CurrentClinician
) -> SubjectOut:
    """Change the fields given; ``hr_rest`` and ``resp_rest`` may be set to null."""
    subject = owned_subject(db, me, subject_id)
    changes = body.model_dump(exclude_unset=True)
    for field, value in changes.items():
        setattr(subject, field, value)
    audit(db, me, "subject.update", "subject", subject.id, {"fields": sorted(changes)})
    db.commit()
    return SubjectOut.model_validate(subject)


@router.delete(
    "/{subject_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=conflict("The subject has recorded sessions"),
)
def delete_subject(subject_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """Delete a subject without sessions (recorded sessions are never deleted with it)."""
    subject = owned_subject(db, me, subject_id)
    n_sessions = db.scalar(
        sa.select(sa.func.count())
        .select_from(ExerciseSession)
        .where(ExerciseSession.subject_id == subject.id)
    )
    if n_sessions:
        raise HTTPException(
            status_code=status.HTTP_409_CONFLICT,
            detail=f"subject {subject.id} has {n_sessions} recorded session(s) and cannot be "
            "deleted",
        )
    db.delete(subject)
    audit(db, me, "subject.delete", "subject", subject_id)
    db.commit()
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
    subject = owned_subject(db, me, subject_id)
    sessions = db.scalars(
        sa.select(ExerciseSession)
        .where(ExerciseSession.subject_id == subject.id)
        .order_by(ExerciseSession.id.desc())
        .offset(offset)
        .limit(limit)
    ).all()
    audit(
        db,
        me,
        "subject.sessions.list",
        "subject",
        subject.id,
        {"session_ids": [s.id for s in sessions]},
    )
    db.commit()
    return [SessionSummary.model_validate(s) for s in sessions]
