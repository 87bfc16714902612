"""``/api/auth``: log in (bearer token and cookie), log out, who am I.

Access tokens are signed JWTs valid for 12 h. Logging out signs the token out for good:
its hash is stored (``revoked_tokens``) and refused by every request from then on, the
live sockets it opened are closed with 4401, and the browser's cookie is cleared.

Failed logins are rate limited per e-mail and per client address
(:mod:`cardiopace.api.ratelimit`): over the limit, a login is a 429 with ``Retry-After``,
answered before the password is checked; the first refusal of each blocked period is
audited as ``auth.login_throttled``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response, status

from cardiopace.api.auth import COOKIE_NAME, refuse_cross_origin, request_token
from cardiopace.api.deps import CurrentClinician, DbSession, SettingsDep
from cardiopace.api.openapi import error
from cardiopace.api.ratelimit import get_login_limiter
from cardiopace.api.schemas import ClinicianOut, LoginIn, TokenOut
from cardiopace.api.security import ACCESS_TOKEN_TTL
from cardiopace.services.auth import LoginAttempt, log_in, log_out

__all__ = ["router"]

router = APIRouter(prefix="/api/auth", tags=["auth"])

_LOGIN_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: error("Incorrect email or password"),
    429: error(
        "Too many failed logins for this e-mail or from this address; the password was not checked",
        retry_after=True,
    ),
}


def _cookie_secure(request: Request) -> bool:
    # Behind a TLS-terminating proxy, uvicorn's --proxy-headers makes the scheme https.
    return request.url.scheme == "https"


def _client_address(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


@router.post("/login", responses=_LOGIN_RESPONSES)
def login(
    body: LoginIn, request: Request, response: Response, db: DbSession, settings: SettingsDep
) -> TokenOut:
    """Exchange an email and password for an access token (also set as an HttpOnly cookie).

    After 5 failed logins for one e-mail, or 20 from one address, within 5 minutes, a login
    is a 429 with ``Retry-After`` until the oldest of those failures is 5 minutes old.
    """
    attempt = LoginAttempt(body.email, body.password, _client_address(request))
    token = log_in(db, settings, get_login_limiter(request), attempt)
    max_age = int(ACCESS_TOKEN_TTL.total_seconds())
    response.set_cookie(
        COOKIE_NAME,
        token,
        max_age=max_age,
        path="/",
        httponly=True,
        samesite="strict",
        secure=_cookie_secure(request),
    )
    return TokenOut(access_token=token, expires_in=max_age)


@router.post("/logout", status_code=status.HTTP_204_NO_CONTENT)
def logout(request: Request, db: DbSession, settings: SettingsDep) -> Response:
    """Sign out the request's access token (``Authorization: Bearer``, else the cookie) and
    clear the cookie. Needs no valid token, so an expired session can log out too.

    Without a bearer header it must come from this service's pages, like every other state
    change by cookie (:func:`~cardiopace.api.csrf.check_request_origin`), even when no
    cookie came with it: a SameSite=Strict cookie is not sent on another site's form post,
    but this answer's cookie deletion would still be applied, signing the browser out.
    """
    refuse_cross_origin(request, settings)
    manager = getattr(request.app.state, "manager", None)
    log_out(db, settings, None if manager is None else manager.bus, request_token(request))
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    response.delete_cookie(
        COOKIE_NAME,
        path="/",
        httponly=True,
        samesite="strict",
        secure=_cookie_secure(request),
    )
    return response


@router.get("/me")
def me(clinician: CurrentClinician) -> ClinicianOut:
    """The clinician the token belongs to."""
    return ClinicianOut.model_validate(clinician)
