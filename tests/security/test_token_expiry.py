"""Access tokens expire (#8): an expired token is refused end to end, over HTTP and on a
WebSocket, as a header, as the cookie and as ``?token=``; a token just short of its expiry
still works (so the refusals are about time, not about the way the token was made)."""

from __future__ import annotations

import datetime as dt
import time

import jwt
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from cardiopace.api.auth import COOKIE_NAME
from cardiopace.api.security import ACCESS_TOKEN_TTL, create_access_token
from cardiopace.settings import Settings
from tests.security.conftest import Account, World, audit_snapshot, hang_up, make_world, refused

pytestmark = pytest.mark.slow

TTL = dt.timedelta(hours=1)


def _tokens(settings: Settings, clinician_id: int) -> tuple[str, str]:
    """A token expired a second ago, and one with a minute (of a slow machine) left."""
    now = dt.datetime.now(dt.UTC)
    expired = create_access_token(
        settings, clinician_id, ttl=TTL, now=now - TTL - dt.timedelta(seconds=1)
    )
    alive = create_access_token(
        settings, clinician_id, ttl=TTL, now=now - TTL + dt.timedelta(minutes=1)
    )
    return expired, alive


def test_an_expired_token_is_refused_on_http_routes(
    client: TestClient, settings: Settings, clinician_a: Account, app: FastAPI
) -> None:
    world: World = make_world(client, clinician_a.headers, app.state.sessionmaker)
    expired, alive = _tokens(settings, clinician_a.id)
    urls = [
        "/api/auth/me",
        f"/api/subjects/{world.subject_id}",
        f"/api/sessions/{world.session_id}",
        f"/api/sessions/{world.session_id}/report.tcx",
    ]
    audit_before = audit_snapshot(app.state.sessionmaker)
    for url in urls:
        response = client.get(url, headers={"Authorization": f"Bearer {expired}"})
        assert response.status_code == 401, url
        assert response.json() == {"detail": "invalid or expired token"}, url
        assert response.headers["www-authenticate"] == "Bearer", url
        client.cookies.set(COOKIE_NAME, expired)
        try:
            assert client.get(url).status_code == 401, url
        finally:
            client.cookies.clear()
    assert audit_snapshot(app.state.sessionmaker) == audit_before  # nothing was read
    for url in urls:
        response = client.get(url, headers={"Authorization": f"Bearer {alive}"})
        assert response.status_code == 200, (url, response.text[:200])


def test_an_expired_token_is_refused_on_the_live_socket(
    client: TestClient, settings: Settings, clinician_a: Account, app: FastAPI
) -> None:
    world = make_world(client, clinician_a.headers, app.state.sessionmaker)
    expired, alive = _tokens(settings, clinician_a.id)
    url = f"/ws/sessions/{world.session_id}/live"
    audit_before = audit_snapshot(app.state.sessionmaker)
    assert refused(client, f"{url}?token={expired}") == (4401, "a clinician token is required")
    client.cookies.set(COOKIE_NAME, expired)
    try:
        assert refused(client, url)[0] == 4401
    finally:
        client.cookies.clear()
    assert audit_snapshot(app.state.sessionmaker) == audit_before
    with client.websocket_connect(f"{url}?token={alive}") as ws:
        assert ws.receive_json()["type"] == "backfill"
        hang_up(ws)


def test_a_login_token_expires_after_the_documented_ttl(
    client: TestClient, clinician_a: Account, settings: Settings
) -> None:
    response = client.post(
        "/api/auth/login", json={"email": clinician_a.email, "password": clinician_a.password}
    )
    assert response.status_code == 200, response.text
    body = response.json()
    claims = jwt.decode(body["access_token"], options={"verify_signature": False})
    assert claims["exp"] - claims["iat"] == int(ACCESS_TOKEN_TTL.total_seconds())
    assert body["expires_in"] == int(ACCESS_TOKEN_TTL.total_seconds())
    cookie = response.headers["set-cookie"]
    assert f"Max-Age={int(ACCESS_TOKEN_TTL.total_seconds())}" in cookie


def test_a_live_socket_closes_when_its_token_expires(
    client: TestClient, settings: Settings, clinician_a: Account, app: FastAPI
) -> None:
    # an accepted socket was once never checked again: it streamed on past the token's end
    world = make_world(client, clinician_a.headers, app.state.sessionmaker)
    now = dt.datetime.now(dt.UTC)
    short = create_access_token(
        settings, clinician_a.id, ttl=TTL, now=now - TTL + dt.timedelta(seconds=3)
    )
    with client.websocket_connect(f"/ws/sessions/{world.session_id}/live?token={short}") as ws:
        assert ws.receive_json()["type"] == "backfill"
        t0 = time.monotonic()
        with pytest.raises(WebSocketDisconnect) as info:
            while True:
                ws.receive_json()
    assert info.value.code == 4401 and "expired" in info.value.reason
    assert time.monotonic() - t0 < 15.0  # at the expiry (3 s, stamped to the second)
