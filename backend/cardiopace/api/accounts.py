"""Clinician accounts: creation (``cardiopace create-clinician``, the demo) and login checks.

No HTTP here: the CLI calls :func:`create_clinician` as well as the API, and errors are
:class:`AccountError` (a :class:`ValueError`) with a message fit for the user.
"""

from __future__ import annotations

import re

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from cardiopace.api.security import (
    dummy_password_hash,
    hash_password,
    needs_rehash,
    verify_password,
)
from cardiopace.services.audit import audit
from cardiopace.store.models import Clinician

__all__ = [
    "MAX_EMAIL_LENGTH",
    "MAX_PASSWORD_LENGTH",
    "MIN_PASSWORD_LENGTH",
    "AccountError",
    "authenticate",
    "create_clinician",
    "normalise_email",
]

MIN_PASSWORD_LENGTH = 10
"""Shortest password accepted, in characters."""
MAX_PASSWORD_LENGTH = 1024
"""Longest password accepted, in characters (hashing cost stays bounded)."""
MAX_EMAIL_LENGTH = 320

# Plausible, not RFC 5322: one @, no white space, a dot in the domain, no empty parts.
_EMAIL = re.compile(r"[^@\s]+@[^@\s.]+(\.[^@\s.]+)+")


class AccountError(ValueError):
    """An account cannot be created: a bad email or password, or the email is taken."""


def normalise_email(email: str) -> str:
    """``email`` stripped and in lower case, the form stored and looked up."""
    return email.strip().lower()


def create_clinician(db: Session, email: str, password: str, *, actor: str = "system") -> Clinician:
    """Create and commit an active clinician account.

    Parameters
    ----------
    db : sqlalchemy.orm.Session
        Committed by this function (with an audit row ``clinician.create``).
    email : str
        Stored in lower case; must look like ``name@domain.tld``, at most 320 characters.
    password : str
        10-1024 characters; stored as an argon2id hash.
    actor : str
        Who creates the account, for the audit log (``"system"``, ``"cli"``, ``"demo"``).

    Raises
    ------
    AccountError
        If the email is implausible or already used, or the password too short or too long.
    """
    if not isinstance(email, str) or not isinstance(password, str):
        raise AccountError("email and password must be strings")
    address = normalise_email(email)
    if len(address) > MAX_EMAIL_LENGTH or not _EMAIL.fullmatch(address):
        raise AccountError(
            f"email must look like name@example.org (at most {MAX_EMAIL_LENGTH} characters), "
            f"got {email!r}"
        )
    if not MIN_PASSWORD_LENGTH <= len(password) <= MAX_PASSWORD_LENGTH:
        raise AccountError(
            f"password must have {MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters, "
            f"got {len(password)}"
        )
    taken = db.scalar(sa.select(Clinician.id).where(Clinician.email == address))
    if taken is not None:
        raise AccountError(f"a clinician with email {address!r} already exists")
    clinician = Clinician(email=address, password_hash=hash_password(password))
    db.add(clinician)
    try:
        db.flush()
    except IntegrityError as exc:
        # Another process created the same email between the check and the insert.
        db.rollback()
        raise AccountError(f"a clinician with email {address!r} already exists") from exc
    audit(db, actor, "clinician.create", "clinician", clinician.id)
    db.commit()
    return clinician


def authenticate(db: Session, email: str, password: str) -> Clinician | None:
    """The active clinician with this email and password, or None.

    A password hash is verified whether or not the email exists (against a dummy hash when it
    does not), so the time taken does not reveal which emails have accounts. On success, a
    hash made with outdated parameters is replaced in ``db`` (not committed: the caller
    commits).
    """
    if not isinstance(email, str) or not isinstance(password, str):
        return None
    clinician = None
    if len(email) <= MAX_EMAIL_LENGTH and len(password) <= MAX_PASSWORD_LENGTH:
        clinician = db.scalar(sa.select(Clinician).where(Clinician.email == normalise_email(email)))
    if clinician is None:
        verify_password(password[:MAX_PASSWORD_LENGTH], dummy_password_hash())
        return None
    if not verify_password(password, clinician.password_hash) or not clinician.active:
        return None
    if needs_rehash(clinician.password_hash):
        clinician.password_hash = hash_password(password)
    return clinician
