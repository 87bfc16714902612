"""Tests of /api/devices (api/routes/devices.py): CRUD, tokens, ownership, validation, audit."""

from __future__ import annotations

import json
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.app import MAX_BODY_BYTES
from cardiopace.api.schemas import MAX_CONFIG_BYTES
from cardiopace.api.security import DEVICE_TOKEN_PREFIX, hash_token
from cardiopace.devices.base import DeviceKind
from cardiopace.services.auth import device_from_token
from cardiopace.store.models import Device, ExerciseSession
from tests.api.conftest import SUBJECT_BODY, Account, audit_rows

DEVICE_BODY: dict[str, Any] = {
    "kind": "serial-line",
    "name": "Gateway 1",
    "config": {"port": "/dev/ttyUSB0", "baudrate": 115200},
}


def _devices(db: Session) -> list[tuple[Any, ...]]:
    db.expire_all()
    return [tuple(r) for r in db.execute(sa.text("SELECT * FROM devices ORDER BY id"))]


def _create(client: TestClient, account: Account, **change: Any) -> dict[str, Any]:
    response = client.post("/api/devices", json={**DEVICE_BODY, **change}, headers=account.headers)
    assert response.status_code == 201, response.text
    body: dict[str, Any] = response.json()
    return body


# --- create, read, list ----------------------------------------------------------------------


def test_create_device_shows_its_token_once(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    created = _create(client, clinician_a)
    token = created["token"]
    assert token.startswith(DEVICE_TOKEN_PREFIX)
    assert created["kind"] == "serial-line" and created["name"] == "Gateway 1"
    assert created["config"] == DEVICE_BODY["config"]
    assert created["has_token"] is True
    assert "token_hash" not in created
    stored = db.get_one(Device, created["id"])
    assert stored.owner_id == clinician_a.id
    assert stored.token_hash == hash_token(token) != token
    assert device_from_token(db, token) is not None
    read = client.get(f"/api/devices/{created['id']}", headers=clinician_a.headers).json()
    assert "token" not in read and "token_hash" not in read
    assert read == {k: v for k, v in created.items() if k != "token"}
    (row,) = audit_rows(db, "device.create")
    assert (row.who, row.object_id, row.detail) == (
        clinician_a.who,
        str(created["id"]),
        {"kind": "serial-line"},
    )
    assert token not in json.dumps([r.detail for r in audit_rows(db)])


@pytest.mark.parametrize("kind", [k.value for k in DeviceKind])
def test_every_device_kind_can_be_registered(
    client: TestClient, clinician_a: Account, kind: str
) -> None:
    assert _create(client, clinician_a, kind=kind, config={})["kind"] == kind


def test_config_defaults_to_empty(client: TestClient, clinician_a: Account) -> None:
    body = {"kind": "simulated", "name": "Sim"}
    response = client.post("/api/devices", json=body, headers=clinician_a.headers)
    assert response.status_code == 201
    assert response.json()["config"] == {}


def test_list_shows_only_own_devices(
    client: TestClient, clinician_a: Account, clinician_b: Account
) -> None:
    a1, a2 = _create(client, clinician_a), _create(client, clinician_a, name="Gateway 2")
    b1 = _create(client, clinician_b)
    listed_a = client.get("/api/devices", headers=clinician_a.headers).json()
    listed_b = client.get("/api/devices", headers=clinician_b.headers).json()
    assert [d["id"] for d in listed_a] == [a1["id"], a2["id"]]
    assert [d["id"] for d in listed_b] == [b1["id"]]
    assert all("token" not in d and "token_hash" not in d for d in listed_a)
    page = client.get("/api/devices?offset=1&limit=5", headers=clinician_a.headers).json()
    assert [d["id"] for d in page] == [a2["id"]]


# --- update, rotate, delete ------------------------------------------------------------------


def test_patch_device(client: TestClient, clinician_a: Account, db: Session) -> None:
    created = _create(client, clinician_a)
    url = f"/api/devices/{created['id']}"
    response = client.patch(
        url,
        json={"name": " Gateway A ", "config": {"port": "/dev/ttyACM0"}},
        headers=clinician_a.headers,
    )
    assert response.status_code == 200
    out = response.json()
    assert out["name"] == "Gateway A"
    assert out["config"] == {"port": "/dev/ttyACM0"}  # replaced, not merged
    assert out["kind"] == "serial-line"
    changed_kind = client.patch(url, json={"kind": "serial-csafe"}, headers=clinician_a.headers)
    assert changed_kind.json()["kind"] == "serial-csafe"
    assert db.get_one(Device, created["id"]).kind == "serial-csafe"
    assert [r.detail for r in audit_rows(db, "device.update")] == [
        {"fields": ["config", "name"]},
        {"fields": ["kind"]},
    ]
    # The token survives an update.
    assert device_from_token(db, created["token"]) is not None


def test_rotate_token_invalidates_the_old_one(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    created = _create(client, clinician_a)
    response = client.post(f"/api/devices/{created['id']}/token", headers=clinician_a.headers)
    assert response.status_code == 200
    new_token = response.json()["token"]
    assert new_token.startswith(DEVICE_TOKEN_PREFIX) and new_token != created["token"]
    db.expire_all()
    assert device_from_token(db, created["token"]) is None
    found = device_from_token(db, new_token)
    assert found is not None and found.id == created["id"]
    (row,) = audit_rows(db, "device.token_rotate")
    assert (row.who, row.object_id) == (clinician_a.who, str(created["id"]))


def test_delete_device_keeps_its_sessions(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    created = _create(client, clinician_a)
    subject = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers).json()
    es = ExerciseSession(
        subject_id=subject["id"],
        owner_id=clinician_a.id,
        device_id=created["id"],
        exercise="cycling",
        protocol="hr-thesis",
        controller="adaptive-hinf",
    )
    db.add(es)
    db.commit()
    response = client.delete(f"/api/devices/{created['id']}", headers=clinician_a.headers)
    assert response.status_code == 204
    assert (
        client.get(f"/api/devices/{created['id']}", headers=clinician_a.headers).status_code == 404
    )
    db.expire_all()
    assert db.get_one(ExerciseSession, es.id).device_id is None
    assert device_from_token(db, created["token"]) is None
    (row,) = audit_rows(db, "device.delete")
    assert row.who == clinician_a.who


# --- ownership -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "suffix", "body"),
    [
        ("GET", "", None),
        ("PATCH", "", {"name": "mine now"}),
        ("DELETE", "", None),
        ("POST", "/token", None),
    ],
)
def test_another_clinicians_device_is_404_like_a_missing_one(
    client: TestClient,
    clinician_a: Account,
    clinician_b: Account,
    db: Session,
    method: str,
    suffix: str,
    body: dict[str, Any] | None,
) -> None:
    created = _create(client, clinician_a)
    before = _devices(db)
    theirs = client.request(
        method, f"/api/devices/{created['id']}{suffix}", json=body, headers=clinician_b.headers
    )
    missing = client.request(
        method, f"/api/devices/{created['id'] + 99}{suffix}", json=body, headers=clinician_b.headers
    )
    assert theirs.status_code == missing.status_code == 404
    assert theirs.json() == missing.json() == {"detail": "device not found"}
    assert _devices(db) == before
    assert [r for r in audit_rows(db) if r.clinician_id == clinician_b.id] == []


def test_a_device_token_cannot_manage_devices(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    created = _create(client, clinician_a)
    headers = {"Authorization": f"Bearer {created['token']}"}
    before = _devices(db)
    for method, url in [
        ("GET", "/api/devices"),
        ("POST", f"/api/devices/{created['id']}/token"),
        ("DELETE", f"/api/devices/{created['id']}"),
    ]:
        response = client.request(method, url, headers=headers)
        assert response.status_code == 401
        assert "device token" in response.json()["detail"]
    assert _devices(db) == before


# --- malformed input changes nothing ---------------------------------------------------------

_BAD_DEVICE = [
    ({"kind": "bluetooth"}, "Input should be 'simulated'"),
    ({"kind": 3}, "kind"),
    ({"kind": None}, "kind"),
    ({"name": ""}, "at least 1 character"),
    ({"name": "x" * 201}, "at most 200 characters"),
    ({"name": 7}, "name"),
    ({"config": []}, "config: Input should be a valid dictionary"),
    ({"config": "port=/dev/ttyUSB0"}, "config"),
    ({"config": {"blob": "x" * MAX_CONFIG_BYTES}}, f"at most {MAX_CONFIG_BYTES} bytes"),
    ({"config": {"a": [[[[[[[[[1]]]]]]]]]}}, "at most 8 levels deep"),
    ({"token_hash": "0" * 64}, "Extra inputs are not permitted"),
    ({"owner_id": 2}, "Extra inputs are not permitted"),
    ({"token": "cpd_mine"}, "Extra inputs are not permitted"),
]


def _why_not(response: Any, status: int, reason: str) -> str | None:
    if response.status_code != status:
        return f"status {response.status_code}: {response.text[:200]}"
    detail = response.json()["detail"]
    text = detail if isinstance(detail, str) else " | ".join(e["msg"] for e in detail)
    return None if reason in text else f"{reason!r} not in {text[:200]!r}"


def test_malformed_create_is_422_and_changes_nothing(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    failures = {}
    for change, reason in _BAD_DEVICE:
        response = client.post(
            "/api/devices", json={**DEVICE_BODY, **change}, headers=clinician_a.headers
        )
        if (why := _why_not(response, 422, reason)) is not None:
            failures[json.dumps(change)[:60]] = why
    missing = client.post("/api/devices", json={"name": "x"}, headers=clinician_a.headers)
    if (why := _why_not(missing, 422, "kind: Field required")) is not None:
        failures["no kind"] = why
    assert failures == {}
    assert _devices(db) == []
    assert audit_rows(db, "device.create") == []


def test_malformed_patch_is_422_and_changes_nothing(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    created = _create(client, clinician_a)
    before = _devices(db)
    failures = {}
    cases = [
        *_BAD_DEVICE[:2],
        *_BAD_DEVICE[3:],
        ({"kind": None}, "kind cannot be null"),
        ({"name": None, "config": None}, "config, name cannot be null"),
    ]
    for change, reason in cases:
        url = f"/api/devices/{created['id']}"
        response = client.patch(url, json=change, headers=clinician_a.headers)
        if (why := _why_not(response, 422, reason)) is not None:
            failures[json.dumps(change)[:60]] = why
    assert failures == {}
    assert _devices(db) == before
    assert audit_rows(db, "device.update") == []


def test_config_with_non_finite_numbers_is_422(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    for value in ("NaN", "Infinity", "-Infinity", "1e400"):
        body = f'{{"kind": "ble", "name": "HR belt", "config": {{"gain": {value}}}}}'
        response = client.post("/api/devices", content=body, headers=headers)
        assert _why_not(response, 422, "only finite numbers") is None, value
    assert _devices(db) == []


def test_config_just_under_the_limit_is_accepted(client: TestClient, clinician_a: Account) -> None:
    overhead = len(json.dumps({"blob": ""}, separators=(",", ":")))
    config = {"blob": "é" * ((MAX_CONFIG_BYTES - overhead) // 2)}  # 2 bytes each in UTF-8
    created = _create(client, clinician_a, config=config)
    assert created["config"] == config
    config["blob"] += "é"
    response = client.post(
        "/api/devices", json={**DEVICE_BODY, "config": config}, headers=clinician_a.headers
    )
    assert response.status_code == 422


@pytest.mark.parametrize(
    ("body", "status"),
    [
        (b'{"kind": "ble",', 400),
        (b"[]", 422),
        (json.dumps({**DEVICE_BODY, "name": "x" * (2 * MAX_BODY_BYTES)}).encode(), 413),
        (b"[" * 50_000, 400),
    ],
)
def test_malformed_bodies_are_4xx_and_change_nothing(
    client: TestClient, clinician_a: Account, db: Session, body: bytes, status: int
) -> None:
    created = _create(client, clinician_a)
    before = _devices(db)
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    for method, url in [
        ("POST", "/api/devices"),
        ("PATCH", f"/api/devices/{created['id']}"),
    ]:
        response = client.request(method, url, content=body, headers=headers)
        assert response.status_code == status, (method, response.text[:200])
        assert response.json()["detail"]
    assert _devices(db) == before


def test_rotate_refuses_a_huge_body(client: TestClient, clinician_a: Account, db: Session) -> None:
    created = _create(client, clinician_a)
    before = _devices(db)
    url = f"/api/devices/{created['id']}/token"
    response = client.post(url, content=b"x" * (2 * MAX_BODY_BYTES), headers=clinician_a.headers)
    assert response.status_code == 413
    assert _devices(db) == before
