"""A minimal WebDriver BiDi client, to drive Debian's stock Firefox ESR from the tests.

Playwright drives only its own patched Firefox builds (downloaded, which this project
never does) and Debian ships no geckodriver. Firefox (since 129) speaks the W3C WebDriver
BiDi protocol itself on ``--remote-debugging-port``, over a WebSocket, so a few commands
written here against the specification (https://w3c.github.io/webdriver-bidi/) are enough:
``session.new``, ``session.subscribe``, ``browsingContext.navigate`` /
``setViewport`` / ``captureScreenshot``, ``script.evaluate`` / ``callFunction``. Events
(console messages, requests) are kept as they arrive.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

__all__ = ["FIREFOX", "BidiError", "Firefox"]

FIREFOX = shutil.which("firefox-esr") or shutil.which("firefox") or "/usr/bin/firefox-esr"


class BidiError(RuntimeError):
    """The browser answered a command with an error."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Firefox:
    """A headless Firefox with a fresh profile, driven over WebDriver BiDi."""

    def __init__(self, executable: str = FIREFOX, *, timeout_s: float = 60.0) -> None:
        self.profile = Path(tempfile.mkdtemp(prefix="cardiopace-ff-"))
        # no telemetry, updates or first-run pages: the machine's network is closed
        (self.profile / "user.js").write_text(
            "\n".join(
                f'user_pref("{k}", {json.dumps(v)});'
                for k, v in {
                    "app.update.enabled": False,
                    "browser.shell.checkDefaultBrowser": False,
                    "datareporting.policy.dataSubmissionEnabled": False,
                    "toolkit.telemetry.enabled": False,
                    "browser.startup.homepage_override.mstone": "ignore",
                    "network.captive-portal-service.enabled": False,
                    "extensions.update.enabled": False,
                    "media.autoplay.default": 0,
                }.items()
            )
            + "\n"
        )
        port = _free_port()
        self.log = self.profile / "firefox.log"
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                [
                    executable,
                    "-headless",
                    "-no-remote",
                    "-profile",
                    str(self.profile),
                    f"--remote-debugging-port={port}",
                    "about:blank",
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "MOZ_HEADLESS": "1"},
            )
        deadline = time.monotonic() + timeout_s
        while "WebDriver BiDi listening" not in self.log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise BidiError(f"firefox did not start: {self.log.read_text(errors='replace')}")
            time.sleep(0.1)
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(
            connect(f"ws://127.0.0.1:{port}/session", max_size=2**26)
        )
        self._id = 0
        self.events: list[dict[str, Any]] = []
        self.cmd("session.new", {"capabilities": {}})
        self.cmd("session.subscribe", {"events": ["log.entryAdded", "network.beforeRequestSent"]})
        tree = self.cmd("browsingContext.getTree", {})
        self.context: str = tree["contexts"][0]["context"]

    def cmd(self, method: str, params: dict[str, Any], timeout_s: float = 30.0) -> Any:
        """Send one command and return its result (events that arrive meanwhile are kept)."""
        self._id += 1
        my = self._id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BidiError(f"{method}: no answer in {timeout_s} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("type") == "event":
                self.events.append(msg)
            elif msg.get("id") == my:
                if msg.get("type") == "error":
                    raise BidiError(f"{method}: {msg.get('error')}: {msg.get('message')}")
                return msg.get("result")

    def navigate(self, url: str) -> None:
        self.cmd(
            "browsingContext.navigate", {"context": self.context, "url": url, "wait": "complete"}
        )

    def viewport(self, width: int, height: int) -> None:
        self.cmd(
            "browsingContext.setViewport",
            {"context": self.context, "viewport": {"width": width, "height": height}},
        )

    def js(self, function: str, *, gesture: bool = False) -> Any:
        """Run ``function`` (a JS function declaration) in the page; its result, passed
        through JSON. ``gesture`` runs it as a user activation (a tap), which Web Audio
        needs."""
        res = self.cmd(
            "script.callFunction",
            {
                "functionDeclaration": f"async () => JSON.stringify(await ({function})())",
                "target": {"context": self.context},
                "awaitPromise": True,
                "userActivation": gesture,
            },
        )
        if res.get("type") == "exception":
            raise BidiError(f"script failed: {res['exceptionDetails'].get('text')}")
        value = res["result"]
        return None if value.get("type") == "undefined" else json.loads(value["value"])

    def wait_for(self, function: str, timeout_s: float = 20.0, poll_s: float = 0.1) -> Any:
        """Poll ``function`` until it returns something truthy; that value."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.js(function)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BidiError(f"timed out after {timeout_s} s waiting for {function}")
            time.sleep(poll_s)

    def screenshot(self, path: Path) -> Path:
        res = self.cmd("browsingContext.captureScreenshot", {"context": self.context})
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(res["data"]))
        return path

    def console_errors(self) -> list[str]:
        return [
            str(e["params"].get("text"))
            for e in self.events
            if e.get("method") == "log.entryAdded" and e["params"].get("level") == "error"
        ]

    def requested(self) -> list[str]:
        return [
            str(e["params"]["request"]["url"])
            for e in self.events
            if e.get("method") == "network.beforeRequestSent"
        ]

    def close(self) -> None:
        try:
            if getattr(self, "ws", None) is not None:
                # the browser may close the socket as it exits
                with contextlib.suppress(Exception):
                    self.cmd("browser.close", {}, timeout_s=5)
                self._stack.close()
        finally:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
            shutil.rmtree(self.profile, ignore_errors=True)
