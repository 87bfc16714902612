"""Password hashes, clinician access tokens and the opaque share and device tokens.

Three kinds of credential reach the service, and each is recognisable from its first
characters, so a route can turn away the wrong kind before any database look-up:

- **access tokens** of clinicians: JWTs (HS256, signed with
  :meth:`cardiopace.settings.Settings.get_secret_key`) with the claims ``sub`` (clinician id
  as a string), ``typ`` = ``"access"``, ``iat`` and ``exp``. A JWT always starts ``eyJ``.
- **share tokens** (``cps_...``) of a session's cue screen;
- **device tokens** (``cpd_...``) of a device's ingest.

Share and device tokens are ``secrets.token_urlsafe(32)`` behind their prefix; the database
stores only their sha256 hex (:func:`hash_token`), so a leaked database reveals no usable
token. They are looked up by that hash, which needs no constant-time comparison.

Passwords are hashed with argon2id (argon2-cffi's default parameters, RFC 9106 low-memory
profile); :func:`verify_password` never raises, whatever is stored.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import secrets
from typing import Any, Literal

import jwt
from argon2 import PasswordHasher
from argon2.exceptions import Argon2Error, InvalidHashError
from pydantic import SecretStr

from cardiopace.settings import Settings

__all__ = [
    "ACCESS_TOKEN_TTL",
    "ACCESS_TOKEN_TYPE",
    "DEVICE_TOKEN_PREFIX",
    "JWT_ALGORITHM",
    "MAX_TOKEN_LENGTH",
    "SHARE_TOKEN_PREFIX",
    "TokenError",
    "TokenKind",
    "access_token_expiry",
    "create_access_token",
    "decode_access_token",
    "dummy_password_hash",
    "hash_password",
    "hash_token",
    "needs_rehash",
    "new_device_token",
    "new_share_token",
    "new_token",
    "token_kind",
    "verify_password",
]

ACCESS_TOKEN_TTL = dt.timedelta(hours=12)
"""Default lifetime of a clinician access token (one clinic shift)."""
ACCESS_TOKEN_TYPE = "access"
"""Value of the ``typ`` claim of an access token."""
JWT_ALGORITHM = "HS256"
SHARE_TOKEN_PREFIX = "cps_"
"""Prefix of a session's share token (the subject's cue screen)."""
DEVICE_TOKEN_PREFIX = "cpd_"
"""Prefix of a device's ingest token."""
MAX_TOKEN_LENGTH = 4096
"""Longest token of any kind looked at, in characters; longer ones are refused unparsed."""

TokenKind = Literal["access", "share", "device"]

_TOKEN_BYTES = 32
# One hasher for the process: its parameters are what new hashes get and what
# needs_rehash compares against.
_hasher = PasswordHasher()


class TokenError(ValueError):
    """An access token is malformed, expired, signed with another key or of the wrong kind."""


def hash_password(password: str) -> str:
    """The argon2id hash of ``password``, in the PHC string format (``$argon2id$v=19$...``).

    Raises
    ------
    TypeError
        If ``password`` is not a str.
    """
    if not isinstance(password, str):
        raise TypeError(f"password must be a str, got {type(password).__name__}")
    return _hasher.hash(password)


def verify_password(password: str, password_hash: str) -> bool:
    """Whether ``password`` matches ``password_hash``; False, never an error, on a bad hash.

    Parameters
    ----------
    password : str
        The password as typed.
    password_hash : str
        A hash from :func:`hash_password`. A malformed, truncated or foreign hash gives False.
    """
    if not isinstance(password, str) or not isinstance(password_hash, str):
        return False
    try:
        return _hasher.verify(password_hash, password)
    except (Argon2Error, ValueError, TypeError):
        # InvalidHashError is a ValueError; a hash with a NUL byte or wrong encoding can
        # surface as a plain ValueError or TypeError from the bindings.
        return False


def needs_rehash(password_hash: str) -> bool:
    """Whether ``password_hash`` was made with other parameters than today's (or is malformed).

    Call it after a successful :func:`verify_password`, and store a fresh hash if True.
    """
    try:
        return _hasher.check_needs_rehash(password_hash)
    except (InvalidHashError, ValueError, TypeError):
        return True


@functools.cache
def dummy_password_hash() -> str:
    """A hash of a random password, verified against when an account does not exist.

    Verifying against it costs as much as a real check, so that the time a login takes does
    not tell whether the email is known.
    """
    return _hasher.hash(secrets.token_urlsafe(16))


def _key(settings: Settings) -> str:
    key: SecretStr = settings.get_secret_key()
    return key.get_secret_value()


def create_access_token(
    settings: Settings,
    clinician_id: int,
    *,
    ttl: dt.timedelta = ACCESS_TOKEN_TTL,
    now: dt.datetime | None = None,
) -> str:
    """A signed access token for clinician ``clinician_id``.

    Parameters
    ----------
    settings : Settings
        Gives the signing key (:meth:`~cardiopace.settings.Settings.get_secret_key`).
    clinician_id : int
        The clinician's id, at least 1; stored as the string claim ``sub``.
    ttl : datetime.timedelta
        Lifetime, positive; default 12 h (:data:`ACCESS_TOKEN_TTL`).
    now : datetime.datetime, optional
        Timezone-aware issue time (default: now); tests pass a past one for an expired token.

    Raises
    ------
    ValueError
        If ``clinician_id`` < 1, ``ttl`` is not positive or ``now`` is naive.
    """
    if isinstance(clinician_id, bool) or not isinstance(clinician_id, int) or clinician_id < 1:
        raise ValueError(f"clinician_id must be an int >= 1, got {clinician_id!r}")
    if ttl <= dt.timedelta(0):
        raise ValueError(f"ttl must be positive, got {ttl}")
    if now is None:
        now = dt.datetime.now(dt.UTC)
    elif now.tzinfo is None or now.utcoffset() is None:
        raise ValueError(f"now must be timezone-aware, got naive {now.isoformat()}")
    claims: dict[str, Any] = {
        "sub": str(clinician_id),
        "typ": ACCESS_TOKEN_TYPE,
        "iat": int(now.timestamp()),
        "exp": int((now + ttl).timestamp()),
        # unique per sign-in: two in the same second must not be one token (signing one
        # out would sign out the other)
        "jti": secrets.token_urlsafe(12),
    }
    return jwt.encode(claims, _key(settings), algorithm=JWT_ALGORITHM)


def _claims(settings: Settings, token: str) -> dict[str, Any]:
    """The verified claims of an access token (see :func:`decode_access_token`)."""
    if not isinstance(token, str) or not token:
        raise TokenError("token must be a non-empty string")
    if len(token) > MAX_TOKEN_LENGTH:
        raise TokenError(f"token is longer than {MAX_TOKEN_LENGTH} characters")
    kind = token_kind(token)
    if kind != "access":
        raise TokenError(f"a {kind} token is not an access token")
    try:
        claims = jwt.decode(
            token,
            _key(settings),
            algorithms=[JWT_ALGORITHM],
            options={"require": ["sub", "typ", "iat", "exp"]},
        )
    except jwt.ExpiredSignatureError as exc:
        raise TokenError("access token has expired") from exc
    except jwt.InvalidTokenError as exc:
        raise TokenError(f"access token is invalid: {exc}") from exc
    if claims.get("typ") != ACCESS_TOKEN_TYPE:
        raise TokenError(f"token typ must be {ACCESS_TOKEN_TYPE!r}, got {claims.get('typ')!r}")
    return dict(claims)


def access_token_expiry(settings: Settings, token: str) -> float:
    """When a valid access token expires (its ``exp`` claim, Unix seconds).

    A WebSocket that an access token opened is closed at that moment: the token's lifetime
    bounds the stream as it bounds each request.

    Raises
    ------
    TokenError
        As :func:`decode_access_token`.
    """
    return float(_claims(settings, token)["exp"])


def decode_access_token(settings: Settings, token: str) -> int:
    """The clinician id carried by a valid access token.

    Parameters
    ----------
    settings : Settings
        Gives the key the token must be signed with.
    token : str
        The token as sent (``Authorization: Bearer <token>``, the cookie or ``?token=``).

    Returns
    -------
    int
        The ``sub`` claim as an int.

    Raises
    ------
    TokenError
        If the token is a share or device token, too long, malformed, signed with another key
        or algorithm, expired, lacks a claim, or has ``typ`` other than ``"access"``. The
        message says which, for the log; the HTTP layer answers with one generic 401.
    """
    claims = _claims(settings, token)
    sub = claims.get("sub")
    if not isinstance(sub, str) or not sub.isascii() or not sub.isdigit() or len(sub) > 18:
        raise TokenError(f"token sub must be a clinician id, got {sub!r}")
    clinician_id = int(sub)
    if clinician_id < 1:
        raise TokenError(f"token sub must be a clinician id >= 1, got {sub!r}")
    return clinician_id


def hash_token(token: str) -> str:
    """The sha256 hex digest of ``token`` (prefix included): what the database stores."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token(prefix: str = "") -> tuple[str, str]:
    """A fresh opaque token and its :func:`hash_token`.

    Parameters
    ----------
    prefix : str
        Put in front of ``secrets.token_urlsafe(32)``: :data:`SHARE_TOKEN_PREFIX` or
        :data:`DEVICE_TOKEN_PREFIX` (see :func:`new_share_token`, :func:`new_device_token`).

    Returns
    -------
    token : str
        Shown once to whoever needs it; never stored.
    token_hash : str
        sha256 hex, 64 characters; stored.
    """
    token = prefix + secrets.token_urlsafe(_TOKEN_BYTES)
    return token, hash_token(token)


def new_share_token() -> tuple[str, str]:
    """A session share token ``cps_...`` and its hash."""
    return new_token(SHARE_TOKEN_PREFIX)


def new_device_token() -> tuple[str, str]:
    """A device ingest token ``cpd_...`` and its hash."""
    return new_token(DEVICE_TOKEN_PREFIX)


def token_kind(token: str) -> TokenKind:
    """Which kind a token claims to be, from its prefix alone (nothing is verified).

    Anything without a share or device prefix counts as ``"access"`` and is left to
    :func:`decode_access_token` to accept or refuse.
    """
    if token.startswith(SHARE_TOKEN_PREFIX):
        return "share"
    if token.startswith(DEVICE_TOKEN_PREFIX):
        return "device"
    return "access"
