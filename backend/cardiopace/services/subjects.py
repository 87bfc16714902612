"""A clinician's subjects (exercisers): list, create, read, change, delete.

Every read and write is audited as ``clinician:<id>``; the log records ids and the names of
changed fields, not the values.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.services.access import owned_subject
from cardiopace.services.audit import audit
from cardiopace.services.errors import Conflict
from cardiopace.store.models import Clinician, ExerciseSession, Subject

__all__ = [
    "create_subject",
    "delete_subject",
    "list_subject_sessions",
    "list_subjects",
    "read_subject",
    "update_subject",
]


def list_subjects(db: Session, me: Clinician, offset: int, limit: int) -> Sequence[Subject]:
    """The clinician's subjects, oldest first, one page."""
    subjects = db.scalars(
        sa.select(Subject)
        .where(Subject.owner_id == me.id)
        .order_by(Subject.id)
        .offset(offset)
        .limit(limit)
    ).all()
    audit(db, me, "subject.list", "subject", None, {"ids": [s.id for s in subjects]})
    db.commit()
    return subjects


def create_subject(db: Session, me: Clinician, fields: dict[str, Any]) -> Subject:
    """Register a subject with ``fields`` (the columns of :class:`Subject`)."""
    subject = Subject(owner_id=me.id, **fields)
    db.add(subject)
    db.flush()
    audit(db, me, "subject.create", "subject", subject.id)
    db.commit()
    return subject


def read_subject(db: Session, me: Clinician, subject_id: int) -> Subject:
    """One of the clinician's subjects."""
    subject = owned_subject(db, me, subject_id)
    audit(db, me, "subject.read", "subject", subject.id)
    db.commit()
    return subject


def update_subject(db: Session, me: Clinician, subject_id: int, changes: dict[str, Any]) -> Subject:
    """Set the fields in ``changes`` (a None clears a nullable one)."""
    subject = owned_subject(db, me, subject_id)
    for field, value in changes.items():
        setattr(subject, field, value)
    audit(db, me, "subject.update", "subject", subject.id, {"fields": sorted(changes)})
    db.commit()
    return subject


def delete_subject(db: Session, me: Clinician, subject_id: int) -> None:
    """Delete a subject without sessions; Conflict if it has recorded sessions."""
    subject = owned_subject(db, me, subject_id)
    n_sessions = db.scalar(
        sa.select(sa.func.count())
        .select_from(ExerciseSession)
        .where(ExerciseSession.subject_id == subject.id)
    )
    if n_sessions:
        raise Conflict(
            f"subject {subject.id} has {n_sessions} recorded session(s) and cannot be deleted"
        )
    db.delete(subject)
    audit(db, me, "subject.delete", "subject", subject_id)
    db.commit()


def list_subject_sessions(
    db: Session, me: Clinician, subject_id: int, offset: int, limit: int
) -> Sequence[ExerciseSession]:
    """The subject's sessions, newest first, one page."""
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
    return sessions
