"""Tokens in URLs never reach the server's log (api/redaction.py, cli/serve.py).

The cue screen, the phone page and the WebSockets carry their token in the URL (``?token=``,
``/cue/{token}``, ``/sensor/{token}``), and uvicorn logs every request's path and query
(``uvicorn.access``) and every WebSocket handshake's (``uvicorn.error``). Whoever could read
the log could open the cue screen, feed data as a device or act as the clinician.
"""

from __future__ import annotations

import logging
from pathlib import Path

import httpx2
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from cardiopace.api.redaction import (
    REDACTED,
    TokenRedactingFilter,
    redact_tokens,
    uvicorn_log_config,
)
from tests.e2e.conftest import Server, free_port

# fixed, not random: pytest-xdist's workers must collect the same parameter ids
SHARE = "cps_Q2hlY2tUaGF0VGhpc1NoYXJlVG9rZW5OZXZlckxlYWtz"
DEVICE = "cpd_Q2hlY2tUaGF0VGhpc0RldmljZVRva2VuTmV2ZXJMZWFr"
JWT = "eyJhbGciOiJIUzI1NiJ9.eyJzdWIiOiIxIn0.c2lnbmF0dXJlLXNpZ25hdHVyZQ"

CASES = [
    (f"/ws/cues?token={SHARE}", f"/ws/cues?token={REDACTED}"),
    (f"/ws/ingest?token={DEVICE}", f"/ws/ingest?token={REDACTED}"),
    (f"/ws/sessions/1/live?token={JWT}", f"/ws/sessions/1/live?token={REDACTED}"),
    (f"/ws/sessions/1/cues?x=1&token={SHARE}&y=2", f"/ws/sessions/1/cues?x=1&token={REDACTED}&y=2"),
    (f"/cue/{SHARE}", f"/cue/{REDACTED}"),
    (f"/sensor/{DEVICE}?preset=vo2", f"/sensor/{REDACTED}?preset=vo2"),
    (f"/api/x?access_token={JWT}", f"/api/x?access_token={REDACTED}"),
    (f"/anything/{SHARE}", f"/anything/{REDACTED}"),  # a stray token anywhere
    ("/api/sessions/3/log?offset=0&limit=500", "/api/sessions/3/log?offset=0&limit=500"),
]


@pytest.mark.parametrize(("path", "logged"), CASES)
def test_redact_tokens(path: str, logged: str) -> None:
    assert redact_tokens(path) == logged


def _format(record: logging.LogRecord, formatter: logging.Formatter) -> str:
    assert TokenRedactingFilter().filter(record) is True  # rewritten, never dropped
    return formatter.format(record)


def test_an_access_line_is_redacted_and_keeps_its_shape() -> None:
    from uvicorn.logging import AccessFormatter

    # the record exactly as uvicorn's h11/httptools protocols log a request
    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:50000", "GET", f"/cue/{SHARE}", "1.1", 200),
        None,
    )
    line = _format(record, AccessFormatter('%(client_addr)s - "%(request_line)s" %(status_code)s'))
    assert line == f'127.0.0.1:50000 - "GET /cue/{REDACTED} HTTP/1.1" 200 OK'
    assert SHARE not in line


def test_a_websocket_handshake_line_is_redacted() -> None:
    # as uvicorn's websockets protocol logs a handshake, on uvicorn.error
    record = logging.LogRecord(
        "uvicorn.error",
        logging.INFO,
        __file__,
        1,
        '%s - "WebSocket %s" [accepted]',
        ("127.0.0.1:50000", f"/ws/ingest?token={DEVICE}"),
        None,
    )
    line = _format(record, logging.Formatter("%(message)s"))
    assert line == f'127.0.0.1:50000 - "WebSocket /ws/ingest?token={REDACTED}" [accepted]'


def test_the_serve_log_config_puts_the_filter_on_both_loggers() -> None:
    config = uvicorn_log_config()
    for name in ("uvicorn.access", "uvicorn.error"):
        assert config["loggers"][name]["filters"] == ["cardiopace_redact_tokens"]
    from uvicorn.config import LOGGING_CONFIG

    assert "filters" not in LOGGING_CONFIG["loggers"]["uvicorn.access"]  # a copy was changed


def test_the_served_log_holds_no_token(tmp_path: Path) -> None:
    """End to end: a real ``cardiopace serve``, its stdout and stderr read back."""
    server = Server(tmp_path, free_port())
    server.start()
    try:
        for path in (f"/cue/{SHARE}", f"/sensor/{DEVICE}", f"/api/health?token={JWT}"):
            httpx2.get(server.base + path, timeout=10)
        # refused handshakes (no such tokens), logged by uvicorn.error: over real HTTP
        # they close with 4401, which the pages read (an HTTP 403, as before, has no code)
        for path in (f"/ws/cues?token={SHARE}", f"/ws/ingest?token={DEVICE}"):
            with (
                pytest.raises(ConnectionClosed) as closed,
                connect(server.ws_base + path, open_timeout=10) as ws,
            ):
                ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401, path
    finally:
        server.stop()
    assert server.log is not None
    log = server.log.read_text()
    assert f'"GET /cue/{REDACTED} HTTP/1.1" 200' in log
    assert f"/sensor/{REDACTED}" in log and f"/api/health?token={REDACTED}" in log
    assert f"/ws/ingest?token={REDACTED}" in log
    for token in (SHARE, DEVICE, JWT, SHARE[4:], DEVICE[4:]):
        assert token not in log
