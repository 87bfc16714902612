"""Tests of /api/subjects (api/routes/subjects.py): CRUD, ownership, validation, audit."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.app import MAX_BODY_BYTES
from cardiopace.science.physiology import AGE_RANGE, HEIGHT_RANGE, MASS_RANGE
from cardiopace.settings import Settings
from cardiopace.store.models import ExerciseSession, Subject
from tests.api.conftest import SUBJECT_BODY, Account, audit_rows, expired_headers


def _subjects(db: Session) -> list[tuple[Any, ...]]:
    db.expire_all()
    return [tuple(r) for r in db.execute(sa.text("SELECT * FROM subjects ORDER BY id"))]


def _add_session(db: Session, subject_id: int, owner_id: int, **kwargs: Any) -> ExerciseSession:
    es = ExerciseSession(
        subject_id=subject_id,
        owner_id=owner_id,
        exercise=kwargs.pop("exercise", "walking"),
        protocol="hr-thesis",
        controller="adaptive-hinf",
        **kwargs,
    )
    db.add(es)
    db.commit()
    return es


# --- create and read -------------------------------------------------------------------------


def test_create_subject(client: TestClient, clinician_a: Account, db: Session) -> None:
    body = {**SUBJECT_BODY, "name": "  Ada  ", "hr_rest": 61.5, "resp_rest": 14}
    response = client.post("/api/subjects", json=body, headers=clinician_a.headers)
    assert response.status_code == 201
    out = response.json()
    assert out["name"] == "Ada"
    assert out["hr_rest"] == 61.5 and out["resp_rest"] == 14.0
    assert out["vo2max"] is None and out["vo2rest"] is None
    assert out["created_at"].endswith("Z") or "+00:00" in out["created_at"]
    stored = db.get_one(Subject, out["id"])
    assert (stored.owner_id, stored.age, stored.sex, stored.mass_kg) == (
        clinician_a.id,
        SUBJECT_BODY["age"],
        SUBJECT_BODY["sex"],
        SUBJECT_BODY["mass_kg"],
    )
    (row,) = audit_rows(db, "subject.create")
    assert (row.who, row.object_type, row.object_id) == (clinician_a.who, "subject", str(out["id"]))
    assert "Ada" not in json.dumps(row.detail)


def test_measured_vo2_is_stored_and_can_be_cleared(
    client: TestClient, clinician_a: Account
) -> None:
    out = client.post(
        "/api/subjects",
        json={**SUBJECT_BODY, "vo2max": 48.5, "vo2rest": 3.6},
        headers=clinician_a.headers,
    ).json()
    assert (out["vo2max"], out["vo2rest"]) == (48.5, 3.6)
    patched = client.patch(
        f"/api/subjects/{out['id']}", json={"vo2max": None}, headers=clinician_a.headers
    ).json()
    assert (patched["vo2max"], patched["vo2rest"]) == (None, 3.6)


def test_read_subject_is_audited(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    response = client.get(f"/api/subjects/{subject_a}", headers=clinician_a.headers)
    assert response.status_code == 200
    assert response.json()["id"] == subject_a
    assert response.json()["name"] == SUBJECT_BODY["name"]
    client.get(f"/api/subjects/{subject_a}", headers=clinician_a.headers)
    rows = audit_rows(db, "subject.read")
    assert [(r.who, r.clinician_id, r.object_id) for r in rows] == [
        (clinician_a.who, clinician_a.id, str(subject_a))
    ] * 2


def test_list_shows_only_own_subjects_and_is_audited(
    client: TestClient, clinician_a: Account, clinician_b: Account, subject_a: int, db: Session
) -> None:
    b_subject = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_b.headers)
    assert b_subject.status_code == 201
    listed_a = client.get("/api/subjects", headers=clinician_a.headers).json()
    listed_b = client.get("/api/subjects", headers=clinician_b.headers).json()
    assert [s["id"] for s in listed_a] == [subject_a]
    assert [s["id"] for s in listed_b] == [b_subject.json()["id"]]
    rows = audit_rows(db, "subject.list")
    assert [(r.who, r.detail) for r in rows] == [
        (clinician_a.who, {"ids": [subject_a]}),
        (clinician_b.who, {"ids": [b_subject.json()["id"]]}),
    ]


def test_list_pages(client: TestClient, clinician_a: Account) -> None:
    ids = [
        client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers).json()["id"]
        for _ in range(3)
    ]
    page = client.get("/api/subjects?offset=1&limit=1", headers=clinician_a.headers).json()
    assert [s["id"] for s in page] == ids[1:2]
    for query in ("limit=0", "limit=1001", "offset=-1", "offset=1e3", "limit=abc"):
        response = client.get(f"/api/subjects?{query}", headers=clinician_a.headers)
        assert response.status_code == 422, query


# --- another clinician's subject is a 404 ----------------------------------------------------


@pytest.mark.parametrize(
    ("method", "suffix", "body"),
    [
        ("GET", "", None),
        ("PATCH", "", {"name": "taken over"}),
        ("DELETE", "", None),
        ("GET", "/sessions", None),
    ],
)
def test_another_clinicians_subject_is_404_like_a_missing_one(
    client: TestClient,
    clinician_a: Account,
    clinician_b: Account,
    subject_a: int,
    db: Session,
    method: str,
    suffix: str,
    body: dict[str, Any] | None,
) -> None:
    before = _subjects(db)
    theirs = client.request(
        method, f"/api/subjects/{subject_a}{suffix}", json=body, headers=clinician_b.headers
    )
    missing = client.request(
        method, f"/api/subjects/{subject_a + 1000}{suffix}", json=body, headers=clinician_b.headers
    )
    assert theirs.status_code == missing.status_code == 404
    assert theirs.json() == missing.json() == {"detail": "subject not found"}
    assert _subjects(db) == before
    assert [r for r in audit_rows(db) if r.clinician_id == clinician_b.id] == []


def test_expired_token_cannot_read_a_subject(
    client: TestClient, settings: Settings, clinician_a: Account, subject_a: int
) -> None:
    headers = expired_headers(settings, clinician_a.id)
    response = client.get(f"/api/subjects/{subject_a}", headers=headers)
    assert response.status_code == 401


# --- update ----------------------------------------------------------------------------------


def test_patch_changes_only_the_given_fields(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    url = f"/api/subjects/{subject_a}"
    response = client.patch(url, json={"mass_kg": 64, "hr_rest": 58}, headers=clinician_a.headers)
    assert response.status_code == 200
    out = response.json()
    assert (out["mass_kg"], out["hr_rest"], out["name"]) == (64.0, 58.0, SUBJECT_BODY["name"])
    (row,) = audit_rows(db, "subject.update")
    assert row.detail == {"fields": ["hr_rest", "mass_kg"]}
    assert row.who == clinician_a.who
    # hr_rest may be cleared; an empty patch changes nothing.
    cleared = client.patch(url, json={"hr_rest": None}, headers=clinician_a.headers)
    assert cleared.status_code == 200 and cleared.json()["hr_rest"] is None
    same = client.patch(url, json={}, headers=clinician_a.headers)
    assert same.status_code == 200
    assert {k: v for k, v in same.json().items()} == cleared.json()
    assert db.get_one(Subject, subject_a).hr_rest is None


# --- delete ----------------------------------------------------------------------------------


def test_delete_subject(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    url = f"/api/subjects/{subject_a}"
    response = client.delete(url, headers=clinician_a.headers)
    assert response.status_code == 204
    assert response.content == b""
    assert client.get(url, headers=clinician_a.headers).status_code == 404
    assert _subjects(db) == []
    (row,) = audit_rows(db, "subject.delete")
    assert (row.who, row.object_id) == (clinician_a.who, str(subject_a))


def test_delete_of_a_subject_with_sessions_is_409(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    _add_session(db, subject_a, clinician_a.id)
    before = _subjects(db)
    response = client.delete(f"/api/subjects/{subject_a}", headers=clinician_a.headers)
    assert response.status_code == 409
    assert "1 recorded session" in response.json()["detail"]
    assert _subjects(db) == before
    assert audit_rows(db, "subject.delete") == []


# --- sessions of a subject -------------------------------------------------------------------


def test_list_subject_sessions(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    first = _add_session(db, subject_a, clinician_a.id, exercise="cycling")
    second = _add_session(db, subject_a, clinician_a.id, exercise="rowing", state="finished")
    other = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers).json()
    _add_session(db, other["id"], clinician_a.id)
    response = client.get(f"/api/subjects/{subject_a}/sessions", headers=clinician_a.headers)
    assert response.status_code == 200
    items = response.json()
    assert [s["id"] for s in items] == [second.id, first.id]  # newest first
    assert items[0]["exercise"] == "rowing" and items[0]["state"] == "finished"
    assert set(items[0]) >= {"id", "exercise", "protocol", "controller", "state", "created_at"}
    assert "share_token_hash" not in items[0]
    (row,) = audit_rows(db, "subject.sessions.list")
    assert row.detail == {"session_ids": [second.id, first.id]}
    assert row.object_id == str(subject_a)


# --- malformed input changes nothing ---------------------------------------------------------

_BAD_CREATE = [
    ({"age": "34"}, "age"),
    ({"age": 34.5}, "age"),  # (34.0 is 34: JSON Schema's integer)
    ({"age": True}, "age"),
    ({"age": 9}, "greater than or equal to 10"),
    ({"age": 101}, "less than or equal to 100"),
    ({"age": 10**30}, "age"),
    ({"sex": "other"}, "'male' or 'female'"),
    ({"sex": None}, "sex"),
    ({"mass_kg": 19.9}, "greater than or equal to 20"),
    ({"mass_kg": 250.1}, "less than or equal to 250"),
    ({"mass_kg": "62"}, "mass_kg"),
    ({"height_cm": 99}, "greater than or equal to 100"),
    ({"height_cm": 230.5}, "less than or equal to 230"),
    ({"hr_rest": 29}, "greater than or equal to 30"),
    ({"hr_rest": 121}, "less than or equal to 120"),
    ({"resp_rest": 3.9}, "greater than or equal to 4"),
    ({"resp_rest": 41}, "less than or equal to 40"),
    ({"name": ""}, "at least 1 character"),
    ({"name": "   "}, "must not be blank"),
    ({"name": "x" * 201}, "at most 200 characters"),
    ({"name": "x" * 100_000}, "at most 200 characters"),
    ({"name": ["x"]}, "name"),
    ({"owner_id": 2}, "Extra inputs are not permitted"),
    ({"id": 99}, "Extra inputs are not permitted"),
    ({"vo2max": 9.9}, "greater than or equal to 10"),
    ({"vo2max": 96}, "less than or equal to 95"),
    ({"vo2rest": 1.4}, "greater than or equal to 1.5"),
    ({"vo2rest": 8.1}, "less than or equal to 8"),
    ({"vo2_max": 50}, "Extra inputs are not permitted"),
]


def _failures(response: Any, status: int, reason: str) -> str | None:
    """Why a response is not the expected clear 4xx, or None if it is."""
    if response.status_code != status:
        return f"status {response.status_code}: {response.text[:200]}"
    detail = response.json()["detail"]
    text = detail if isinstance(detail, str) else " | ".join(e["msg"] for e in detail)
    return None if reason in text else f"{reason!r} not in {text[:200]!r}"


def test_malformed_create_is_422_and_changes_nothing(
    client: TestClient, clinician_a: Account, db: Session
) -> None:
    failures = {}
    for change, reason in _BAD_CREATE:
        body = {**SUBJECT_BODY, **change}
        response = client.post("/api/subjects", json=body, headers=clinician_a.headers)
        if (why := _failures(response, 422, reason)) is not None:
            failures[json.dumps(change)[:60]] = why
    assert failures == {}
    assert _subjects(db) == []
    assert audit_rows(db, "subject.create") == []


_NON_FINITE = [b"NaN", b"Infinity", b"-Infinity", b"1e400"]


def test_non_finite_numbers_are_422(client: TestClient, clinician_a: Account, db: Session) -> None:
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    template = json.dumps({**SUBJECT_BODY, "hr_rest": 60.0}).encode()
    failures = {}
    for field in (b"mass_kg", b"height_cm", b"hr_rest"):
        for value in _NON_FINITE:
            body = _replace_field(template, field, value)
            response = client.post("/api/subjects", content=body, headers=headers)
            if (why := _failures(response, 422, f"{field.decode()}: ")) is not None:
                failures[(field, value)] = why
    assert failures == {}
    assert _subjects(db) == []


def _replace_field(body: bytes, field: bytes, value: bytes) -> bytes:
    data = json.loads(body)
    data[field.decode()] = "__VALUE__"
    return json.dumps(data).encode().replace(b'"__VALUE__"', value)


@pytest.mark.parametrize("missing", ["name", "age", "sex", "mass_kg", "height_cm"])
def test_create_without_a_required_field_is_422(
    client: TestClient, clinician_a: Account, db: Session, missing: str
) -> None:
    body = {k: v for k, v in SUBJECT_BODY.items() if k != missing}
    response = client.post("/api/subjects", json=body, headers=clinician_a.headers)
    assert response.status_code == 422
    assert response.json()["detail"][0]["msg"] == f"{missing}: Field required"
    assert _subjects(db) == []


_BAD_PATCH = [
    *_BAD_CREATE[:-3],
    ({"name": None}, "name cannot be null"),
    ({"age": None, "mass_kg": None}, "age, mass_kg cannot be null"),
    ({"owner_id": 2}, "Extra inputs are not permitted"),
    ({"created_at": "2020-01-01T00:00:00Z"}, "Extra inputs are not permitted"),
]


def test_malformed_patch_is_422_and_changes_nothing(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    before = _subjects(db)
    failures = {}
    for change, reason in _BAD_PATCH:
        url = f"/api/subjects/{subject_a}"
        response = client.patch(url, json=change, headers=clinician_a.headers)
        if (why := _failures(response, 422, reason)) is not None:
            failures[json.dumps(change)[:60]] = why
    assert failures == {}
    assert _subjects(db) == before
    assert audit_rows(db, "subject.update") == []


@pytest.mark.parametrize("method", ["POST", "PATCH"])
@pytest.mark.parametrize(
    ("body", "status"),
    [
        (b"{not json", 400),
        (b"[1, 2, 3]", 422),
        (b'"a string"', 422),
        (b"null", 422),
        (json.dumps({**SUBJECT_BODY, "name": "x" * (2 * MAX_BODY_BYTES)}).encode(), 413),
    ],
)
def test_malformed_bodies_are_4xx_and_change_nothing(
    client: TestClient,
    clinician_a: Account,
    subject_a: int,
    db: Session,
    method: str,
    body: bytes,
    status: int,
) -> None:
    url = "/api/subjects" if method == "POST" else f"/api/subjects/{subject_a}"
    before = _subjects(db)
    headers = {**clinician_a.headers, "Content-Type": "application/json"}
    response = client.request(method, url, content=body, headers=headers)
    assert response.status_code == status
    assert response.json()["detail"]
    assert _subjects(db) == before


@pytest.mark.parametrize("subject_id", ["abc", "0", "-1", "1.5", str(2**63), "9" * 40])
def test_bad_ids_are_4xx(client: TestClient, clinician_a: Account, subject_id: str) -> None:
    for method in ("GET", "PATCH", "DELETE"):
        response = client.request(
            method, f"/api/subjects/{subject_id}", json={}, headers=clinician_a.headers
        )
        assert response.status_code == 422, (method, subject_id)
        assert "subject_id" in response.json()["detail"][0]["msg"]


def test_the_subject_form_offers_the_ranges_the_api_takes() -> None:
    # one range per field, from the physiology formulas; the page's inputs and hints agree
    page = (Path(__file__).resolve().parents[2] / "frontend" / "subjects.html").read_text()
    for name, (lo, hi) in {
        "age": AGE_RANGE,
        "mass_kg": MASS_RANGE,
        "height_cm": HEIGHT_RANGE,
    }.items():
        m = re.search(rf'<input[^>]* name="{name}"[^>]* min="([\d.]+)" max="([\d.]+)"', page)
        assert m is not None, name
        assert (float(m.group(1)), float(m.group(2))) == (lo, hi), name
        assert re.search(rf'name="{name}"[^\n]*\n\s*<span class="hint">{lo:g}–{hi:g}\b', page), name
