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

from fastapi import APIRouter, HTTPException, Request, Response, status

from cardiopace.api.accounts import MAX_EMAIL_LENGTH, authenticate, normalise_email
from cardiopace.api.deps import (
    COOKIE_NAME,
    CurrentClinician,
    DbSession,
    SettingsDep,
    audit,
    check_request_origin,
    clinician_from_token,
    request_token,
    revoke_access_token,
    unauthorized,
)
from cardiopace.api.openapi import error
from cardiopace.api.ratelimit import get_login_limiter
from cardiopace.api.revocation import access_token_topic, announce_revoked
from cardiopace.api.schemas import ClinicianOut, LoginIn, TokenOut
from cardiopace.api.security import ACCESS_TOKEN_TTL, create_access_token

__all__ = ["router"]

router = APIRouter(prefix="/api/auth", tags=["auth"])

_BAD_CREDENTIALS = "incorrect email or password"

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
    email = normalise_email(body.email)[:MAX_EMAIL_LENGTH]
    address = _client_address(request)
    limiter = get_login_limiter(request)
    refusal = limiter.check(address, email)
    if refusal is not None:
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
        raise HTTPException(
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
            detail=f"too many failed logins for this {refusal.limit}: try again in "
            f"{refusal.retry_after_s} s",
            headers={"Retry-After": str(refusal.retry_after_s)},
        )
    clinician = authenticate(db, body.email, body.password)
    if clinician is None:
        limiter.record_failure(address, email)
        audit(db, "anonymous", "auth.login_failed", "clinician", None, {"email": email})
        db.commit()
        raise unauthorized(_BAD_CREDENTIALS)
    limiter.record_success(address, email)
    token = create_access_token(settings, clinician.id)
    audit(db, clinician, "auth.login", "clinician", clinician.id)
    db.commit()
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
    change by cookie (:func:`~cardiopace.api.deps.check_request_origin`), even when no
    cookie came with it: a SameSite=Strict cookie is not sent on another site's form post,
    but this answer's cookie deletion would still be applied, signing the browser out.
    """
    if request.headers.get("authorization") is None:
        refusal = check_request_origin(request, settings)
        if refusal is not None:
            raise HTTPException(status_code=status.HTTP_403_FORBIDDEN, detail=refusal)
    token = request_token(request)
    clinician = clinician_from_token(db, settings, token)
    if clinician is not None and token is not None:
        token_hash = revoke_access_token(db, settings, clinician, token)
        audit(db, clinician, "auth.logout", "clinician", clinician.id)
        db.commit()
        manager = getattr(request.app.state, "manager", None)
        announce_revoked(
            None if manager is None else manager.bus, access_token_topic(clinician.id), token_hash
        )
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
