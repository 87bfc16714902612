"""The browser pages: plain HTML, CSS and ES modules from ``frontend/``, served as they are.

Pages carry no data: each one's module fetches what it shows from the API with the
session cookie (clinician pages) or the token in its own URL (``/cue/{share-token}``,
``/sensor/{device-token}``), so authorisation stays in the API and the WebSockets.
plotly.js is served from the installed ``plotly`` package (no CDN), and a Content Security
Policy keeps every page to this origin.

plotly.js and inline styles: the policy's ``style-src`` allows this origin's style sheets,
plus, by their SHA-256 hashes, exactly the style sheets that the installed plotly.js writes
into ``<style>`` elements of its own when it loads (its map library's CSS). The hashes are
read off the bundle that is served, so a plotly release that changes that CSS changes the
hashes with it, and no other inline style is allowed. plotly's own global rules, which it
adds through ``insertRule`` on a ``<style>`` element it creates, are not injected at all:
``frontend/css/vendor/plotly.js-<version>.css`` carries them, and the session page links it with
``id="plotly.js-style-global" class="no-inline-styles"``, plotly's switch for this.

Finding ``frontend/``: the ``CARDIOPACE_FRONTEND_DIR`` variable, else the checkout's
``frontend/`` (three levels above this file), as for the Alembic directory.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import logging
import os
import re
from collections.abc import Iterable
from pathlib import Path

import plotly
from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.responses import FileResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from starlette.responses import Response
from starlette.types import Scope

__all__ = [
    "FRONTEND_DIR_ENV",
    "csp_hash",
    "find_frontend_dir",
    "inline_style_sheets",
    "install_pages",
    "page_csp",
    "plotly_page_csp",
]

_log = logging.getLogger(__name__)

FRONTEND_DIR_ENV = "CARDIOPACE_FRONTEND_DIR"
"""Environment variable naming the frontend directory."""

_CSP_TEMPLATE = (
    "default-src 'self'; script-src 'self'; style-src 'self'{styles}; img-src 'self' data:; "
    "connect-src 'self'; media-src 'self'; object-src 'none'; base-uri 'none'; "
    "frame-ancestors 'none'; form-action 'self'"
)

# `document.createElement("style")`, then, within a few statements, `<name>.textContent=`
# and a string literal: how a bundler's "inject CSS" shim writes a style sheet (plotly.js
# 4.x: `var e=document.createElement("style");e.id="…",e.textContent=`…`,`).
_STYLE_ELEMENT = re.compile(r"""createElement\(\s*["']style["']\s*\)""")
_TEXT_CONTENT = re.compile(r"""\.textContent\s*=\s*(["'`])""")
_LOOKAHEAD = 400
_SIMPLE_ESCAPES = {"n": "\n", "r": "\r", "t": "\t", "b": "\b", "f": "\f", "v": "\v", "0": "\0"}


def _js_string(src: str, start: int) -> str:
    """The value of the JavaScript string literal whose opening quote is ``src[start]``.

    Handles the escapes of ECMAScript's string and template literals (``\\n``,
    ``\\xHH``, ``\\uHHHH``, ``\\u{H…}``, line continuations and quoted characters).

    Raises
    ------
    ValueError
        If the literal does not end, or is a template literal with a substitution (its
        value is known only when the script runs).
    """
    quote = src[start]
    out: list[str] = []
    i = start + 1
    while i < len(src):
        c = src[i]
        if c == quote:
            return "".join(out)
        if quote == "`" and src.startswith("${", i):
            raise ValueError(f"template literal at {start} has a substitution")
        if c != "\\":
            out.append(c)
            i += 1
            continue
        e = src[i + 1 : i + 2]
        if e in _SIMPLE_ESCAPES:
            out.append(_SIMPLE_ESCAPES[e])
            i += 2
        elif e == "x":
            out.append(chr(int(src[i + 2 : i + 4], 16)))
            i += 4
        elif e == "u" and src.startswith("{", i + 2):
            end = src.index("}", i + 3)
            out.append(chr(int(src[i + 3 : end], 16)))
            i = end + 1
        elif e == "u":
            out.append(chr(int(src[i + 2 : i + 6], 16)))
            i += 6
        elif e == "\r":
            i += 3 if src.startswith("\n", i + 2) else 2
        elif e in ("\n", "\u2028", "\u2029"):
            i += 2
        else:
            out.append(e)
            i += 2
    raise ValueError(f"string literal at {start} does not end")


def inline_style_sheets(bundle: str) -> tuple[str, ...]:
    """The style sheets a JavaScript bundle writes, as literals, into ``<style>`` elements.

    Parameters
    ----------
    bundle : str
        The script's source (plotly.js's ``plotly.min.js``).

    Returns
    -------
    tuple of str
        Each literal's value, in the order they appear. A ``<style>`` element whose text is
        not a literal (plotly's ``addStyleRule`` sheet, filled by ``insertRule``) is skipped.

    Examples
    --------
    >>> inline_style_sheets('var e=document.createElement("style");e.textContent="a{b:c}";')
    ('a{b:c}',)
    """
    sheets: list[str] = []
    for m in _STYLE_ELEMENT.finditer(bundle):
        text = _TEXT_CONTENT.search(bundle, m.end(), m.end() + _LOOKAHEAD)
        if text is not None:
            sheets.append(_js_string(bundle, text.start(1)))
    return tuple(sheets)


def csp_hash(text: str) -> str:
    """The CSP hash source of an inline style or script: ``'sha256-<base64>'``.

    References
    ----------
    W3C, Content Security Policy Level 3, section "Hash usage for script elements" (the
    digest of the element's text in UTF-8, base64-encoded).

    Examples
    --------
    >>> csp_hash("alert('Hello, world.');")
    "'sha256-qznLcsROx4GACP2dm0UCKCzCG+HiZ1guq6ZZDob/Tng='"
    """
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    return f"'sha256-{base64.b64encode(digest).decode('ascii')}'"


def page_csp(style_hashes: Iterable[str] = ()) -> str:
    """The Content Security Policy of the pages: nothing from another host, no inline
    script, and no inline style but those whose hash sources are given."""
    styles = "".join(f" {h}" for h in sorted(set(style_hashes)))
    return _CSP_TEMPLATE.format(styles=styles)


_PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


@functools.cache
def plotly_page_csp() -> str:
    """The pages' policy for the installed plotly.js (read once per process).

    A bundle whose style sheets cannot be read gets the policy without hashes, and the
    browser refuses those sheets (a console error on the session page, which the browser
    tests fail on); the error is logged.
    """
    bundle = _PLOTLY_JS.read_text(encoding="utf-8")
    try:
        sheets = inline_style_sheets(bundle)
    except ValueError:
        _log.exception("cannot read the inline style sheets of %s", _PLOTLY_JS)
        sheets = ()
    return page_csp(csp_hash(sheet) for sheet in sheets)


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
    return FileResponse(
        path, media_type="text/html", headers={"Content-Security-Policy": plotly_page_csp()}
    )


_SERVED = ("css/", "js/")
"""What ``/static`` serves of ``frontend/``: the style sheets and the scripts, and the
pages' HTML at its top. The tooling beside them (``package.json``, ``eslint.config.js``,
``node_modules/``) is not the service's to publish."""


class _StaticWithPolicy(StaticFiles):
    """``/static`` with the pages' policy on every file: the pages' HTML is there too
    (``/static/session.html``), and must not be a way around the policy."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        served = path.startswith(_SERVED) or ("/" not in path and path.endswith(".html"))
        if not served:
            response: Response = PlainTextResponse("Not Found", status_code=404)
        else:
            response = await super().get_response(path, scope)
        response.headers["Content-Security-Policy"] = plotly_page_csp()
        return response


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
    app.mount("/static", _StaticWithPolicy(directory=directory), name="static")
