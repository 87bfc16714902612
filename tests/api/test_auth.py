"""Tests of /api/auth, of the authentication dependencies (api/deps.py, api/auth.py) on
every route, of the WebSocket helpers, and of api/accounts.py."""

from __future__ import annotations

import datetime as dt
import re
import secrets
import time
from collections.abc import Callable
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI, WebSocket
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.accounts import AccountError, authenticate, create_clinician
from cardiopace.api.auth import COOKIE_NAME, ws_token
from cardiopace.api.csrf import check_ws_origin
from cardiopace.api.security import (
    create_access_token,
    hash_password,
    new_device_token,
    new_share_token,
)
from cardiopace.services.audit import audit
from cardiopace.services.auth import (
    clinician_from_token,
    device_from_token,
    session_from_share_token,
)
from cardiopace.settings import Settings
from cardiopace.store.models import Clinician, Device, ExerciseSession, Subject
from tests.api.conftest import Account, audit_rows, bearer, expired_headers

# Routes anyone may call; every other /api/ route needs a clinician's access token.
# (/api/health belongs to the full service app, cardiopace.api.service.)
PUBLIC_ROUTES = {
    ("POST", "/api/auth/login"),
    ("POST", "/api/auth/logout"),
    ("GET", "/api/health"),
}


def _login(client: TestClient, email: str, password: str, **kwargs: Any) -> Any:
    return client.post("/api/auth/login", json={"email": email, "password": password}, **kwargs)


# --- login, logout, me -----------------------------------------------------------------------


def test_login_returns_a_bearer_token_that_works(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    response = _login(client, clinician_a.email, clinician_a.password)
    assert response.status_code == 200
    body = response.json()
    assert body["token_type"] == "bearer"
    assert body["expires_in"] == 12 * 3600
    client.cookies.clear()  # the bearer alone must be enough
    me = client.get("/api/auth/me", headers={"Authorization": f"Bearer {body['access_token']}"})
    assert me.status_code == 200
    assert me.json()["id"] == clinician_a.id
    assert me.json()["email"] == clinician_a.email
    assert "password_hash" not in me.json()
    (row,) = audit_rows(db, "auth.login")
    assert (row.who, row.clinician_id) == (clinician_a.who, clinician_a.id)


def test_login_email_is_case_insensitive(client: TestClient, clinician_a: Account) -> None:
    response = _login(client, "  " + clinician_a.email.upper(), clinician_a.password)
    assert response.status_code == 200


def test_login_sets_an_httponly_strict_cookie(client: TestClient, clinician_a: Account) -> None:
    response = _login(client, clinician_a.email, clinician_a.password)
    cookie = response.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}={response.json()['access_token']};")
    flags = {part.strip().split("=")[0].lower() for part in cookie.split(";")}
    assert {"httponly", "path", "max-age", "samesite"} <= flags
    assert "samesite=strict" in cookie.lower()
    assert "secure" not in flags  # plain http: a Secure cookie would never come back


def test_login_over_https_sets_a_secure_cookie(app: FastAPI, clinician_a: Account) -> None:
    with TestClient(app, base_url="https://testserver") as secure_client:
        response = _login(secure_client, clinician_a.email, clinician_a.password)
    assert response.status_code == 200
    flags = {part.strip().lower() for part in response.headers["set-cookie"].split(";")}
    assert "secure" in flags
    assert "httponly" in flags


def test_the_cookie_alone_authenticates(client: TestClient, clinician_a: Account) -> None:
    token = _login(client, clinician_a.email, clinician_a.password).json()["access_token"]
    client.cookies.clear()
    client.cookies.set(COOKIE_NAME, token)
    assert client.get("/api/auth/me").status_code == 200
    # An explicit header wins over the cookie, even a bad one.
    assert client.get("/api/auth/me", headers={"Authorization": "Bearer nope"}).status_code == 401


@pytest.mark.parametrize("who", ["unknown-email", "wrong-password", "inactive"])
def test_login_failure_is_one_generic_401(
    client: TestClient, clinician_a: Account, db: Session, who: str
) -> None:
    email, password = clinician_a.email, clinician_a.password
    if who == "unknown-email":
        email = "nobody@example.org"
    elif who == "wrong-password":
        password += "x"
    else:
        db.get_one(Clinician, clinician_a.id).active = False
        db.commit()
    response = _login(client, email, password)
    assert response.status_code == 401
    assert response.json() == {"detail": "incorrect email or password"}
    assert response.headers["www-authenticate"] == "Bearer"
    assert "set-cookie" not in response.headers
    (row,) = audit_rows(db, "auth.login_failed")
    assert row.who == "anonymous"
    assert row.detail == {"email": email}


def test_login_timing_does_not_reveal_unknown_emails(
    client: TestClient, clinician_a: Account
) -> None:
    def best_of_three(email: str) -> float:
        times = []
        for _ in range(3):
            start = time.perf_counter()
            assert _login(client, email, "wrong password!").status_code == 401
            times.append(time.perf_counter() - start)
        return min(times)

    known, unknown = best_of_three(clinician_a.email), best_of_three("nobody@example.org")
    # Both verify one argon2 hash (~0.1 s); skipping it would make "unknown" ~100x faster.
    assert unknown > 0.5 * known


@pytest.mark.parametrize(
    "body",
    [
        {},
        {"email": "a@example.org"},
        {"email": 5, "password": "0123456789"},
        {"email": "a@example.org", "password": ["0123456789"]},
        {"email": "a@example.org", "password": "0123456789", "remember": True},
        {"email": "x" * 321, "password": "0123456789"},
        {"email": "a@example.org", "password": "p" * 1025},
    ],
)
def test_malformed_login_is_422(client: TestClient, db: Session, body: dict[str, Any]) -> None:
    response = client.post("/api/auth/login", json=body)
    assert response.status_code == 422
    assert response.json()["detail"][0]["msg"]
    assert audit_rows(db) == []


def test_logout_clears_the_cookie(client: TestClient, clinician_a: Account, db: Session) -> None:
    _login(client, clinician_a.email, clinician_a.password)
    assert client.get("/api/auth/me").status_code == 200
    # by the cookie, from the service's own page (its fetch sends the Origin)
    response = client.post("/api/auth/logout", headers={"Origin": "http://testserver"})
    assert response.status_code == 204
    cookie = response.headers["set-cookie"].lower()
    assert cookie.startswith(f"{COOKIE_NAME}=")
    assert "max-age=0" in cookie and "httponly" in cookie
    assert client.get("/api/auth/me").status_code == 401
    assert [r.who for r in audit_rows(db, "auth.logout")] == [clinician_a.who]
    # Logging out again, with nothing left, is fine too (from the service's own page).
    assert (
        client.post("/api/auth/logout", headers={"Origin": "http://testserver"}).status_code == 204
    )


# --- every clinician route refuses every bad credential --------------------------------------


def _clinician_routes(app: FastAPI) -> list[tuple[str, str]]:
    # Read from the OpenAPI document, so routes added later are covered without editing this.
    routes = []
    for path, operations in app.openapi()["paths"].items():
        for method in operations:
            key = (method.upper(), path)
            if path.startswith("/api/") and key not in PUBLIC_ROUTES:
                routes.append(key)
    return routes


def _bad_credentials(settings: Settings, db: Session, account: Account) -> dict[str, Any]:
    """Name -> headers (or cookies) that must not authenticate, with the 401 detail expected."""
    device_token, device_hash = new_device_token()
    owner = db.get_one(Clinician, account.id)
    subject = Subject(owner=owner, name="S", age=30, sex="male", mass_kg=70, height_cm=175)
    share_token, share_hash = new_share_token()
    db.add(
        ExerciseSession(
            subject=subject,
            owner=owner,
            exercise="cycling",
            protocol="hr-thesis",
            controller="adaptive-hinf",
            share_token_hash=share_hash,
        )
    )
    db.add(Device(owner_id=account.id, kind="ble", name="d", token_hash=device_hash))
    gone = Clinician(email="gone@example.org", password_hash=hash_password("0123456789"))
    disabled = Clinician(
        email="off@example.org", password_hash=hash_password("0123456789"), active=False
    )
    db.add_all([gone, disabled])
    db.commit()
    gone_headers = bearer(settings, gone.id)
    db.delete(gone)
    db.commit()
    other_key = Settings(data_dir=settings.data_dir, secret_key=secrets.token_urlsafe(36))
    return {
        "none": ({}, "not authenticated"),
        "garbage": ({"Authorization": "Bearer garbage"}, "invalid or expired token"),
        "basic": ({"Authorization": "Basic YTpi"}, "must be 'Bearer <token>'"),
        "empty-bearer": ({"Authorization": "Bearer "}, "must be 'Bearer <token>'"),
        "expired": (expired_headers(settings, account.id), "invalid or expired token"),
        "other-key": (bearer(other_key, account.id), "invalid or expired token"),
        "share-shaped": (
            {"Authorization": "Bearer cps_" + secrets.token_urlsafe(32)},
            "share token",
        ),
        "real-share": ({"Authorization": f"Bearer {share_token}"}, "share token"),
        "real-device": ({"Authorization": f"Bearer {device_token}"}, "device token"),
        "deleted-clinician": (gone_headers, "invalid or expired token"),
        "disabled-clinician": (bearer(settings, disabled.id), "disabled"),
        "huge": ({"Authorization": "Bearer " + "e" * 10_000}, "invalid or expired token"),
    }


def _snapshot(db: Session) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of the tables a clinician route may write, the audit log apart."""
    db.expire_all()
    tables = ("clinicians", "subjects", "devices", "sessions")
    return {
        t: [tuple(r) for r in db.execute(sa.text(f"SELECT * FROM {t} ORDER BY id"))] for t in tables
    }


def test_every_clinician_route_refuses_bad_credentials(
    client: TestClient, app: FastAPI, settings: Settings, db: Session, clinician_a: Account
) -> None:
    routes = _clinician_routes(app)
    assert len(routes) >= 13
    assert ("GET", "/api/subjects/{subject_id}") in routes
    assert ("POST", "/api/devices/{device_id}/token") in routes
    credentials = _bad_credentials(settings, db, clinician_a)
    before = _snapshot(db)
    failures = []
    for name, (headers, detail) in credentials.items():
        for method, path in routes:
            url = re.sub(r"\{[^}]+\}", "1", path)
            response = client.request(method, url, headers=headers, json={})
            ok = (
                response.status_code == 401
                and response.headers.get("www-authenticate") == "Bearer"
                and detail in response.json()["detail"]
            )
            if not ok:
                failures.append((name, method, path, response.status_code, response.text[:100]))
    assert failures == []
    assert _snapshot(db) == before


def test_cookie_with_a_bad_token_is_401(client: TestClient, settings: Settings) -> None:
    client.cookies.set(COOKIE_NAME, "cpd_" + secrets.token_urlsafe(32))
    response = client.get("/api/subjects")
    assert response.status_code == 401
    assert "device token" in response.json()["detail"]


# --- WebSocket helpers -----------------------------------------------------------------------


@pytest.fixture
def ws_probe(app: FastAPI) -> Callable[..., dict[str, Any]]:
    """A real WebSocket endpoint that reports what the helpers make of its handshake."""

    @app.websocket("/ws/test-probe")
    async def probe(websocket: WebSocket) -> None:
        await websocket.accept()
        settings = websocket.app.state.settings
        token = ws_token(websocket)
        with websocket.app.state.sessionmaker() as db:
            clinician = clinician_from_token(db, settings, token)
            es = session_from_share_token(db, token)
            device = device_from_token(db, token)
            await websocket.send_json(
                {
                    "origin_ok": check_ws_origin(websocket, settings),
                    "token": token,
                    "clinician": clinician.id if clinician else None,
                    "session": es.id if es else None,
                    "device": device.id if device else None,
                }
            )
        await websocket.close()

    def run(client: TestClient, query: str = "", **kwargs: Any) -> dict[str, Any]:
        with client.websocket_connect("/ws/test-probe" + query, **kwargs) as ws:
            result: dict[str, Any] = ws.receive_json()
        return result

    return run


def test_check_ws_origin(
    client: TestClient, settings: Settings, ws_probe: Callable[..., dict[str, Any]]
) -> None:
    allowed = settings.allowed_origins[0]
    assert ws_probe(client)["origin_ok"] is True  # no Origin: a non-browser client
    assert ws_probe(client, headers={"Origin": allowed})["origin_ok"] is True
    assert ws_probe(client, headers={"Origin": allowed.upper() + "/"})["origin_ok"] is True
    for origin in ("https://evil.example", "null", allowed + ".evil.example", ""):
        assert ws_probe(client, headers={"Origin": origin})["origin_ok"] is False, origin


def test_ws_token_and_the_lookups(
    client: TestClient,
    settings: Settings,
    db: Session,
    clinician_a: Account,
    ws_probe: Callable[..., dict[str, Any]],
) -> None:
    access = create_access_token(settings, clinician_a.id)
    got = ws_probe(client, f"?token={access}")
    assert got == {"origin_ok": True, "token": access, "clinician": clinician_a.id,
                   "session": None, "device": None}  # fmt: skip

    client.cookies.set(COOKIE_NAME, access)
    assert ws_probe(client)["clinician"] == clinician_a.id
    client.cookies.clear()
    assert ws_probe(client)["token"] is None

    share, share_hash = new_share_token()
    device_token, device_hash = new_device_token()
    owner = db.get_one(Clinician, clinician_a.id)
    subject = Subject(owner=owner, name="S", age=30, sex="male", mass_kg=70, height_cm=175)
    es = ExerciseSession(subject=subject, owner=owner, exercise="rowing", protocol="hr-thesis",
                         controller="pi", share_token_hash=share_hash)  # fmt: skip
    device = Device(owner_id=clinician_a.id, kind="websocket", name="phone", token_hash=device_hash)
    db.add_all([es, device])
    db.commit()
    got = ws_probe(client, f"?token={share}")
    assert (got["clinician"], got["session"], got["device"]) == (None, es.id, None)
    got = ws_probe(client, f"?token={device_token}")
    assert (got["clinician"], got["session"], got["device"]) == (None, None, device.id)
    # A token of the right shape but unknown, or of the wrong shape, finds nothing.
    for token in ("cps_" + secrets.token_urlsafe(32), "cpd_" + secrets.token_urlsafe(32), "x"):
        got = ws_probe(client, f"?token={token}")
        assert (got["clinician"], got["session"], got["device"]) == (None, None, None)
    assert ws_probe(client, "?token=" + "e" * 5000)["token"] is None


def test_clinician_from_token_refuses_disabled_and_expired(
    client: TestClient, settings: Settings, db: Session, clinician_a: Account
) -> None:
    token = create_access_token(settings, clinician_a.id)
    assert clinician_from_token(db, settings, token) is not None
    assert clinician_from_token(db, settings, None) is None
    assert clinician_from_token(db, settings, "") is None
    past = dt.datetime.now(dt.UTC) - dt.timedelta(days=1)
    assert clinician_from_token(db, settings, create_access_token(settings, 1, now=past)) is None
    db.get_one(Clinician, clinician_a.id).active = False
    db.commit()
    assert clinician_from_token(db, settings, token) is None


# --- audit -----------------------------------------------------------------------------------


def test_audit_adds_a_row_the_caller_commits(
    client: TestClient, db: Session, clinician_a: Account
) -> None:
    clinician = db.get_one(Clinician, clinician_a.id)
    audit(db, clinician, "session.read", "session", 7, {"why": "test"})
    audit(db, f"clinician:{clinician_a.id}", "session.stop", "session", "7")
    audit(db, "device:3", "ingest.open", "device", 3)
    db.rollback()
    assert audit_rows(db, "session.read") == []  # not committed by audit()
    audit(db, clinician, "session.read", "session", 7, {"why": "test"})
    audit(db, f"clinician:{clinician_a.id}", "session.stop", "session", "7")
    audit(db, "device:3", "ingest.open", "device", 3)
    db.commit()
    rows = [r for r in audit_rows(db) if r.action != "clinician.create"]
    assert [(r.who, r.clinician_id, r.action, r.object_id) for r in rows] == [
        (clinician_a.who, clinician_a.id, "session.read", "7"),
        (clinician_a.who, clinician_a.id, "session.stop", "7"),
        ("device:3", None, "ingest.open", "3"),
    ]
    assert rows[0].detail == {"why": "test"}
    assert rows[0].at.tzinfo is not None
    with pytest.raises(ValueError, match="who must have 1-320"):
        audit(db, "", "x", None, None)
    with pytest.raises(ValueError, match="action must have 1-64"):
        audit(db, "system", "a" * 65, None, None)


# --- accounts --------------------------------------------------------------------------------


def test_create_clinician_normalises_and_hashes(client: TestClient, db: Session) -> None:
    clinician = create_clinician(db, "  Dr.Jane@Example.ORG ", "a long password")
    assert clinician.email == "dr.jane@example.org"
    assert clinician.active
    assert clinician.password_hash.startswith("$argon2id$")
    assert "a long password" not in clinician.password_hash
    db.expire_all()
    assert db.get_one(Clinician, clinician.id).email == "dr.jane@example.org"
    (row,) = audit_rows(db, "clinician.create")
    assert (row.who, row.object_id) == ("system", str(clinician.id))


@pytest.mark.parametrize(
    ("email", "password", "message"),
    [
        ("not-an-email", "0123456789", "email must look like"),
        ("a@b", "0123456789", "email must look like"),
        ("a b@example.org", "0123456789", "email must look like"),
        ("a@@example.org", "0123456789", "email must look like"),
        ("@example.org", "0123456789", "email must look like"),
        ("a@example.", "0123456789", "email must look like"),
        ("x" * 310 + "@example.org", "0123456789", "email must look like"),
        ("a@example.org", "short", "password must have 10-1024 characters, got 5"),
        ("a@example.org", "p" * 1025, "password must have 10-1024"),
        ("a@example.org", None, "must be strings"),
    ],
)
def test_create_clinician_validates(
    client: TestClient, db: Session, email: str, password: Any, message: str
) -> None:
    with pytest.raises(AccountError, match=message):
        create_clinician(db, email, password)
    assert db.scalar(sa.select(sa.func.count()).select_from(Clinician)) == 0


def test_create_clinician_refuses_a_duplicate_email(client: TestClient, db: Session) -> None:
    create_clinician(db, "dup@example.org", "0123456789")
    with pytest.raises(AccountError, match="already exists"):
        create_clinician(db, "DUP@example.org", "9876543210")
    assert isinstance(AccountError("x"), ValueError)
    assert db.scalar(sa.select(sa.func.count()).select_from(Clinician)) == 1


def test_authenticate(client: TestClient, db: Session) -> None:
    created = create_clinician(db, "auth@example.org", "0123456789")
    assert authenticate(db, "AUTH@example.org", "0123456789") is created
    assert authenticate(db, "auth@example.org", "0123456788") is None
    assert authenticate(db, "other@example.org", "0123456789") is None
    assert authenticate(db, "auth@example.org", None) is None  # type: ignore[arg-type]
    assert authenticate(db, "x" * 5000, "0123456789") is None


def test_authenticate_upgrades_an_outdated_hash(client: TestClient, db: Session) -> None:
    from argon2 import PasswordHasher

    weak = PasswordHasher(time_cost=1, memory_cost=8192, parallelism=1).hash("0123456789")
    clinician = Clinician(email="old@example.org", password_hash=weak)
    db.add(clinician)
    db.commit()
    assert authenticate(db, "old@example.org", "0123456789") is clinician
    assert clinician.password_hash != weak
    db.commit()
    db.expire_all()
    assert authenticate(db, "old@example.org", "0123456789") is not None
    assert "m=65536" in db.get_one(Clinician, clinician.id).password_hash
