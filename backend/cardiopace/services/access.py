"""A clinician's own objects: fetched by id, or :class:`~cardiopace.services.errors.NotFound`.

Another clinician's object is refused exactly as a missing one, so that ids reveal nothing.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from cardiopace.services.errors import NotFound
from cardiopace.store.models import Clinician, Device, ExerciseSession, Subject

__all__ = ["owned_device", "owned_session", "owned_subject"]


def owned_subject(db: Session, clinician: Clinician, subject_id: int) -> Subject:
    """The clinician's subject ``subject_id``; NotFound if missing or another clinician's."""
    subject = db.get(Subject, subject_id)
    if subject is None or subject.owner_id != clinician.id:
        raise NotFound.of("subject")
    return subject


def owned_session(db: Session, clinician: Clinician, session_id: int) -> ExerciseSession:
    """The clinician's session ``session_id``; NotFound if missing or another clinician's."""
    es = db.get(ExerciseSession, session_id)
    if es is None or es.owner_id != clinician.id:
        raise NotFound.of("session")
    return es


def owned_device(db: Session, clinician: Clinician, device_id: int) -> Device:
    """The clinician's device ``device_id``; NotFound if missing or another clinician's."""
    device = db.get(Device, device_id)
    if device is None or device.owner_id != clinician.id:
        raise NotFound.of("device")
    return device
