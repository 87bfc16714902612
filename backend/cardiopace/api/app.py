"""The FastAPI application: :func:`create_app`.

What the app does around the routes
-----------------------------------
- **Lifespan.** At start-up: migrate the database to head, make the engine and the session
  factory, check that the secret key is usable, then run ``app.state.startup_hooks``. At
  shut-down: run ``app.state.shutdown_hooks`` (in reverse order), then dispose of the engine.
- **Hooks.** ``app.state.startup_hooks`` and ``app.state.shutdown_hooks`` are lists of async
  callables taking the app; append to them after :func:`create_app` and before the server
  starts. Start-up hooks run once the database is ready (``app.state.sessionmaker`` is set),
  shut-down hooks before the engine goes away: the place to start and stop the session
  runtime. A start-up hook that raises aborts the start; the shut-down hooks still run (so
  they must cope with what never started), and one that raises is logged and the others
  run.
- **Routers.** :data:`ROUTERS` lists them; each carries its own ``/api/...`` prefix.
- **Limits.** A request body over :data:`MAX_BODY_BYTES` (1 MiB) is a 413, found from
  ``Content-Length`` before anything is read, or while a chunked body streams in.
- **Errors.** Malformed JSON (or JSON the parser refuses: a 5000-digit number, nesting
  thousands deep) is a 400, a body without a JSON ``Content-Type`` a 415, a body that fails
  its schema a 422 naming each field and why; none echoes the input back (it may hold a
  password). A service's domain error is answered with its status code
  (:mod:`cardiopace.api.errors`).
- **Headers.** Every response carries ``X-Content-Type-Options: nosniff``,
  ``Referrer-Policy: no-referrer`` and ``X-Frame-Options: DENY``; ``/api/`` responses also
  ``Cache-Control: no-store`` (they hold health data and tokens).
- **CORS** for ``settings.allowed_origins``, with credentials (the cookie).
- The OpenAPI document at ``/openapi.json``, with every status code the service answers
  (:mod:`cardiopace.api.openapi`). No Swagger UI page: FastAPI's loads its script
  and styles from a CDN, which the pages' policy (nothing from another host) rules out.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import AsyncIterator, Awaitable, Callable

import sqlalchemy as sa
from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, Response
from fastapi.routing import iter_route_contexts
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketState

from cardiopace import __version__
from cardiopace.api import errors, openapi
from cardiopace.api.routes import auth, devices, subjects
from cardiopace.devices.factory import set_serial_network_allowed
from cardiopace.settings import Settings, get_settings
from cardiopace.store.db import make_engine, make_sessionmaker, upgrade_to_head

__all__ = [
    "MAX_BODY_BYTES",
    "ROUTERS",
    "SECURITY_HEADERS",
    "Hook",
    "create_app",
]

_log = logging.getLogger(__name__)

MAX_BODY_BYTES = 1024 * 1024
"""Largest request body accepted, in bytes (1 MiB)."""

SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
)
"""Headers added to every HTTP response (unless the route set them itself)."""

ROUTERS: tuple[APIRouter, ...] = (
    auth.router,
    subjects.router,
    devices.router,
)
"""The routers :func:`create_app` includes, in this order."""

Hook = Callable[[FastAPI], Awaitable[None]]
"""A start-up or shut-down hook: an async callable taking the app."""


def _too_large_detail(limit: int) -> str:
    return f"request body is larger than the limit of {limit} bytes"


class _BodyTooLargeError(HTTPException):
    """Raised from ``receive`` when a streamed body passes the limit.

    An HTTPException, so that FastAPI's body parsing lets it through to the usual JSON error
    handler instead of turning it into a generic 400.
    """

    def __init__(self, limit: int) -> None:
        super().__init__(status_code=413, detail=_too_large_detail(limit))


class _BodyLimitMiddleware:
    """Refuse request bodies over ``limit`` bytes with a JSON 413.

    ``Content-Length`` is checked before the app runs; a body without one (chunked) is
    counted as it arrives, and the app's read fails once it passes the limit, before the
    route sees any of it.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.limit:
            await self._refuse(send)
            return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise _BodyTooLargeError(self.limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLargeError:
            if started:
                raise
            await self._refuse(send)
        except BaseExceptionGroup as group:
            # Starlette runs some middleware in task groups, which wrap what they raise.
            matched, rest = group.split(_BodyTooLargeError)
            if matched is None or rest is not None or started:
                raise
            await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": _too_large_detail(self.limit)}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class _SecurityHeadersMiddleware:
    """Add :data:`SECURITY_HEADERS` to every response, ``Cache-Control`` to ``/api/`` ones."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = list(SECURITY_HEADERS)
        if str(scope.get("path", "")).startswith("/api/"):
            extra.append((b"cache-control", b"no-store"))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                present = {name.lower() for name, _ in headers}
                headers += [(name, value) for name, value in extra if name not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _error_location(loc: tuple[int | str, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "cookie")]
    return ".".join(parts) or "body"


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    """400 for a body that is not JSON, 415 for one not sent as JSON, 422 with ``field: reason``
    for one that fails its schema.

    The offending input is not echoed back: it may be a password or a megabyte of text.
    """
    if not isinstance(exc, RequestValidationError):  # pragma: no cover - registered for it
        raise exc
    errors = exc.errors()
    for error in errors:
        if error.get("type") == "json_invalid":
            reason = (error.get("ctx") or {}).get("error", "malformed")
            pos = error["loc"][-1] if error.get("loc") else "?"
            return JSONResponse(
                status_code=400,
                content={"detail": f"request body is not valid JSON: {reason} at byte {pos}"},
            )
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    is_json = content_type == "application/json" or content_type.endswith("+json")
    if not is_json and any(tuple(e.get("loc", ())) == ("body",) for e in errors):
        # FastAPI hands a non-JSON body over as bytes, which then fails as "not an object".
        return JSONResponse(
            status_code=415,
            content={
                "detail": "request body must be JSON, sent with Content-Type: application/json"
            },
        )
    detail = [
        {
            "loc": list(error.get("loc", ())),
            "msg": f"{_error_location(tuple(error.get('loc', ())))}: {error.get('msg', '')}",
            "type": error.get("type", "value_error"),
        }
        for error in errors
    ]
    return JSONResponse(status_code=422, content={"detail": detail})


async def _http_error(request: Request, exc: Exception) -> Response:
    """FastAPI's usual HTTP error, with a clearer reason when the JSON parser gave up, and
    every 422 in the documented ``HTTPValidationError`` shape (a list of ``loc, msg, type``).

    A number of more than 4300 digits or nesting deeper than the parser's recursion limit
    is valid JSON that :func:`json.loads` refuses; FastAPI reports that as a bare "error
    parsing the body", so the cause is named here.
    """
    if not isinstance(exc, StarletteHTTPException):  # pragma: no cover - registered for it
        raise exc
    cause = exc.__cause__
    if exc.status_code == 400 and isinstance(cause, RecursionError):
        return JSONResponse(
            status_code=400,
            content={"detail": "request body is not usable JSON: nested too deeply"},
        )
    if exc.status_code == 400 and isinstance(cause, ValueError):
        reason = str(cause).split(";")[0]
        return JSONResponse(
            status_code=400, content={"detail": f"request body is not usable JSON: {reason}"}
        )
    if exc.status_code == 405:
        # Starlette's Allow names the methods of the first route whose path matched, not
        # of the resource: GET alone for a path that also takes POST and DELETE
        return JSONResponse(
            status_code=405,
            content={"detail": "Method Not Allowed"},
            headers={"Allow": ", ".join(_allowed_methods(request))},
        )
    if exc.status_code == 422 and isinstance(exc.detail, str):
        # a route's own check (a band upside down, a file that does not parse): the same
        # shape as a schema validation error, as the OpenAPI schema documents every 422
        return JSONResponse(
            status_code=422,
            content={"detail": [{"loc": [], "msg": exc.detail, "type": "value_error"}]},
            headers=getattr(exc, "headers", None),
        )
    return await http_exception_handler(request, exc)


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app takes at the request's path (RFC 9110's
    ``Allow``), sorted (no HEAD: the routes do not answer it)."""
    path = request.scope.get("path", "")
    methods: set[str] = set()
    for ctx in iter_route_contexts(request.app.routes):
        if ctx.methods and ctx.path and compile_path(ctx.path)[0].match(path):
            methods |= set(ctx.methods)
    return sorted(methods)


# SQLSTATEs of PostgreSQL's "try again" failures: lock_not_available, serialization_failure,
# deadlock_detected, query_canceled (a statement or lock timeout)
_PG_RETRY_STATES = frozenset({"55P03", "40001", "40P01", "57014"})
_SQLITE_BUSY = ("database is locked", "database table is locked", "database is busy")


def _is_busy(exc: BaseException) -> bool:
    """Whether a database error says only "busy, try again": SQLite's lock wait ran out (its
    busy timeout, 5 s), or PostgreSQL gave up on a lock or a serialisation."""
    orig = getattr(exc, "orig", None)
    state = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    if state in _PG_RETRY_STATES:
        return True
    return any(s in str(orig or exc).lower() for s in _SQLITE_BUSY)


async def _database_error(request: Request | WebSocket, exc: Exception) -> Response | None:
    """503 with ``Retry-After`` when the database is busy (a writer held the lock past the
    busy timeout), never a 500: the request changed nothing and may simply be sent again.
    A WebSocket handshake (its audit write, say) is closed with 1013, try again later. Any
    other database error stays a 500."""
    if not isinstance(exc, sa.exc.OperationalError) or not _is_busy(exc):
        raise exc
    method = request.scope.get("method", "WEBSOCKET")
    _log.warning("%s %s: the database is busy: %s", method, request.url.path, exc.orig)
    if isinstance(request, WebSocket):
        with contextlib.suppress(RuntimeError, OSError):
            if request.application_state == WebSocketState.CONNECTING:
                await request.accept()
            await request.close(code=1013, reason="the database is busy: try again in a moment")
        return None
    return JSONResponse(
        status_code=503,
        content={"detail": "the database is busy: try again in a moment"},
        headers={"Retry-After": "1"},
    )


async def _run_shutdown_hooks(app: FastAPI, hooks: list[Hook]) -> None:
    for hook in reversed(hooks):
        try:
            await hook(app)
        except Exception:
            _log.exception("shutdown hook %r failed", hook)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    # Blocking work (migrations, reading or creating the key file) stays off the event loop.
    await run_in_threadpool(upgrade_to_head, settings.database_url)
    await run_in_threadpool(settings.get_secret_key)
    engine = make_engine(settings.database_url)
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    try:
        for hook in list(app.state.startup_hooks):
            await hook(app)
        yield
    finally:
        try:
            await _run_shutdown_hooks(app, list(app.state.shutdown_hooks))
        finally:
            engine.dispose()


def create_app(settings: Settings | None = None) -> FastAPI:
    """The cardiopace web application.

    Parameters
    ----------
    settings : Settings, optional
        Default: :func:`cardiopace.settings.get_settings` (the ``CARDIOPACE_*`` environment).

    Returns
    -------
    fastapi.FastAPI
        With ``app.state.settings`` set, and ``app.state.startup_hooks`` /
        ``app.state.shutdown_hooks`` empty lists to append to (see the module docstring);
        ``app.state.engine`` and ``app.state.sessionmaker`` are set by the lifespan.
    """
    if settings is None:
        settings = get_settings()
    app = FastAPI(
        title="cardiopace",
        version=__version__,
        description="Heart-rate steered rhythmic exercise: subjects, devices, sessions, cues.",
        lifespan=_lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url="/openapi.json",
    )
    openapi.install(app)
    app.state.settings = settings
    # the device layer has no settings of its own: it is told which serial URLs it may open
    set_serial_network_allowed(settings.serial_allow_network)
    app.state.startup_hooks = []
    app.state.shutdown_hooks = []
    for router in ROUTERS:
        app.include_router(router)
    errors.install(app)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(sa.exc.OperationalError, _database_error)  # type: ignore[arg-type]
    # Added last = outermost: the 413 and the CORS preflight get the security headers too.
    app.add_middleware(_BodyLimitMiddleware, limit=MAX_BODY_BYTES)
    app.add_middleware(
        CORSMiddleware,
        allow_origins=list(settings.allowed_origins),
        allow_credentials=True,
        allow_methods=["GET", "POST", "PATCH", "DELETE"],
        allow_headers=["Authorization", "Content-Type"],
    )
    app.add_middleware(_SecurityHeadersMiddleware)
    return app
