"""Tests of api/security.py (hashes, tokens) and of the app's protective layers (api/app.py).

The second half covers what :func:`cardiopace.api.app.create_app` wraps around every route:
security headers, CORS, the 1 MiB body limit, the JSON error handlers, and the lifespan with
its hooks.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import json
import secrets
import sqlite3
from pathlib import Path
from typing import Any

import jwt
import pytest
import sqlalchemy as sa
from argon2 import PasswordHasher
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from cardiopace.api.app import MAX_BODY_BYTES, create_app
from cardiopace.api.security import (
    ACCESS_TOKEN_TTL,
    DEVICE_TOKEN_PREFIX,
    MAX_TOKEN_LENGTH,
    SHARE_TOKEN_PREFIX,
    TokenError,
    create_access_token,
    decode_access_token,
    hash_password,
    hash_token,
    needs_rehash,
    new_device_token,
    new_share_token,
    new_token,
    token_kind,
    verify_password,
)
from cardiopace.settings import Settings
from cardiopace.store.models import Subject
from tests.api.conftest import SUBJECT_BODY, Account


@pytest.fixture
def key_settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path, secret_key=secrets.token_urlsafe(36))


# --- passwords -------------------------------------------------------------------------------


def test_hash_password_verifies_only_the_same_password() -> None:
    stored = hash_password("correct horse battery")
    assert stored.startswith("$argon2id$")
    assert verify_password("correct horse battery", stored)
    assert not verify_password("correct horse batterY", stored)
    assert not verify_password("", stored)
    # Salted: the same password never hashes the same twice.
    assert hash_password("correct horse battery") != stored


@pytest.mark.parametrize(
    "bad_hash",
    ["", "plain", "$argon2id$v=19$m=65536,t=3,p=4$xx", "$2b$12$" + "a" * 53, "\x00", "$argon2id$"],
)
def test_verify_password_is_false_on_a_malformed_hash(bad_hash: str) -> None:
    assert verify_password("whatever-password", bad_hash) is False


def test_verify_password_is_false_on_non_strings() -> None:
    stored = hash_password("0123456789")
    assert verify_password(None, stored) is False  # type: ignore[arg-type]
    assert verify_password("0123456789", None) is False  # type: ignore[arg-type]


def test_hash_password_refuses_non_strings() -> None:
    with pytest.raises(TypeError, match="password must be a str"):
        hash_password(b"bytes")  # type: ignore[arg-type]


def test_needs_rehash() -> None:
    assert not needs_rehash(hash_password("0123456789"))
    weak = PasswordHasher(time_cost=1, memory_cost=8192, parallelism=1).hash("0123456789")
    assert verify_password("0123456789", weak)
    assert needs_rehash(weak)
    assert needs_rehash("not a hash")


# --- access tokens ---------------------------------------------------------------------------


def test_access_token_round_trip(key_settings: Settings) -> None:
    token = create_access_token(key_settings, 42)
    assert decode_access_token(key_settings, token) == 42
    claims = jwt.decode(
        token, key_settings.get_secret_key().get_secret_value(), algorithms=["HS256"]
    )
    assert claims["sub"] == "42"
    assert claims["typ"] == "access"
    assert claims["exp"] - claims["iat"] == int(ACCESS_TOKEN_TTL.total_seconds()) == 12 * 3600
    assert token_kind(token) == "access"


def test_expired_access_token_is_refused(key_settings: Settings) -> None:
    past = dt.datetime.now(dt.UTC) - ACCESS_TOKEN_TTL - dt.timedelta(seconds=5)
    token = create_access_token(key_settings, 1, now=past)
    with pytest.raises(TokenError, match="expired"):
        decode_access_token(key_settings, token)
    # One second of lifetime left still works.
    fresh = create_access_token(key_settings, 1, now=past + dt.timedelta(seconds=6))
    assert decode_access_token(key_settings, fresh) == 1


def _b64(data: dict[str, Any]) -> str:
    return base64.urlsafe_b64encode(json.dumps(data).encode()).rstrip(b"=").decode()


def test_tampered_access_token_is_refused(key_settings: Settings) -> None:
    token = create_access_token(key_settings, 1)
    header, payload, signature = token.split(".")
    claims = json.loads(base64.urlsafe_b64decode(payload + "=" * (-len(payload) % 4)))
    forged = ".".join([header, _b64({**claims, "sub": "2"}), signature])
    with pytest.raises(TokenError, match="invalid"):
        decode_access_token(key_settings, forged)
    flipped = signature[:-2] + ("A" if signature[-2] != "A" else "B") + signature[-1]
    with pytest.raises(TokenError, match="invalid"):
        decode_access_token(key_settings, ".".join([header, payload, flipped]))


def test_access_token_of_another_key_is_refused(key_settings: Settings, tmp_path: Path) -> None:
    other = Settings(data_dir=tmp_path, secret_key=secrets.token_urlsafe(36))
    with pytest.raises(TokenError, match="invalid"):
        decode_access_token(key_settings, create_access_token(other, 1))


def _signed(settings: Settings, claims: dict[str, Any], algorithm: str = "HS256") -> str:
    return jwt.encode(claims, settings.get_secret_key().get_secret_value(), algorithm=algorithm)


def test_access_token_with_the_wrong_typ_or_claims_is_refused(key_settings: Settings) -> None:
    now = int(dt.datetime.now(dt.UTC).timestamp())
    good = {"sub": "1", "typ": "access", "iat": now, "exp": now + 60}
    assert decode_access_token(key_settings, _signed(key_settings, good)) == 1
    with pytest.raises(TokenError, match="typ"):
        decode_access_token(key_settings, _signed(key_settings, {**good, "typ": "refresh"}))
    for missing in ("sub", "typ", "iat", "exp"):
        claims = {k: v for k, v in good.items() if k != missing}
        with pytest.raises(TokenError, match=missing):
            decode_access_token(key_settings, _signed(key_settings, claims))
    for sub in ("0", "-1", "abc", "1.5", "9" * 30, "١"):
        with pytest.raises(TokenError, match="sub"):
            decode_access_token(key_settings, _signed(key_settings, {**good, "sub": sub}))


def test_access_token_with_another_algorithm_is_refused(key_settings: Settings) -> None:
    now = int(dt.datetime.now(dt.UTC).timestamp())
    claims = {"sub": "1", "typ": "access", "iat": now, "exp": now + 60}
    with pytest.raises(TokenError, match="invalid"):
        decode_access_token(key_settings, _signed(key_settings, claims, "HS384"))
    unsigned = ".".join([_b64({"alg": "none", "typ": "JWT"}), _b64(claims), ""])
    with pytest.raises(TokenError, match="invalid"):
        decode_access_token(key_settings, unsigned)


@pytest.mark.parametrize("token", ["", "garbage", "a.b.c", "x" * (MAX_TOKEN_LENGTH + 1)])
def test_garbage_access_tokens_are_refused(key_settings: Settings, token: str) -> None:
    with pytest.raises(TokenError):
        decode_access_token(key_settings, token)


def test_share_and_device_tokens_are_not_access_tokens(key_settings: Settings) -> None:
    for token in (new_share_token()[0], new_device_token()[0]):
        with pytest.raises(TokenError, match="not an access token"):
            decode_access_token(key_settings, token)


def test_create_access_token_validates_its_arguments(key_settings: Settings) -> None:
    with pytest.raises(ValueError, match="clinician_id must be an int >= 1"):
        create_access_token(key_settings, 0)
    with pytest.raises(ValueError, match="clinician_id"):
        create_access_token(key_settings, True)
    with pytest.raises(ValueError, match="ttl must be positive"):
        create_access_token(key_settings, 1, ttl=dt.timedelta(0))
    with pytest.raises(ValueError, match="now must be timezone-aware"):
        create_access_token(key_settings, 1, now=dt.datetime(2026, 1, 1))


# --- opaque tokens ---------------------------------------------------------------------------


def test_new_token_is_random_with_its_sha256() -> None:
    token, digest = new_token()
    assert len(token) == 43  # token_urlsafe(32)
    assert digest == hashlib.sha256(token.encode()).hexdigest() == hash_token(token)
    assert new_token()[0] != token


def test_share_and_device_tokens_carry_their_prefix() -> None:
    share, share_hash = new_share_token()
    device, device_hash = new_device_token()
    assert share.startswith(SHARE_TOKEN_PREFIX) and len(share) == 4 + 43
    assert device.startswith(DEVICE_TOKEN_PREFIX) and len(device) == 4 + 43
    assert share_hash == hash_token(share) and device_hash == hash_token(device)
    assert (token_kind(share), token_kind(device)) == ("share", "device")
    assert len(share_hash) == 64 and int(share_hash, 16) >= 0


# --- the app's protective layers -------------------------------------------------------------


def test_security_headers_on_every_response(client: TestClient) -> None:
    for response in (
        client.get("/api/auth/me"),  # 401
        client.get("/openapi.json"),  # 200 JSON
        client.get("/no/such/page"),  # 404
        client.post("/api/subjects", content=b"x" * (MAX_BODY_BYTES + 1)),  # 413
    ):
        assert response.headers["x-content-type-options"] == "nosniff"
        assert response.headers["referrer-policy"] == "no-referrer"
        assert response.headers["x-frame-options"] == "DENY"
    assert client.get("/api/auth/me").headers["cache-control"] == "no-store"
    assert "cache-control" not in client.get("/openapi.json").headers


def test_openapi_documents_the_routes(client: TestClient) -> None:
    # no Swagger UI: FastAPI's loads its script from a CDN
    assert client.get("/docs").status_code == 404
    spec = client.get("/openapi.json").json()
    for path in ("/api/auth/login", "/api/subjects", "/api/subjects/{subject_id}", "/api/devices"):
        assert path in spec["paths"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


def test_cors_allows_only_the_configured_origins(client: TestClient, settings: Settings) -> None:
    allowed = settings.allowed_origins[0]
    preflight = {"Access-Control-Request-Method": "POST"}
    ok = client.options("/api/subjects", headers={"Origin": allowed, **preflight})
    assert ok.status_code == 200
    assert ok.headers["access-control-allow-origin"] == allowed
    assert ok.headers["access-control-allow-credentials"] == "true"
    evil = client.options("/api/subjects", headers={"Origin": "https://evil.example", **preflight})
    assert evil.status_code == 400
    assert "access-control-allow-origin" not in evil.headers
    simple = client.get("/api/auth/me", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in simple.headers


def _subject_count(db: Session) -> int:
    return int(db.scalar(sa.select(sa.func.count()).select_from(Subject)) or 0)


def test_body_over_the_limit_by_content_length_is_413(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    body = json.dumps({**SUBJECT_BODY, "name": "x" * (2 * MAX_BODY_BYTES)})
    response = client.post("/api/subjects", content=body, headers=clinician_a.headers)
    assert response.status_code == 413
    assert response.json()["detail"] == (
        f"request body is larger than the limit of {MAX_BODY_BYTES} bytes"
    )
    assert _subject_count(db) == 0


def test_streamed_body_over_the_limit_is_413(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    chunk = b" " * 65536

    def chunks() -> Any:
        yield b'{"name": "'
        for _ in range(2 * MAX_BODY_BYTES // len(chunk)):
            yield chunk

    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    response = client.post("/api/subjects", content=chunks(), headers=headers)
    assert "content-length" not in response.request.headers
    assert response.status_code == 413
    assert "larger than the limit" in response.json()["detail"]
    assert _subject_count(db) == 0


def test_body_just_under_the_limit_reaches_validation(
    client: TestClient, clinician_a: Account
) -> None:
    body = json.dumps({**SUBJECT_BODY, "name": "x" * (MAX_BODY_BYTES - 200)})
    assert len(body) <= MAX_BODY_BYTES
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    response = client.post("/api/subjects", content=body, headers=headers)
    assert response.status_code == 422
    assert "at most 200 characters" in response.json()["detail"][0]["msg"]


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b"{bad", "not valid JSON"),
        (b'{"name": "x",}', "not valid JSON"),
        (b"", "Field required"),
        (b"\xff\xfe", "not valid JSON"),
        (b'{"age": ' + b"1" * 5000 + b"}", "not usable JSON"),
        (b"[" * 100_000, "not usable JSON: nested too deeply"),
    ],
)
def test_malformed_json_is_a_clear_4xx(
    client: TestClient, clinician_a: Account, db: Session, body: bytes, reason: str
) -> None:
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    response = client.post("/api/subjects", content=body, headers=headers)
    assert 400 <= response.status_code < 500
    assert reason in json.dumps(response.json())
    assert _subject_count(db) == 0


def test_a_body_not_sent_as_json_is_415(client: TestClient, clinician_a: Account) -> None:
    body = json.dumps(SUBJECT_BODY)
    for content_type in (None, "text/plain", "application/x-www-form-urlencoded"):
        headers = dict(clinician_a.headers)
        if content_type:
            headers["Content-Type"] = content_type
        response = client.post("/api/subjects", content=body, headers=headers)
        assert response.status_code == 415, content_type
        assert "Content-Type: application/json" in response.json()["detail"]


def test_validation_errors_do_not_echo_the_input(client: TestClient) -> None:
    secret = "my-secret-password-" + secrets.token_hex(8)
    response = client.post("/api/auth/login", json={"email": "a@b.org", "password": secret, "x": 1})
    assert response.status_code == 422
    assert secret not in response.text
    assert response.json()["detail"][0]["msg"] == "x: Extra inputs are not permitted"


def test_lifespan_runs_hooks_around_a_ready_database(settings: Settings) -> None:
    app = create_app(settings)
    events: list[str] = []

    async def start(a: FastAPI) -> None:
        with a.state.sessionmaker() as session:
            session.execute(sa.text("SELECT count(*) FROM clinicians"))
        events.append("start")

    async def stop_1(a: FastAPI) -> None:
        events.append("stop-1")
        raise RuntimeError("a failing shutdown hook must not stop the others")

    async def stop_2(a: FastAPI) -> None:
        events.append("stop-2")

    app.state.startup_hooks.append(start)
    app.state.shutdown_hooks.extend([stop_2, stop_1])
    with TestClient(app):
        assert events == ["start"]
        assert app.state.settings is settings
    assert events == ["start", "stop-1", "stop-2"]
    assert (settings.data_dir / "cardiopace.db").is_file()
    # Disposed: the pool has no checked-out connection left.
    assert app.state.engine.pool.checkedout() == 0


def test_a_failing_startup_hook_aborts_the_start(settings: Settings) -> None:
    app = create_app(settings)
    stopped: list[bool] = []

    async def broken(a: FastAPI) -> None:
        raise RuntimeError("runtime cannot start")

    async def stop(a: FastAPI) -> None:
        stopped.append(True)

    app.state.startup_hooks.append(broken)
    app.state.shutdown_hooks.append(stop)
    with pytest.raises(RuntimeError, match="runtime cannot start"), TestClient(app):
        pass
    assert stopped == [True]


def test_create_app_reads_the_environment_by_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, secret_key: str
) -> None:
    from cardiopace.settings import get_settings

    monkeypatch.setenv("CARDIOPACE_DATA_DIR", str(tmp_path / "env-data"))
    monkeypatch.setenv("CARDIOPACE_SECRET_KEY", secret_key)
    get_settings.cache_clear()
    try:
        app = create_app()
        with TestClient(app) as c:
            assert c.get("/api/auth/me").status_code == 401
        assert (tmp_path / "env-data" / "cardiopace.db").is_file()
    finally:
        get_settings.cache_clear()


def test_a_read_while_a_writer_holds_the_database_is_503_not_500(
    client: TestClient, settings: Settings, clinician_a: Account, subject_a: int
) -> None:
    # a read of health data is audited, a write: with another writer holding SQLite's lock
    # past the busy timeout (5 s) it failed as a 500 ("database is locked")
    url = f"/api/subjects/{subject_a}"
    holder = sqlite3.connect(settings.data_dir / "cardiopace.db", isolation_level=None)
    try:
        holder.execute("BEGIN IMMEDIATE")  # the write lock; WAL readers go on
        r = client.get(url, headers=clinician_a.headers)
        assert r.status_code == 503, r.text
        assert r.headers["retry-after"] == "1"
        assert "busy" in r.json()["detail"]
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert client.get(url, headers=clinician_a.headers).status_code == 200


def test_a_socket_handshake_while_a_writer_holds_the_database_closes_with_1013(
    client: TestClient, settings: Settings, clinician_a: Account, subject_a: int
) -> None:
    # the live socket's handshake audits the read: its busy database was a 500
    body = {
        "subject_id": subject_a,
        "exercise": "cycling",
        "device": {"kind": "simulated", "subject": "S1"},
    }
    sid = client.post("/api/sessions", json=body, headers=clinician_a.headers).json()["id"]
    token = clinician_a.headers["Authorization"].split()[1]
    holder = sqlite3.connect(settings.data_dir / "cardiopace.db", isolation_level=None)
    try:
        holder.execute("BEGIN IMMEDIATE")
        url = f"/ws/sessions/{sid}/live?token={token}"
        with pytest.raises(WebSocketDisconnect) as info, client.websocket_connect(url) as ws:
            ws.receive_text()
        assert info.value.code == 1013
    finally:
        holder.execute("ROLLBACK")
        holder.close()
