"""The browser pages: plain HTML, CSS and ES modules from ``frontend/``, served as they are.

Pages carry no data: each one's module fetches what it shows from the API with the
session cookie (clinician pages) or the token in its own URL (``/cue/{share-token}``,
``/sensor/{device-token}``), so authorisation stays in the API and the WebSockets.
plotly.js is served from the installed ``plotly`` package (no CDN), and a Content Security
Policy keeps every page to this origin.

Finding ``frontend/``: the ``CARDIOPACE_FRONTEND_DIR`` variable, else the checkout's
``frontend/`` (three levels above this file), as for the Alembic directory.
"""

from __future__ import annotations

import os
from pathlib import Path

import plotly
from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["CSP", "FRONTEND_DIR_ENV", "find_frontend_dir", "install_pages"]

FRONTEND_DIR_ENV = "CARDIOPACE_FRONTEND_DIR"
"""Environment variable naming the frontend directory."""

CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; media-src 'self'; object-src 'none'; base-uri 'none'; "
    "frame-ancestors 'none'; form-action 'self'"
)
"""Content Security Policy of every page: nothing from another host."""

_PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"

_PAGES = {
    "/": "index.html",
    "/subjects": "subjects.html",
    "/sessions/new": "new-session.html",
}


def find_frontend_dir() -> Path:
    """The directory of the pages.

    Raises
    ------
    RuntimeError
        If none holds ``index.html``.
    """
    env = os.environ.get(FRONTEND_DIR_ENV)
    candidates = [Path(env)] if env else []
    candidates += [p / "frontend" for p in Path(__file__).resolve().parents]
    for c in candidates:
        if (c / "index.html").is_file():
            return c.resolve()
    raise RuntimeError(f"cannot find the frontend directory (index.html); set {FRONTEND_DIR_ENV}")


def _page(directory: Path, name: str) -> FileResponse:
    path = directory / name
    if not path.is_file():
        raise HTTPException(404, "page not found")
    return FileResponse(path, media_type="text/html", headers={"Content-Security-Policy": CSP})


def install_pages(app: FastAPI) -> None:
    """Add the page routes and ``/static`` to ``app`` (no-op without a frontend directory)."""
    try:
        directory = find_frontend_dir()
    except RuntimeError:
        return
    router = APIRouter(include_in_schema=False)

    for route, name in _PAGES.items():

        def handler(name: str = name) -> FileResponse:
            return _page(directory, name)

        router.add_api_route(route, handler, methods=["GET"])

    @router.get("/sessions/{session_id}")
    def session_page(session_id: int) -> FileResponse:
        return _page(directory, "session.html")

    @router.get("/cue/{token}")
    def cue_page(token: str) -> FileResponse:
        return _page(directory, "cue.html")

    @router.get("/sensor/{token}")
    def sensor_page(token: str) -> FileResponse:
        return _page(directory, "sensor.html")

    @router.get("/static/vendor/plotly.min.js")
    def plotly_js() -> FileResponse:
        return FileResponse(_PLOTLY_JS, media_type="text/javascript")

    app.include_router(router)
    app.mount("/static", StaticFiles(directory=directory), name="static")
