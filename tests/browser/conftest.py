"""Browser tests: the real server (a ``cardiopace serve`` subprocess) and Debian's chromium
driven by Playwright (``executable_path``; no browser download).

Without ``/usr/bin/chromium`` the tests skip, unless ``CARDIOPACE_REQUIRE_BROWSER=1`` (set by
``.ci/run``, which installs chromium), when they fail instead. Every page is watched: a
console error or a request to any host but the service fails the test. Screenshots go to
``artifacts/screenshots/`` (``CARDIOPACE_ARTIFACTS`` overrides ``artifacts/``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from tests.e2e.conftest import EMAIL, PASSWORD, Server
from tests.e2e.conftest import server as server  # the same server fixture as the e2e tests

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--autoplay-policy=no-user-gesture-required",
]
ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = Path(os.environ.get("CARDIOPACE_ARTIFACTS", ROOT / "artifacts")) / "screenshots"

__all__ = ["EMAIL", "PASSWORD", "SCREENSHOTS", "Watched"]


def _require_browser() -> None:
    if Path(CHROMIUM).exists():
        return
    if os.environ.get("CARDIOPACE_REQUIRE_BROWSER") == "1":
        pytest.fail(
            f"chromium is required (CARDIOPACE_REQUIRE_BROWSER=1) but {CHROMIUM} is missing"
        )
    pytest.skip(f"no chromium at {CHROMIUM} (install Debian's chromium)")


# Module scope, not session: Playwright's sync API keeps an asyncio loop running while it
# is open, and later test modules call asyncio.run(), which refuses to run inside one.
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Watched:
    """A page with its console errors and foreign requests recorded."""

    page: Any
    origin: str
    console_errors: list[str] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)

    def check(self) -> None:
        assert not self.console_errors, self.console_errors
        assert not self.foreign, self.foreign

    def screenshot(self, name: str) -> Path:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        path = SCREENSHOTS / f"{name}.png"
        self.page.screenshot(path=str(path), full_page=False)
        return path


def watch(context: Any, server: Server, *, width: int = 1280, height: int = 800) -> Watched:
    """A new page in ``context`` at the given viewport, watched."""
    page = context.new_page()
    page.set_viewport_size({"width": width, "height": height})
    w = Watched(page, server.base)
    host = urlsplit(server.base).netloc

    def on_console(msg: Any) -> None:
        if msg.type == "error":
            w.console_errors.append(msg.text)

    def on_request(req: Any) -> None:
        parts = urlsplit(req.url)
        if parts.scheme in ("http", "https", "ws", "wss") and parts.netloc != host:
            w.foreign.append(req.url)

    page.on("console", on_console)
    page.on("pageerror", lambda exc: w.console_errors.append(str(exc)))
    page.on("request", on_request)
    page.on("websocket", lambda ws: on_request(type("R", (), {"url": ws.url})()))
    return w


@pytest.fixture
def context(browser: Any) -> Iterator[Any]:
    ctx = browser.new_context()
    try:
        yield ctx
    finally:
        ctx.close()
