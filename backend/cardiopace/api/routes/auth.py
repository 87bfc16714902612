"""``/api/auth``: log in (bearer token and cookie), log out, who am I.

Access tokens are stateless JWTs: logging out clears the cookie of this browser, but a copy
of the token stays valid until it expires (12 h).
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status

from cardiopace.api.accounts import MAX_EMAIL_LENGTH, authenticate, normalise_email
from cardiopace.api.deps import (
    COOKIE_NAME,
    CurrentClinician,
    DbSession,
    SettingsDep,
    audit,
    clinician_from_token,
    unauthorized,
)
from cardiopace.api.schemas import ClinicianOut, LoginIn, TokenOut
from cardiopace.api.security import ACCESS_TOKEN_TTL, create_access_token

__all__ = ["router"]

router = APIRouter(prefix="/api/auth", tags=["auth"])

_BAD_CREDENTIALS = "incorrect email or password"


def _cookie_secure(request: Request) -> bool:
    # Behind a TLS-terminating proxy, uvicorn's --proxy-headers makes the scheme https.
    return request.url.scheme == "https"


@router.post(
    "/login",
    responses={401: {"description": "Incorrect email or password"}},
)
def login(
    body: LoginIn, request: Request, response: Response, db: DbSession, settings: SettingsDep
) -> TokenOut:
    """Exchange an email and password for an access token (also set as an HttpOnly cookie)."""
    clinician = authenticate(db, body.email, body.password)
    if clinician is None:
        audit(
            db,
            "anonymous",
            "auth.login_failed",
            "clinician",
            None,
            {"email": normalise_email(body.email)[:MAX_EMAIL_LENGTH]},
        )
        db.commit()
        raise unauthorized(_BAD_CREDENTIALS)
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
    """Clear the token cookie. Needs no valid token, so an expired session can log out too."""
    clinician = clinician_from_token(db, settings, request.cookies.get(COOKIE_NAME))
    if clinician is not None:
        audit(db, clinician, "auth.logout", "clinician", clinician.id)
        db.commit()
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
