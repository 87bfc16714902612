"""FastAPI dependencies and the helpers every route and WebSocket endpoint shares.

HTTP routes declare what they need through the aliases here::

    @router.get("/things/{thing_id}")
    def read_thing(thing_id: IdPath, db: DbSession, me: CurrentClinician) -> ThingOut: ...

- :data:`SettingsDep`: the app's :class:`~cardiopace.settings.Settings`;
- :data:`DbSession`: a SQLAlchemy session from ``app.state.sessionmaker``, closed after the
  request (not committed: a route commits what it wrote);
- :data:`CurrentClinician`: the clinician of the request's access token, taken from
  ``Authorization: Bearer <jwt>`` or else the HttpOnly cookie :data:`COOKIE_NAME`; anything
  else (no token, a bad, expired or foreign-key token, a share or device token, a disabled
  or deleted account) is a 401 with ``WWW-Authenticate: Bearer``. A request authenticated
  by the cookie that may change something (any method but GET, HEAD, OPTIONS) must also
  come from this service's own pages or an allowed origin (:func:`check_request_origin`),
  else it is a 403: the cookie's SameSite=Strict is then not the only guard against
  cross-site request forgery;
- :data:`IdPath`: a path id bounded to SQLite's integer range, so a huge id is a 422;
  :data:`OffsetQuery` and :data:`LimitQuery`: bounded paging parameters.

WebSocket endpoints cannot use the HTTP errors; they call :func:`check_ws_origin`,
:func:`ws_token` and one of :func:`clinician_from_token`, :func:`session_from_share_token`,
:func:`device_from_token`, which return None instead of raising, and close the socket
themselves.

:func:`audit` records who did or read what; :func:`owned_subject`, :func:`owned_session` and
:func:`owned_device` fetch a clinician's own object or raise a 404 that looks the same for
another clinician's object as for a missing one.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
from collections.abc import Iterator
from typing import Annotated, Any
from urllib.parse import urlsplit

import sqlalchemy as sa
from fastapi import Depends, HTTPException, Path, Query, Request, WebSocket, status
from fastapi.security import APIKeyCookie, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from cardiopace.api.security import (
    DEVICE_TOKEN_PREFIX,
    MAX_TOKEN_LENGTH,
    SHARE_TOKEN_PREFIX,
    TokenError,
    access_token_expiry,
    decode_access_token,
    hash_token,
    token_kind,
)
from cardiopace.settings import Settings
from cardiopace.store.models import (
    AuditLogEntry,
    Clinician,
    Device,
    ExerciseSession,
    RevokedToken,
    Subject,
    utcnow,
)

__all__ = [
    "COOKIE_NAME",
    "MAX_ID",
    "MAX_LIMIT",
    "MAX_OFFSET",
    "CurrentClinician",
    "DbSession",
    "IdPath",
    "LimitQuery",
    "OffsetQuery",
    "SettingsDep",
    "actor_name",
    "audit",
    "check_request_origin",
    "check_ws_origin",
    "clinician_from_token",
    "device_from_token",
    "get_current_clinician",
    "get_db",
    "get_settings_dep",
    "not_found",
    "owned_device",
    "owned_session",
    "owned_subject",
    "request_token",
    "revoke_access_token",
    "session_from_share_token",
    "token_revoked",
    "unauthorized",
    "ws_token",
]

_log = logging.getLogger(__name__)

COOKIE_NAME = "cardiopace_token"
"""The HttpOnly cookie carrying a clinician's access token."""
MAX_ID = 2**63 - 1
"""Largest id a path accepts (SQLite's and PostgreSQL's BIGINT maximum)."""

MAX_OFFSET = 1_000_000_000
"""Largest ``offset`` of a paged list."""
MAX_LIMIT = 1000
"""Largest ``limit`` of a paged list."""

_WHO_CLINICIAN = re.compile(r"clinician:([1-9][0-9]{0,17})")
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

# Declared only so that the OpenAPI document shows both ways of authenticating; the header
# and the cookie are read by get_current_clinician itself, which needs to tell "absent" from
# "malformed".
_bearer_scheme = HTTPBearer(auto_error=False, description="Access token from /api/auth/login")
_cookie_scheme = APIKeyCookie(name=COOKIE_NAME, auto_error=False)


def get_settings_dep(request: Request) -> Settings:
    """The settings the app was created with (``app.state.settings``)."""
    settings: Settings = request.app.state.settings
    return settings


def get_db(request: Request) -> Iterator[Session]:
    """A database session for one request, closed (and rolled back if uncommitted) after it."""
    factory: sessionmaker[Session] = request.app.state.sessionmaker
    with factory() as db:
        yield db


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
DbSession = Annotated[Session, Depends(get_db)]
IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description="object id")]
OffsetQuery = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="rows to skip")]
LimitQuery = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="rows to return at most")]


def unauthorized(detail: str = "not authenticated") -> HTTPException:
    """A 401 with ``WWW-Authenticate: Bearer``."""
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail=detail,
        headers={"WWW-Authenticate": "Bearer"},
    )


def not_found(what: str) -> HTTPException:
    """A 404 ``"<what> not found"``, the same for another clinician's object and a missing one."""
    return HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail=f"{what} not found")


class _AuthFailure(Exception):
    """Why a token does not authenticate a clinician (the message is the 401's detail)."""


def _resolve_clinician(db: Session, settings: Settings, token: str) -> Clinician:
    kind = token_kind(token)
    if kind == "share":
        raise _AuthFailure("a session share token cannot be used on this route")
    if kind == "device":
        raise _AuthFailure("a device token cannot be used on this route")
    try:
        clinician_id = decode_access_token(settings, token)
    except TokenError as exc:
        _log.info("refused access token: %s", exc)
        raise _AuthFailure("invalid or expired token") from exc
    if token_revoked(db, token):
        raise _AuthFailure("this token was signed out: sign in again")
    clinician = db.get(Clinician, clinician_id)
    if clinician is None:
        raise _AuthFailure("invalid or expired token")
    if not clinician.active:
        raise _AuthFailure("this account is disabled")
    return clinician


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


def request_token(request: Request) -> str | None:
    """The access token a request carries: ``Authorization: Bearer``, else the cookie."""
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.strip().partition(" ")
        return token.strip() if scheme.lower() == "bearer" and token.strip() else None
    return request.cookies.get(COOKIE_NAME) or None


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
        return _resolve_clinician(db, settings, token)
    except _AuthFailure:
        return None


def get_current_clinician(
    request: Request,
    db: DbSession,
    settings: SettingsDep,
    _bearer: Annotated[object, Depends(_bearer_scheme)],
    _cookie: Annotated[object, Depends(_cookie_scheme)],
) -> Clinician:
    """The clinician making the request; a 401 with ``WWW-Authenticate: Bearer`` otherwise.

    An ``Authorization`` header, when present, must be ``Bearer <token>`` and is used even if
    a cookie is sent too; without one, the :data:`COOKIE_NAME` cookie is used.
    """
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise unauthorized("the Authorization header must be 'Bearer <token>'")
    else:
        token = request.cookies.get(COOKIE_NAME, "")
        if not token:
            raise unauthorized("not authenticated")
        # a browser sends the cookie by itself, so a state change by cookie must come from
        # a page of ours; a bearer header is set by a script that holds the token, not CSRF
        if request.method.upper() not in _SAFE_METHODS:
            refusal = check_request_origin(request, settings)
            if refusal is not None:
                raise HTTPException(status_code=status.HTTP_403_FORBIDDEN, detail=refusal)
    try:
        return _resolve_clinician(db, settings, token)
    except _AuthFailure as exc:
        raise unauthorized(str(exc)) from exc


def _own_origin(request: Request) -> str:
    # as the browser addressed us (the Host header), which the allowed origins may not
    # list when the server listens on 0.0.0.0 or behind a proxy
    return f"{request.url.scheme}://{request.url.netloc}".lower()


def _origin_of(url: str) -> str | None:
    try:
        parts = urlsplit(url.strip())
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return None
    return f"{parts.scheme}://{parts.netloc}".lower()


def check_request_origin(request: Request, settings: Settings) -> str | None:
    """Why a cookie-authenticated, state-changing request is refused, or None if it is not.

    The request must name where it comes from, and that must be this service's own origin
    (scheme and ``Host`` of the request) or one of ``settings.allowed_origins``:

    - ``Origin``, which browsers send on every POST, PATCH and DELETE (``fetch`` sends the
      page's origin; chromium checked);
    - ``Origin: null``, which a browser sends for a form posted from a page whose referrer
      policy is ``no-referrer`` (ours are) even to its own origin, and for a sandboxed
      frame: accepted only if the browser's ``Sec-Fetch-Site`` says ``same-origin`` (a
      header no page can set);
    - without ``Origin``: ``Sec-Fetch-Site: same-origin``, else the ``Referer``'s origin.

    A request with none of these (a script's, not a browser's) must use the
    ``Authorization`` header instead.

    Parameters
    ----------
    request : Request
    settings : Settings
        Gives ``allowed_origins``.

    Returns
    -------
    str or None
        The 403's detail, naming the origin found and what is allowed.
    """
    allowed = {_own_origin(request), *(o.lower().rstrip("/") for o in settings.allowed_origins)}
    origin = request.headers.get("origin")
    fetch_site = request.headers.get("sec-fetch-site", "").strip().lower()
    if origin is not None and origin.strip().lower() != "null":
        found = origin.strip().rstrip("/").lower()
        if found in allowed:
            return None
        return (
            f"cross-origin request refused: Origin {origin.strip()[:100]!r} is not this "
            "service's origin nor an allowed origin; a script must send "
            "'Authorization: Bearer <token>' instead of the cookie"
        )
    if fetch_site == "same-origin":
        return None
    referer = request.headers.get("referer")
    if origin is None and referer is not None:
        if _origin_of(referer) in allowed:
            return None
        return (
            "cross-origin request refused: the Referer is not this service's origin nor "
            "an allowed origin"
        )
    return (
        "cross-origin request refused: a request authenticated by the cookie that changes "
        "something must carry an Origin (or Referer) header of this service's origin; a "
        "script must send 'Authorization: Bearer <token>' instead of the cookie"
    )


CurrentClinician = Annotated[Clinician, Depends(get_current_clinician)]


def check_ws_origin(websocket: WebSocket, settings: Settings) -> bool:
    """Whether a WebSocket handshake's ``Origin`` is allowed.

    A browser always sends ``Origin``; it must be one of ``settings.allowed_origins``
    (compared without case and trailing slash). A handshake without ``Origin`` comes from a
    non-browser client (a gateway, a script) and is allowed: it still has to present a token.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    wanted = origin.strip().rstrip("/").lower()
    return any(wanted == allowed.lower() for allowed in settings.allowed_origins)


def ws_token(websocket: WebSocket) -> str | None:
    """The token of a WebSocket handshake: ``?token=...``, else the :data:`COOKIE_NAME` cookie.

    Returns None when neither is given, or when the token is empty or longer than
    :data:`~cardiopace.api.security.MAX_TOKEN_LENGTH`.
    """
    token = websocket.query_params.get("token") or websocket.cookies.get(COOKIE_NAME)
    if not token or len(token) > MAX_TOKEN_LENGTH:
        return None
    return token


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


def owned_subject(db: Session, clinician: Clinician, subject_id: int) -> Subject:
    """The clinician's subject ``subject_id``; a 404 if missing or another clinician's."""
    subject = db.get(Subject, subject_id)
    if subject is None or subject.owner_id != clinician.id:
        raise not_found("subject")
    return subject


def owned_session(db: Session, clinician: Clinician, session_id: int) -> ExerciseSession:
    """The clinician's session ``session_id``; a 404 if missing or another clinician's."""
    es = db.get(ExerciseSession, session_id)
    if es is None or es.owner_id != clinician.id:
        raise not_found("session")
    return es


def owned_device(db: Session, clinician: Clinician, device_id: int) -> Device:
    """The clinician's device ``device_id``; a 404 if missing or another clinician's."""
    device = db.get(Device, device_id)
    if device is None or device.owner_id != clinician.id:
        raise not_found("device")
    return device
