"""The audit log: who did or read what (:class:`~cardiopace.store.models.AuditLogEntry`)."""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy.orm import Session

from cardiopace.store.models import AuditLogEntry, Clinician

__all__ = ["actor_name", "audit"]

_WHO_CLINICIAN = re.compile(r"clinician:([1-9][0-9]{0,17})")


def actor_name(clinician: Clinician) -> str:
    """The audit log's name of a clinician: ``clinician:<id>``."""
    return f"clinician:{clinician.id}"


def audit(
    db: Session,
    who: Clinician | str,
    action: str,
    object_type: str | None,
    object_id: int | str | None,
    detail: dict[str, Any] | None = None,
) -> AuditLogEntry:
    """Add an audit log row to ``db`` (the caller commits it with its own changes).

    Parameters
    ----------
    db : sqlalchemy.orm.Session
        The session of the request.
    who : Clinician or str
        The actor: a clinician, or a name such as ``"clinician:3"``, ``"device:7"``,
        ``"system"``. A clinician (or ``"clinician:<id>"``) also fills ``clinician_id``.
    action : str
        What happened, ``<object>.<verb>``: ``"subject.read"``, ``"session.stop"``, ...
    object_type : str or None
        ``"subject"``, ``"session"``, ``"device"``, ``"clinician"``, ...
    object_id : int, str or None
        The object's id.
    detail : dict, optional
        Small JSON-able facts (the fields changed, a reason); no personal data.

    Raises
    ------
    ValueError
        If ``who`` or ``action`` is empty or longer than its column (320, 64 characters).
    """
    clinician_id: int | None
    if isinstance(who, Clinician):
        name, clinician_id = f"clinician:{who.id}", who.id
    else:
        name = who
        match = _WHO_CLINICIAN.fullmatch(who)
        clinician_id = int(match.group(1)) if match else None
    if not name or len(name) > 320:
        raise ValueError(f"who must have 1-320 characters, got {len(name)}")
    if not action or len(action) > 64:
        raise ValueError(f"action must have 1-64 characters, got {action!r}")
    entry = AuditLogEntry(
        who=name,
        clinician_id=clinician_id,
        action=action,
        object_type=object_type,
        object_id=None if object_id is None else str(object_id),
        detail=detail,
    )
    db.add(entry)
    return entry
