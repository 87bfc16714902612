"""Signing out ends the token everywhere.

An access token is a signed JWT valid for 12 h. Before ``revoked_tokens``, logging out only
cleared the browser's cookie: a copy of the token (a bearer header, the cookie's old value,
a live socket's ``?token=``) went on working until it expired. Now the sign-out stores the
token's hash, every request and live-socket handshake refuses it, and the live sockets it
opened close with 4401.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from cardiopace.api.auth import COOKIE_NAME
from cardiopace.store.models import RevokedToken
from tests.security.conftest import SUBJECT_BODY, Account, audit_snapshot, hang_up, refused


def _sign_in(client: TestClient, account: Account) -> str:
    response = client.post(
        "/api/auth/login", json={"email": account.email, "password": account.password}
    )
    assert response.status_code == 200, response.text
    client.cookies.clear()  # each sign-in stands for another browser
    return str(response.json()["access_token"])


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _session(client: TestClient, account: Account, subject_id: int) -> int:
    body: dict[str, Any] = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "controller": "pi",
        "device": {"kind": "simulated", "subject": "S1"},
    }
    response = client.post("/api/sessions", json=body, headers=account.headers)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def test_a_signed_out_token_is_refused_by_every_way_in(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _session(client, clinician_a, subject_a)
    token = _sign_in(client, clinician_a)
    elsewhere = _sign_in(client, clinician_a)  # the same clinician on another computer
    assert token != elsewhere
    assert client.get("/api/auth/me", headers=_bearer(token)).status_code == 200

    assert client.post("/api/auth/logout", headers=_bearer(token)).status_code == 204
    assert client.get("/api/auth/me", headers=_bearer(token)).status_code == 401
    made = client.post("/api/subjects", json=SUBJECT_BODY, headers=_bearer(token))
    assert made.status_code == 401, made.text
    client.cookies.set(COOKIE_NAME, token)  # the cookie's old value, put back
    assert client.get("/api/auth/me").status_code == 401
    client.cookies.clear()
    assert refused(client, f"/ws/sessions/{sid}/live?token={token}")[0] == 4401

    # the other sign-in goes on; signing out again with the old token changes nothing
    assert client.get("/api/auth/me", headers=_bearer(elsewhere)).status_code == 200
    before = audit_snapshot(client.app.state.sessionmaker)  # type: ignore[attr-defined]
    assert client.post("/api/auth/logout", headers=_bearer(token)).status_code == 204
    assert audit_snapshot(client.app.state.sessionmaker) == before  # type: ignore[attr-defined]
    assert db.scalar(sa.select(sa.func.count()).select_from(RevokedToken)) == 1


def test_signing_out_by_cookie_ends_the_token_too(client: TestClient, clinician_a: Account) -> None:
    response = client.post(
        "/api/auth/login", json={"email": clinician_a.email, "password": clinician_a.password}
    )
    token = response.json()["access_token"]
    assert client.get("/api/auth/me").status_code == 200  # by the cookie
    own = {"Origin": "http://testserver"}  # the TestClient's origin, as the page's fetch sends
    assert client.post("/api/auth/logout", headers=own).status_code == 204
    assert client.get("/api/auth/me", headers=_bearer(token)).status_code == 401


def test_signing_out_closes_the_live_sockets_the_token_opened(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    sid = _session(client, clinician_a, subject_a)
    token = _sign_in(client, clinician_a)
    elsewhere = _sign_in(client, clinician_a)
    with (
        client.websocket_connect(f"/ws/sessions/{sid}/live?token={token}") as mine,
        client.websocket_connect(f"/ws/sessions/{sid}/live?token={elsewhere}") as other,
    ):
        assert mine.receive_json()["type"] == "backfill"
        assert other.receive_json()["type"] == "backfill"
        assert client.post("/api/auth/logout", headers=_bearer(token)).status_code == 204
        with pytest.raises(WebSocketDisconnect) as info:
            for _ in range(1000):
                mine.receive_json()
        assert (info.value.code, info.value.reason) == (4401, "signed out: sign in again")
        # a socket of another sign-in of the same clinician stays open: it gets the
        # marker placed after the sign-out
        placed = client.post(
            f"/api/sessions/{sid}/markers", json={"note": "after"}, headers=_bearer(elsewhere)
        )
        assert placed.status_code == 201, placed.text
        assert other.receive_json()["type"] == "marker"
        hang_up(other)


def test_signed_out_tokens_are_forgotten_once_they_would_have_expired(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    old = dt.datetime.now(dt.UTC) - dt.timedelta(hours=1)
    db.add(RevokedToken(token_hash="0" * 64, clinician_id=clinician_a.id, expires_at=old))
    db.commit()
    assert (
        client.post("/api/auth/logout", headers=_bearer(_sign_in(client, clinician_a))).status_code
        == 204
    )
    db.expire_all()
    hashes = list(db.scalars(sa.select(RevokedToken.token_hash)))
    assert len(hashes) == 1 and hashes[0] != "0" * 64
