"""The one handler that answers a :class:`~cardiopace.services.errors.DomainError`.

Each class of domain error has its status code (:data:`STATUS`). The body is the one every
error of the API has: ``{"detail": "<reason>"}``, except a 422's, which has the documented
``HTTPValidationError`` shape with an empty ``loc`` (the request refused as a whole, see
:mod:`cardiopace.api.openapi`). A 401 carries ``WWW-Authenticate: Bearer``; an error with
``retry_after`` carries ``Retry-After``.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from cardiopace.services.errors import (
    Conflict,
    DomainError,
    Forbidden,
    Invalid,
    NotFound,
    Throttled,
    Unauthenticated,
    Unavailable,
)

__all__ = ["STATUS", "domain_error_response", "install"]

STATUS: dict[type[DomainError], int] = {
    Invalid: 422,
    Conflict: 409,
    NotFound: 404,
    Unauthenticated: 401,
    Forbidden: 403,
    Throttled: 429,
    Unavailable: 503,
}
"""The status code of each class of domain error (a subclass takes its parent's)."""


def _status(exc: DomainError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 400


def domain_error_response(exc: DomainError) -> JSONResponse:
    """The JSON answer to ``exc``: its status code, body and headers."""
    code = _status(exc)
    headers: dict[str, str] = {}
    if code == 401:
        headers["WWW-Authenticate"] = "Bearer"
    if exc.retry_after is not None:
        headers["Retry-After"] = str(exc.retry_after)
    if code == 422:
        content: object = {"detail": [{"loc": [], "msg": exc.message, "type": "value_error"}]}
    else:
        content = {"detail": exc.message}
    return JSONResponse(status_code=code, content=content, headers=headers or None)


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    """The handler registered for :class:`DomainError`."""
    if not isinstance(exc, DomainError):  # pragma: no cover - registered for it
        raise exc
    return domain_error_response(exc)


def install(app: FastAPI) -> None:
    """Register the domain error handler on ``app``."""
    app.add_exception_handler(DomainError, _handle)
