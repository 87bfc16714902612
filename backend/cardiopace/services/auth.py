"""Sign-in, sign-out and the tokens: who a token belongs to, and whether it still counts.

Three kinds of token reach the service (:func:`~cardiopace.api.security.token_kind`): a
clinician's access token (a JWT, signed out for good by :func:`revoke_access_token`), a
session's share token (``cps_...``) and a device's ingest token (``cpd_...``); only their
sha256 is stored.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.api.accounts import MAX_EMAIL_LENGTH, authenticate, normalise_email
from cardiopace.api.ratelimit import LoginRateLimiter
from cardiopace.api.revocation import access_token_topic, announce_revoked
from cardiopace.api.security import (
    DEVICE_TOKEN_PREFIX,
    MAX_TOKEN_LENGTH,
    SHARE_TOKEN_PREFIX,
    TokenError,
    access_token_expiry,
    create_access_token,
    decode_access_token,
    hash_token,
    token_kind,
)
from cardiopace.runtime.bus import Bus
from cardiopace.services.audit import audit
from cardiopace.services.errors import Throttled, Unauthenticated
from cardiopace.settings import Settings
from cardiopace.store.models import Clinician, Device, ExerciseSession, RevokedToken, utcnow

__all__ = [
    "BAD_CREDENTIALS",
    "LoginAttempt",
    "clinician_from_token",
    "device_from_token",
    "log_in",
    "log_out",
    "resolve_clinician",
    "revoke_access_token",
    "session_from_share_token",
    "token_revoked",
]

_log = logging.getLogger(__name__)

BAD_CREDENTIALS = "incorrect email or password"
"""The 401's detail of a failed login, the same whichever of the two was wrong."""


def token_revoked(db: Session, token: str) -> bool:
    """Whether access token ``token`` was signed out (:func:`revoke_access_token`)."""
    return db.get(RevokedToken, hash_token(token)) is not None


def revoke_access_token(db: Session, settings: Settings, clinician: Clinician, token: str) -> str:
    """Sign out the valid access token ``token`` of ``clinician``: it is refused from now
    on, until it would have expired. Rows of tokens expired by now are removed. The
    caller commits. Returns the token's hash (to close the sockets it opened)."""
    token_hash = hash_token(token)
    expires = dt.datetime.fromtimestamp(access_token_expiry(settings, token), dt.UTC)
    now = utcnow()
    db.execute(sa.delete(RevokedToken).where(RevokedToken.expires_at < now))
    if db.get(RevokedToken, token_hash) is None:
        db.add(
            RevokedToken(
                token_hash=token_hash,
                clinician_id=clinician.id,
                expires_at=expires,
                revoked_at=now,
            )
        )
    return token_hash


def resolve_clinician(db: Session, settings: Settings, token: str) -> Clinician:
    """The active clinician of access token ``token``.

    Raises
    ------
    Unauthenticated
        For a share or device token, a bad, expired or signed-out token, or a deleted or
        disabled account; the message says which.
    """
    kind = token_kind(token)
    if kind == "share":
        raise Unauthenticated("a session share token cannot be used on this route")
    if kind == "device":
        raise Unauthenticated("a device token cannot be used on this route")
    try:
        clinician_id = decode_access_token(settings, token)
    except TokenError as exc:
        _log.info("refused access token: %s", exc)
        raise Unauthenticated("invalid or expired token") from exc
    if token_revoked(db, token):
        raise Unauthenticated("this token was signed out: sign in again")
    clinician = db.get(Clinician, clinician_id)
    if clinician is None:
        raise Unauthenticated("invalid or expired token")
    if not clinician.active:
        raise Unauthenticated("this account is disabled")
    return clinician


def clinician_from_token(db: Session, settings: Settings, token: str | None) -> Clinician | None:
    """The active clinician of an access token, or None for any other token or none.

    Parameters
    ----------
    db : sqlalchemy.orm.Session
        Where the clinician is looked up.
    settings : Settings
        Gives the signing key.
    token : str or None
        As sent; share and device tokens give None.
    """
    if not token:
        return None
    try:
        return resolve_clinician(db, settings, token)
    except Unauthenticated:
        return None


def session_from_share_token(db: Session, token: str | None) -> ExerciseSession | None:
    """The session whose share token (``cps_...``) this is, or None."""
    if not token or not token.startswith(SHARE_TOKEN_PREFIX) or len(token) > MAX_TOKEN_LENGTH:
        return None
    return db.scalars(
        sa.select(ExerciseSession).where(ExerciseSession.share_token_hash == hash_token(token))
    ).one_or_none()


def device_from_token(db: Session, token: str | None) -> Device | None:
    """The device whose ingest token (``cpd_...``) this is, or None."""
    if not token or not token.startswith(DEVICE_TOKEN_PREFIX) or len(token) > MAX_TOKEN_LENGTH:
        return None
    return db.scalars(sa.select(Device).where(Device.token_hash == hash_token(token))).one_or_none()


@dataclass(frozen=True)
class LoginAttempt:
    """One login request: the credentials as sent and the client's address."""

    email: str
    password: str
    address: str


def _refuse_if_throttled(db: Session, limiter: LoginRateLimiter, address: str, email: str) -> None:
    """Throttled when the limiter blocks the e-mail or the address (the first refusal of a
    blocked period audited as ``auth.login_throttled``)."""
    refusal = limiter.check(address, email)
    if refusal is None:
        return
    if refusal.first:
        audit(
            db,
            "anonymous",
            "auth.login_throttled",
            "clinician",
            None,
            {"email": email, "limit": refusal.limit, "retry_after_s": refusal.retry_after_s},
        )
        db.commit()
    raise Throttled(
        f"too many failed logins for this {refusal.limit}: try again in {refusal.retry_after_s} s",
        retry_after=refusal.retry_after_s,
    )


def log_in(
    db: Session, settings: Settings, limiter: LoginRateLimiter, attempt: LoginAttempt
) -> str:
    """A new access token for the attempt's clinician; every outcome is audited.

    Raises
    ------
    Throttled
        Over the limiter's limit for the e-mail or the address; the password is not checked.
    Unauthenticated
        :data:`BAD_CREDENTIALS`, for an unknown e-mail, a wrong password or a disabled
        account alike.
    """
    email = normalise_email(attempt.email)[:MAX_EMAIL_LENGTH]
    _refuse_if_throttled(db, limiter, attempt.address, email)
    clinician = authenticate(db, attempt.email, attempt.password)
    if clinician is None:
        limiter.record_failure(attempt.address, email)
        audit(db, "anonymous", "auth.login_failed", "clinician", None, {"email": email})
        db.commit()
        raise Unauthenticated(BAD_CREDENTIALS)
    limiter.record_success(attempt.address, email)
    token = create_access_token(settings, clinician.id)
    audit(db, clinician, "auth.login", "clinician", clinician.id)
    db.commit()
    return token


def log_out(db: Session, settings: Settings, bus: Bus | None, token: str | None) -> None:
    """Sign out ``token`` when it is a valid access token (audited ``auth.logout``) and
    close the sockets it opened; any other token, or none, changes nothing."""
    clinician = clinician_from_token(db, settings, token)
    if clinician is None or token is None:
        return
    token_hash = revoke_access_token(db, settings, clinician, token)
    audit(db, clinician, "auth.logout", "clinician", clinician.id)
    db.commit()
    announce_revoked(bus, access_token_topic(clinician.id), token_hash)
