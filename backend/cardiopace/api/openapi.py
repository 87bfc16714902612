"""The OpenAPI document: every status code the service answers, with its body.

FastAPI documents a route's success and, when it has parameters, its schema 422. The rest
of what the service answers comes from what every route shares, and
:func:`document_errors` adds it to each operation from the operation's shape:

- every operation: 503 with ``Retry-After`` when the database is busy
  (:func:`cardiopace.api.app._database_error`);
- an operation that needs a clinician: 401 without a valid token; one that changes
  something (not GET) also 403, for a cookie sent from a page of another origin;
- an operation with path ids: 404, for a row that is missing or another clinician's;
- every operation: 413 for a request body over the size limit, which is checked before
  routing (a GET with a body too);
- an operation with a JSON request body: 400 for a body that is not JSON, 415 for one
  sent without a JSON ``Content-Type``.

What only some routes answer (a 409 for a session in the wrong state, a login's 429, a
report pool's 503) the route declares itself, with the constants here. Every error body
but a 422 is :class:`ErrorOut`; a 422 is FastAPI's ``HTTPValidationError``, whether the
schema refused a field (``loc`` names it) or the route refused the request as a whole
(``loc`` empty: a check the schema cannot state, such as a band inside the exercise's
band, or a target under the subject's HR ceiling).

Examples
--------
>>> ops = {"paths": {"/x/{x_id}": {"get": {"parameters": [{"in": "path", "name": "x_id"}],
...     "responses": {"200": {"description": "OK"}}, "security": [{"HTTPBearer": []}]}}}}
>>> sorted(document_errors(ops)["paths"]["/x/{x_id}"]["get"]["responses"])
['200', '401', '404', '413', '503']
"""

from __future__ import annotations

import copy
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

__all__ = [
    "BUSY_DATABASE",
    "ErrorOut",
    "conflict",
    "document_errors",
    "install",
]


class ErrorOut(BaseModel):
    """An error other than a 422: what went wrong, in words fit for the user."""

    detail: str


_ERROR_REF = {"$ref": "#/components/schemas/ErrorOut"}
_RETRY_AFTER = {
    "Retry-After": {
        "description": "Seconds to wait before sending the request again",
        "schema": {"type": "integer", "minimum": 1},
    }
}


def error(description: str, *, retry_after: bool = False) -> dict[str, Any]:
    """A route's ``responses`` entry for an :class:`ErrorOut` answer."""
    out: dict[str, Any] = {"description": description, "model": ErrorOut}
    if retry_after:
        out["headers"] = _RETRY_AFTER
    return out


def conflict(description: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route that answers 409 when ``description`` holds."""
    return {409: error(description)}


BUSY_DATABASE = "The database is busy; nothing was changed: send the request again"

_SHARED: tuple[tuple[str, str, str], ...] = (
    # (status, when, description)
    ("503", "always", BUSY_DATABASE),
    ("401", "secured", "No valid token: sign in (or the token was signed out or expired)"),
    ("403", "secured-change", "Cookie-authenticated, from a page of another origin"),
    ("404", "path", "No such object for this clinician (another clinician's looks missing)"),
    ("400", "json-body", "The request body is not (usable) JSON"),
    ("413", "always", "The request body is over the size limit (1 MiB), whatever the method"),
    ("415", "json-body", "The request body was not sent as application/json"),
)


def _applies(when: str, method: str, op: dict[str, Any]) -> bool:
    secured = bool(op.get("security"))
    content = op.get("requestBody", {}).get("content", {})
    if when == "always":
        return True
    if when == "secured":
        return secured
    if when == "secured-change":
        return secured and method != "get"
    if when == "path":
        return any(p.get("in") == "path" for p in op.get("parameters", []))
    if when == "json-body":
        return "application/json" in content
    raise ValueError(f"unknown condition {when!r}")


def document_errors(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` (an OpenAPI document) with the shared error responses added to each
    operation that can answer them (see the module docstring); a route's own entry for a
    status is kept. A new document; ``schema`` is not changed."""
    out = copy.deepcopy(schema)
    for item in out.get("paths", {}).values():
        for method, op in item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            for status, when, description in _SHARED:
                if status in responses or not _applies(when, method, op):
                    continue
                entry: dict[str, Any] = {
                    "description": description,
                    "content": {"application/json": {"schema": _ERROR_REF}},
                }
                if status == "503":
                    entry["headers"] = _RETRY_AFTER
                responses[status] = entry
    components = out.setdefault("components", {}).setdefault("schemas", {})
    components.setdefault("ErrorOut", ErrorOut.model_json_schema())
    return out


def install(app: FastAPI) -> None:
    """Make ``app.openapi`` build (once) FastAPI's document completed by
    :func:`document_errors`."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = document_errors(
                get_openapi(
                    title=app.title,
                    version=app.version,
                    description=app.description,
                    routes=app.routes,
                )
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
