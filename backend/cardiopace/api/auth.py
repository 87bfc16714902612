"""Authentication of HTTP requests and WebSocket handshakes: which token they carry, and
whose it is.

An HTTP request carries its access token as ``Authorization: Bearer <jwt>`` or else in the
HttpOnly cookie :data:`COOKIE_NAME`; :func:`request_clinician` resolves it (through
:func:`cardiopace.services.auth.resolve_clinician`) or refuses the request: anything else
(no token, a bad, expired or foreign-key token, a share or device token, a disabled or
deleted account) is a 401 with ``WWW-Authenticate: Bearer``, and a state change by cookie
from a page of another origin a 403 (:mod:`cardiopace.api.csrf`). A WebSocket handshake
carries its token as ``?token=`` or the cookie (:func:`ws_token`).
"""

from __future__ import annotations

from fastapi import Request, WebSocket
from sqlalchemy.orm import Session

from cardiopace.api.csrf import SAFE_METHODS, check_request_origin
from cardiopace.api.security import MAX_TOKEN_LENGTH
from cardiopace.services.auth import resolve_clinician
from cardiopace.services.errors import Forbidden, Unauthenticated
from cardiopace.settings import Settings
from cardiopace.store.models import Clinician

__all__ = ["COOKIE_NAME", "refuse_cross_origin", "request_clinician", "request_token", "ws_token"]

COOKIE_NAME = "cardiopace_token"
"""The HttpOnly cookie carrying a clinician's access token."""


def request_token(request: Request) -> str | None:
    """The access token a request carries: ``Authorization: Bearer``, else the cookie."""
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.strip().partition(" ")
        return token.strip() if scheme.lower() == "bearer" and token.strip() else None
    return request.cookies.get(COOKIE_NAME) or None


def refuse_cross_origin(request: Request, settings: Settings) -> None:
    """Forbidden (403) when a request without a bearer header comes from a page of another
    origin (:func:`~cardiopace.api.csrf.check_request_origin`)."""
    if request.headers.get("authorization") is None:
        refusal = check_request_origin(request, settings)
        if refusal is not None:
            raise Forbidden(refusal)


def request_clinician(request: Request, db: Session, settings: Settings) -> Clinician:
    """The clinician making the request.

    An ``Authorization`` header, when present, must be ``Bearer <token>`` and is used even if
    a cookie is sent too; without one, the :data:`COOKIE_NAME` cookie is used, and a request
    by cookie that may change something (any method but GET, HEAD, OPTIONS) must come from
    this service's own pages or an allowed origin.

    Raises
    ------
    Unauthenticated
        No usable token (a 401 with ``WWW-Authenticate: Bearer``).
    Forbidden
        A state change by cookie from another origin (a 403).
    """
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, token = header.strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise Unauthenticated("the Authorization header must be 'Bearer <token>'")
    else:
        token = request.cookies.get(COOKIE_NAME, "")
        if not token:
            raise Unauthenticated("not authenticated")
        if request.method.upper() not in SAFE_METHODS:
            refuse_cross_origin(request, settings)
    return resolve_clinician(db, settings, token)


def ws_token(websocket: WebSocket) -> str | None:
    """The token of a WebSocket handshake: ``?token=...``, else the :data:`COOKIE_NAME` cookie.

    Returns None when neither is given, or when the token is empty or longer than
    :data:`~cardiopace.api.security.MAX_TOKEN_LENGTH`.
    """
    token = websocket.query_params.get("token") or websocket.cookies.get(COOKIE_NAME)
    if not token or len(token) > MAX_TOKEN_LENGTH:
        return None
    return token
