"""Tests of /api/sessions (api/routes/sessions.py) on the whole service
(:func:`cardiopace.api.service.create_service_app`, the session runtime running): creation,
ownership, every bad credential, malformed input, state errors, a real start and stop, the
control log's paging."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.app import MAX_BODY_BYTES
from cardiopace.api.security import SHARE_TOKEN_PREFIX, hash_token
from cardiopace.store.models import Alarm, ExerciseSession, Marker
from tests.api.conftest import SUBJECT_BODY, Account, audit_rows
from tests.support.waiting import wait_until

SIM_DEVICE: dict[str, Any] = {"kind": "simulated", "subject": "S1", "time_scale": 60}
"""A simulated device on the thesis subject S1, at 60 times real time."""

# Rest (at least 60 s), then a control phase too long to end before the test stops it:
# 3660 s at 1000 times real time is 3.7 s of wall time.
FAST_PHASES: list[dict[str, Any]] = [
    {"name": "rest", "duration_s": 60, "target_bpm": None},
    {"name": "exercise", "duration_s": 3600, "target_bpm": 105},
]

# The actions on one session, with the body each needs ({sid} is the session id).
SESSION_ROUTES: list[tuple[str, str, dict[str, Any] | None]] = [
    ("GET", "/api/sessions/{sid}", None),
    ("GET", "/api/sessions/{sid}/log", None),
    ("POST", "/api/sessions/{sid}/start", None),
    ("POST", "/api/sessions/{sid}/stop", None),
    ("POST", "/api/sessions/{sid}/loop-on", None),
    ("POST", "/api/sessions/{sid}/loop-off", None),
    ("POST", "/api/sessions/{sid}/resume", None),
    ("POST", "/api/sessions/{sid}/markers", {"note": "HR looks high"}),
    ("POST", "/api/sessions/{sid}/alarms/{aid}/ack", None),
]


def _body(subject_id: int, **change: Any) -> dict[str, Any]:
    return {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "controller": "adaptive-hinf",
        "device": dict(SIM_DEVICE),
        **change,
    }


def _create(client: TestClient, account: Account, subject_id: int, **change: Any) -> dict[str, Any]:
    response = client.post(
        "/api/sessions", json=_body(subject_id, **change), headers=account.headers
    )
    assert response.status_code == 201, response.text
    created: dict[str, Any] = response.json()
    return created


def _rows(db: Session, table: str) -> list[tuple[Any, ...]]:
    db.expire_all()
    return [tuple(r) for r in db.execute(sa.text(f"SELECT * FROM {table} ORDER BY id"))]


def _count(db: Session, table: str) -> int:
    db.expire_all()
    return int(db.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one())


def _alarm(db: Session, session_id: int) -> int:
    alarm = Alarm(session_id=session_id, t=12.0, priority="high", kind="hr-ceiling", message="HR")
    db.add(alarm)
    db.commit()
    return alarm.id


def _device_token(client: TestClient, account: Account) -> tuple[int, str]:
    response = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "phone", "config": {}},
        headers=account.headers,
    )
    assert response.status_code == 201, response.text
    return response.json()["id"], response.json()["token"]


# --- create and read -------------------------------------------------------------------------


def test_create_session(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    created = _create(client, clinician_a, subject_a)
    sid, token = created["id"], created["share_token"]
    assert token.startswith(SHARE_TOKEN_PREFIX) and len(token) > 30
    assert created["state"] == "created"
    assert created["cue_url"] == f"/cue/{token}"
    assert (created["subject_id"], created["exercise"], created["controller"]) == (
        subject_a,
        "cycling",
        "adaptive-hinf",
    )
    row = db.get_one(ExerciseSession, sid)
    assert row.owner_id == clinician_a.id
    assert row.share_token_hash == hash_token(token) != token  # only the hash is stored
    assert row.params["device"]["subject"] == "S1"
    assert row.params["time_scale"] == 60.0

    response = client.get(f"/api/sessions/{sid}", headers=clinician_a.headers)
    assert response.status_code == 200, response.text
    read = response.json()
    assert read["state"] == "created" and read["loop_on"] is False
    assert "share_token" not in read and "share_token_hash" not in read
    assert read["band"] == [0.36, 1.4]  # the cycling band
    assert [p["name"] for p in read["phases"]] == ["rest", "warm-up", "exercise", "cool-down"]
    assert read["phases"][0]["target_bpm"] is None
    assert read["started_at"] is None and read["live"] is None
    listed = client.get("/api/sessions", headers=clinician_a.headers).json()
    assert [s["id"] for s in listed] == [sid]
    assert [r.who for r in audit_rows(db, "session.create")] == [clinician_a.who]
    assert [r.object_id for r in audit_rows(db, "session.read")] == [str(sid)]


def test_a_simulated_device_needs_no_virtual_subject(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    # DeviceSpec documents {"kind": "simulated", "time_scale": 60} as a device, and a
    # session without a device falls back to {"kind": "simulated"}: both must be usable.
    with_device = _body(subject_a, device={"kind": "simulated", "time_scale": 60})
    without_device = {k: v for k, v in _body(subject_a).items() if k != "device"}
    for body in (with_device, without_device):
        response = client.post("/api/sessions", json=body, headers=clinician_a.headers)
        assert response.status_code == 201, (body.get("device"), response.text)


def test_create_with_a_registered_device(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    device_id, _ = _device_token(client, clinician_a)
    created = _create(client, clinician_a, subject_a, device=None, device_id=device_id)
    row = db.get_one(ExerciseSession, created["id"])
    assert row.device_id == device_id
    assert row.params["device"] == {"kind": "websocket"}


# --- ownership -------------------------------------------------------------------------------


def test_another_clinicians_session_is_404_everywhere_and_unchanged(
    client: TestClient, clinician_a: Account, clinician_b: Account, subject_a: int, db: Session
) -> None:
    sid = _create(client, clinician_a, subject_a)["id"]
    aid = _alarm(db, sid)
    before = {t: _rows(db, t) for t in ("sessions", "alarms", "markers")}
    failures = []
    for method, path, body in SESSION_ROUTES:
        url = path.format(sid=sid, aid=aid)
        response = client.request(method, url, json=body, headers=clinician_b.headers)
        if response.status_code != 404 or response.json()["detail"] != "session not found":
            failures.append((method, url, response.status_code, response.text[:120]))
        # A missing session answers exactly the same.
        missing = client.request(
            method, path.format(sid=sid + 1000, aid=aid), json=body, headers=clinician_b.headers
        )
        if (missing.status_code, missing.json()) != (404, {"detail": "session not found"}):
            failures.append((method, "missing", missing.status_code, missing.text[:120]))
    assert failures == []
    assert client.get("/api/sessions", headers=clinician_b.headers).json() == []
    assert {t: _rows(db, t) for t in ("sessions", "alarms", "markers")} == before
    assert [r.action for r in audit_rows(db) if r.who == clinician_b.who] == ["session.list"]
    assert client.get(f"/api/sessions/{sid}", headers=clinician_a.headers).status_code == 200


def test_a_session_for_another_clinicians_subject_is_404(
    client: TestClient, clinician_a: Account, clinician_b: Account, db: Session
) -> None:
    response = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_b.headers)
    subject_b = response.json()["id"]
    for subject_id in (subject_b, subject_b + 1000):
        response = client.post("/api/sessions", json=_body(subject_id), headers=clinician_a.headers)
        assert (response.status_code, response.json()) == (404, {"detail": "subject not found"})
    assert _count(db, "sessions") == 0


def test_another_clinicians_device_is_404(
    client: TestClient, clinician_a: Account, clinician_b: Account, subject_a: int, db: Session
) -> None:
    device_b, _ = _device_token(client, clinician_b)
    body = {k: v for k, v in _body(subject_a).items() if k != "device"}
    response = client.post(
        "/api/sessions", json={**body, "device_id": device_b}, headers=clinician_a.headers
    )
    assert (response.status_code, response.json()) == (404, {"detail": "device not found"})
    assert _count(db, "sessions") == 0


def test_alarm_ack_needs_the_alarm_of_that_session(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    first = _create(client, clinician_a, subject_a)["id"]
    second = _create(client, clinician_a, subject_a)["id"]
    aid = _alarm(db, first)
    headers = clinician_a.headers
    for url in (
        f"/api/sessions/{second}/alarms/{aid}/ack",
        f"/api/sessions/{first}/alarms/999/ack",
    ):
        response = client.post(url, headers=headers)
        assert (response.status_code, response.json()) == (404, {"detail": "alarm not found"})
    db.expire_all()
    assert db.get_one(Alarm, aid).acknowledged_at is None
    response = client.post(f"/api/sessions/{first}/alarms/{aid}/ack", headers=headers)
    assert response.status_code == 200, response.text
    assert response.json()["acknowledged_at"] is not None
    db.expire_all()
    assert db.get_one(Alarm, aid).acknowledged_by == clinician_a.id
    shown = client.get(f"/api/sessions/{first}", headers=headers).json()["alarms"]
    assert [(a["id"], a["acknowledged_at"] is not None) for a in shown] == [(aid, True)]


# --- credentials -----------------------------------------------------------------------------


def test_no_share_device_or_bad_token_reaches_a_session_route(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    created = _create(client, clinician_a, subject_a)
    sid, share = created["id"], created["share_token"]
    aid = _alarm(db, sid)
    _, device = _device_token(client, clinician_a)
    credentials: dict[str, tuple[dict[str, str], str]] = {
        "none": ({}, "not authenticated"),
        "garbage": ({"Authorization": "Bearer garbage"}, "invalid or expired token"),
        "share": ({"Authorization": f"Bearer {share}"}, "share token cannot be used"),
        "device": ({"Authorization": f"Bearer {device}"}, "device token cannot be used"),
    }
    routes = [
        ("GET", "/api/sessions", None),
        ("POST", "/api/sessions", _body(subject_a)),
        *SESSION_ROUTES,
    ]
    before = {t: _rows(db, t) for t in ("sessions", "alarms", "markers")}
    audit_before = len(audit_rows(db))
    failures = []
    for name, (headers, detail) in credentials.items():
        for method, path, body in routes:
            url = path.format(sid=sid, aid=aid)
            response = client.request(method, url, json=body, headers=headers)
            ok = (
                response.status_code == 401
                and response.headers.get("www-authenticate") == "Bearer"
                and detail in response.json()["detail"]
            )
            if not ok:
                failures.append((name, method, url, response.status_code, response.text[:120]))
    assert failures == []
    assert {t: _rows(db, t) for t in ("sessions", "alarms", "markers")} == before
    assert len(audit_rows(db)) == audit_before


# --- malformed input -------------------------------------------------------------------------


def _malformed_bodies(subject_id: int) -> list[tuple[str, Any, int, str]]:
    """(name, JSON body, status, a part of the message) of bodies POST /api/sessions refuses."""
    ok = _body(subject_id)
    device = ok["device"]
    return [
        ("unknown field", {**ok, "colour": "red"}, 422, "colour: Extra inputs"),
        ("subject_id as a string", {**ok, "subject_id": "1"}, 422, "subject_id:"),
        ("subject_id as a float", {**ok, "subject_id": 1.5}, 422, "subject_id:"),
        ("subject_id 0", {**ok, "subject_id": 0}, 422, "subject_id:"),
        ("subject_id huge", {**ok, "subject_id": 2**63}, 422, "subject_id:"),
        (
            "subject_id missing",
            {k: v for k, v in ok.items() if k != "subject_id"},
            422,
            "subject_id: Field required",
        ),
        ("exercise swimming", {**ok, "exercise": "swimming"}, 422, "exercise:"),
        ("exercise missing", {k: v for k, v in ok.items() if k != "exercise"}, 422, "exercise:"),
        ("controller x", {**ok, "controller": "x"}, 422, "controller:"),
        ("protocol unknown", {**ok, "protocol": "marathon"}, 422, "protocol must be one of"),
        ("protocol empty", {**ok, "protocol": ""}, 422, "protocol:"),
        ("protocol huge", {**ok, "protocol": "p" * 65}, 422, "protocol:"),
        ("phases not a list", {**ok, "protocol": "custom", "phases": "rest"}, 422, "phases:"),
        ("one phase", {**ok, "protocol": "custom", "phases": FAST_PHASES[:1]}, 422, "phases:"),
        (
            "51 phases",
            {**ok, "protocol": "custom", "phases": FAST_PHASES[:1] + [FAST_PHASES[1]] * 50},
            422,
            "phases:",
        ),
        (
            "negative duration",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "duration_s": -60}],
            },
            422,
            "duration_s:",
        ),
        (
            "duration as a string",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "duration_s": "60"}],
            },
            422,
            "duration_s:",
        ),
        (
            "rest phase with a target",
            {
                **ok,
                "protocol": "custom",
                "phases": [{**FAST_PHASES[0], "target_bpm": 80}, FAST_PHASES[1]],
            },
            422,
            "its target_bpm must be null",
        ),
        (
            "rest phase too short",
            {
                **ok,
                "protocol": "custom",
                "phases": [{**FAST_PHASES[0], "duration_s": 30}, FAST_PHASES[1]],
            },
            422,
            "60 <= duration_s",
        ),
        (
            "control phase without a target",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "target_bpm": None}],
            },
            422,
            "target_bpm must be a number",
        ),
        (
            "target out of range",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "target_bpm": 300}],
            },
            422,
            "target_bpm:",
        ),
        (
            "phase with an unknown field",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "watts": 90}],
            },
            422,
            "watts:",
        ),
        (
            "phase without a name",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "name": "  "}],
            },
            422,
            "name:",
        ),
        (
            "band below the cycling band",
            {**ok, "band": [0.2, 1.0]},
            422,
            "band must be a narrowing of the cycling band",
        ),
        (
            "band above the rowing band",
            {**ok, "exercise": "rowing", "band": [0.3, 1.0]},
            422,
            "band must be a narrowing of the rowing band",
        ),
        ("band reversed", {**ok, "band": [1.2, 0.5]}, 422, "with lo < hi"),
        ("band of three", {**ok, "band": [0.5, 0.8, 1.0]}, 422, "band:"),
        ("band of strings", {**ok, "band": ["0.5", "1.0"]}, 422, "band."),
        ("band zero", {**ok, "band": [0, 1.0]}, 422, "band."),
        # age 34: HRmax 186 bpm, 50-95 % is 93-177 bpm
        ("hr_ceiling below 50 % HRmax", {**ok, "hr_ceiling_bpm": 80}, 422, "50-95 % of HRmax"),
        ("hr_ceiling above 95 % HRmax", {**ok, "hr_ceiling_bpm": 180}, 422, "50-95 % of HRmax"),
        ("hr_ceiling absurd", {**ok, "hr_ceiling_bpm": 1000}, 422, "hr_ceiling_bpm:"),
        ("hr_ceiling as a string", {**ok, "hr_ceiling_bpm": "150"}, 422, "hr_ceiling_bpm:"),
        # targets the subject must not be steered to (found by an exploratory review: a
        # 200-bpm target was accepted, and the ceiling's SLOW DOWN then fought the
        # controller): at age 34 the default ceiling is 85 % of 186 = 158 bpm
        (
            "target at or above the default ceiling",
            {
                **ok,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "target_bpm": 200}],
            },
            422,
            "targets 200 bpm, at or above the HR ceiling of 158 bpm (85% of HRmax at age 34)",
        ),
        (
            "target above the session's ceiling",
            {
                **ok,
                "hr_ceiling_bpm": 120,
                "protocol": "custom",
                "phases": [FAST_PHASES[0], {**FAST_PHASES[1], "target_bpm": 125}],
            },
            422,
            "the session's hr_ceiling_bpm",
        ),
        (
            "the thesis protocol's 115 bpm above a 110-bpm ceiling",
            {**ok, "hr_ceiling_bpm": 110},
            422,
            "targets 115 bpm, at or above the HR ceiling of 110 bpm",
        ),
        ("time_scale 0", {**ok, "time_scale": 0}, 422, "time_scale:"),
        ("time_scale negative", {**ok, "time_scale": -5}, 422, "time_scale:"),
        ("time_scale 10000", {**ok, "time_scale": 10000}, 422, "time_scale:"),
        ("time_scale as a string", {**ok, "time_scale": "60"}, 422, "time_scale:"),
        (
            "device time_scale 10000",
            {**ok, "device": {**device, "time_scale": 10000}},
            422,
            "device: ",
        ),
        ("device time_scale 0", {**ok, "device": {**device, "time_scale": 0}}, 422, "device: "),
        ("device kind teleport", {**ok, "device": {"kind": "teleport"}}, 422, "device.kind:"),
        ("device without a kind", {**ok, "device": {"subject": "S1"}}, 422, "device.kind:"),
        ("device not an object", {**ok, "device": "simulated"}, 422, "device:"),
        (
            "a device spec and a registered device both",
            {**ok, "device_id": 1},
            422,
            "give device_id (a registered device) or device (a spec), not both",
        ),
        (
            "simulated device, subject S9",
            {**ok, "device": {**device, "subject": "S9"}},
            422,
            "device: simulated device config: subject",
        ),
        (
            "simulated device, unknown field",
            {**ok, "device": {**device, "warp": 9}},
            422,
            "device: simulated device config: warp",
        ),
        (
            "simulated device, bad fault",
            {
                **ok,
                "device": {
                    **device,
                    "faults": [{"kind": "hr-stop", "start_s": -1, "duration_s": 5}],
                },
            },
            422,
            "faults",
        ),
        (
            "simulated device, other exercise",
            {**ok, "device": {**device, "exercise": "skiing"}},
            422,
            "device: simulated device config: exercise",
        ),
        (
            "unregistered websocket device",
            {**ok, "device": {"kind": "websocket"}},
            422,
            "must be a registered device",
        ),
        (
            "serial device without a port",
            {**ok, "device": {"kind": "serial-line"}},
            422,
            "device: ",
        ),
        ("huge device", {**ok, "device": {**device, "pad": "x" * 5000}}, 422, "at most 4096 bytes"),
        ("device_id as a string", {**ok, "device_id": "3"}, 422, "device_id:"),
        ("loop_on_at_start a list", {**ok, "loop_on_at_start": []}, 422, "loop_on_at_start:"),
        # a cycling session ran a rowing virtual subject
        (
            "simulated exercise other than the session's",
            {**ok, "device": {**device, "exercise": "rowing"}},
            422,
            "device.exercise:",
        ),
        # a switch of the loop is a JSON boolean: "yes" and 1 were taken as true
        ("loop_on_at_start a word", {**ok, "loop_on_at_start": "yes"}, 422, "loop_on_at_start:"),
        ("loop_on_at_start a number", {**ok, "loop_on_at_start": 1}, 422, "loop_on_at_start:"),
        ("body a list", [ok], 422, "Input should be"),
        ("body a string", "session", 422, "Input should be"),
        ("body null", None, 422, "Input should be"),
    ]


def test_malformed_create_is_4xx_and_changes_nothing(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    _create(client, clinician_a, subject_a)  # so that "nothing changed" is not "still empty"
    before = _rows(db, "sessions")
    audit_before = len(audit_rows(db))
    failures = []
    for name, body, status, message in _malformed_bodies(subject_a):
        response = client.post(
            "/api/sessions",
            content=json.dumps(body),
            headers={**clinician_a.headers, "Content-Type": "application/json"},
        )
        detail = response.json().get("detail") if response.status_code < 500 else None
        text = json.dumps(detail)
        if response.status_code != status or message not in text:
            failures.append((name, response.status_code, response.text[:200]))
    assert failures == []
    assert _rows(db, "sessions") == before
    assert len(audit_rows(db)) == audit_before


def test_malformed_bytes_are_4xx_and_change_nothing(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _create(client, clinician_a, subject_a)["id"]
    before = {t: _rows(db, t) for t in ("sessions", "markers")}
    huge = json.dumps({**_body(subject_a), "protocol": "x" * (2 * MAX_BODY_BYTES)}).encode()
    cases: list[tuple[str, bytes, str, int, str]] = [
        ("truncated JSON", b'{"subject_id": 1,', "application/json", 400, "not valid JSON"),
        ("not JSON at all", b"subject_id=1", "application/json", 400, "not valid JSON"),
        ("form body", b"subject_id=1", "application/x-www-form-urlencoded", 415, "must be JSON"),
        ("2 MiB body", huge, "application/json", 413, "larger than the limit"),
        (
            "5000-digit number",
            b'{"subject_id": ' + b"9" * 5000 + b"}",
            "application/json",
            400,
            "not usable JSON",
        ),
        ("nested 50000 deep", b"[" * 50_000, "application/json", 400, "JSON"),
        (
            "NaN time_scale",
            json.dumps({**_body(subject_a), "time_scale": float("nan")}).encode(),
            "application/json",
            422,
            "time_scale:",
        ),
        (
            "Infinity band",
            json.dumps({**_body(subject_a), "band": [0.5, float("inf")]}).encode(),
            "application/json",
            422,
            "band.",
        ),
    ]
    failures = []
    for url in ("/api/sessions", f"/api/sessions/{sid}/markers"):
        for name, content, content_type, status, message in cases:
            if url.endswith("markers") and status == 422:
                continue  # session fields, not marker fields
            headers = {**clinician_a.headers, "Content-Type": content_type}
            response = client.post(url, content=content, headers=headers)
            ok = response.status_code == status and message in json.dumps(response.json())
            if not ok:
                failures.append((url, name, response.status_code, response.text[:200]))
    assert failures == []
    assert {t: _rows(db, t) for t in ("sessions", "markers")} == before


def test_malformed_markers_are_422_and_change_nothing(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _create(client, clinician_a, subject_a)["id"]
    url = f"/api/sessions/{sid}/markers"
    for body in (
        {},
        {"note": ""},
        {"note": "   "},
        {"note": 5},
        {"note": ["a"]},
        {"note": "x" * 2001},
        {"note": "ok", "t": 12},
        ["note"],
    ):
        response = client.post(url, json=body, headers=clinician_a.headers)
        assert response.status_code == 422, (body, response.text[:200])
        assert response.json()["detail"][0]["msg"], body
    assert _count(db, "markers") == 0
    response = client.post(url, json={"note": "  started late  "}, headers=clinician_a.headers)
    assert response.status_code == 201, response.text
    assert response.json()["note"] == "started late"
    assert response.json()["author"] == clinician_a.who
    assert [(m.note, m.author) for m in db.scalars(sa.select(Marker))] == [
        ("started late", clinician_a.who)
    ]
    # the session's own view lists its markers in time order, the runtime's too (a resume
    # puts one by system), so the live page can show them when it opens
    db.add(Marker(session_id=sid, t=-1.0, note="Resumed at 0:00", author="system"))
    db.commit()
    got = client.get(f"/api/sessions/{sid}", headers=clinician_a.headers).json()["markers"]
    assert [(k["t"], k["note"], k["author"]) for k in got] == [
        (-1.0, "Resumed at 0:00", "system"),
        (0.0, "started late", clinician_a.who),
    ]
    # the list, which the overview polls, leaves them out
    listed = client.get("/api/sessions", headers=clinician_a.headers).json()
    assert [s["markers"] for s in listed if s["id"] == sid] == [[]]


def test_bad_ids_and_paging_are_422(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _create(client, clinician_a, subject_a)["id"]
    headers = clinician_a.headers
    for bad in ("0", "-1", "abc", "1.5", str(2**63), "9" * 400):
        for method, path, body in SESSION_ROUTES:
            url = path.format(sid=bad, aid=1)
            response = client.request(method, url, json=body, headers=headers)
            assert response.status_code == 422, (method, url, response.text[:200])
        response = client.post(f"/api/sessions/{sid}/alarms/{bad}/ack", headers=headers)
        assert response.status_code == 422, (bad, response.text[:200])
    log = f"/api/sessions/{sid}/log"
    for query, message in [
        # (bounds in the schema, so the 422 names the parameter)
        ("limit=0", "limit: Input should be greater than or equal to 1"),
        ("limit=6000", "limit: Input should be less than or equal to 5000"),
        ("limit=-1", "limit: Input should be greater than or equal to 1"),
        ("offset=-1", "offset: Input should be greater than or equal to 0"),
        ("offset=10000000000", "offset: Input should be less than or equal to 1000000000"),
        ("limit=abc", "limit:"),
        ("offset=1.5", "offset:"),
        ("limit=" + "9" * 400, "limit"),
    ]:
        response = client.get(f"{log}?{query}", headers=headers)
        assert response.status_code == 422, (query, response.text[:200])
        assert message in json.dumps(response.json()["detail"]), (query, response.text[:200])
    for query in ("limit=1", "limit=5000", "offset=1000000000"):
        response = client.get(f"{log}?{query}", headers=headers)
        assert response.status_code == 200, (query, response.text[:200])
    assert _rows(db, "sessions")[0][0] == sid


# --- state errors ----------------------------------------------------------------------------


def test_actions_on_a_created_session_that_is_not_running(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _create(client, clinician_a, subject_a)["id"]
    before = _rows(db, "sessions")
    for action, message in [
        ("loop-on", "is not running"),
        ("loop-off", "is not running"),
        ("resume", "only a interrupted one can resume"),
    ]:
        response = client.post(f"/api/sessions/{sid}/{action}", headers=clinician_a.headers)
        assert response.status_code == 409, (action, response.text)
        assert message in response.json()["detail"], action
    assert _rows(db, "sessions") == before
    for action in ("loop-on", "loop-off", "resume"):
        assert audit_rows(db, f"session.{action}") == []
    # A created session can be ended without ever running; then nothing more can happen.
    response = client.post(f"/api/sessions/{sid}/stop", headers=clinician_a.headers)
    assert response.status_code == 200, response.text
    assert response.json()["state"] == "stopped"
    for action, message in [
        ("start", "only a created one can start"),
        ("resume", "only a interrupted one can resume"),
        ("stop", "has already ended"),
        ("loop-on", "is not running"),
    ]:
        response = client.post(f"/api/sessions/{sid}/{action}", headers=clinician_a.headers)
        assert response.status_code == 409, (action, response.text)
        assert message in response.json()["detail"], action


# --- a real session --------------------------------------------------------------------------


def test_start_then_stop(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    created = _create(
        client,
        clinician_a,
        subject_a,
        protocol="custom",
        phases=copy.deepcopy(FAST_PHASES),
        # 100: the 61-min protocol takes 37 s of wall time, so a loaded machine's stall
        # cannot carry it to its end before the test stops it (at 1000 one of 3.7 s did)
        time_scale=100,
        device={"kind": "simulated", "subject": "S1"},
    )
    sid, headers = created["id"], clinician_a.headers
    url = f"/api/sessions/{sid}"
    response = client.post(f"{url}/start", headers=headers)
    assert response.status_code == 200, response.text
    started = response.json()
    assert started["state"] == "running"
    assert started["loop_on"] is False  # advisory until the clinician switches the loop on
    assert [p["duration_s"] for p in started["phases"]] == [60.0, 3600.0]
    again = client.post(f"{url}/start", headers=headers)
    assert again.status_code == 409 and "already running" in again.json()["detail"]

    response = client.post(f"{url}/loop-on", headers=headers)
    assert response.status_code == 200, response.text
    assert response.json()["loop_on"] is True

    # Let a few 10-s ticks (100 ms each at 100 times real time) reach the log.
    def logged() -> int:
        total: int = client.get(f"{url}/log", headers=headers).json()["total"]
        return total

    wait_until(lambda: logged() >= 4, 10.0, "4 ticks in the log")
    live = client.get(url, headers=headers).json()
    assert live["state"] == "running" and live["live"] is not None

    response = client.post(f"{url}/stop", headers=headers)
    assert response.status_code == 200, response.text
    assert response.json()["state"] == "stopped"
    assert client.app.state.manager.get(sid) is None  # type: ignore[attr-defined]
    read = client.get(url, headers=headers).json()
    assert read["state"] == "stopped"
    assert read["started_at"] is not None and read["ended_at"] is not None
    db.expire_all()
    assert db.get_one(ExerciseSession, sid).state == "stopped"
    for action in ("session.start", "session.loop-on", "session.stop"):
        rows = audit_rows(db, action)
        assert [(r.who, r.clinician_id, r.object_id) for r in rows] == [
            (clinician_a.who, clinician_a.id, str(sid))
        ], action
    # Nothing more can happen to a stopped session.
    for action in ("start", "stop", "loop-off"):
        assert client.post(f"{url}/{action}", headers=headers).status_code == 409, action

    # Paging the log: consecutive pages put together are the whole log, in tick order.
    whole = client.get(f"{url}/log?limit=5000", headers=headers).json()
    total = whole["total"]
    assert total >= 4 and len(whole["items"]) == total
    ticks = [r["tick"] for r in whole["items"]]
    assert ticks == sorted(ticks) and len(set(ticks)) == total
    paged: list[int] = []
    for offset in range(0, total, 3):
        page = client.get(f"{url}/log?offset={offset}&limit=3", headers=headers).json()
        assert (page["offset"], page["limit"], page["total"]) == (offset, 3, total)
        paged += [r["tick"] for r in page["items"]]
    assert paged == ticks
    beyond = client.get(f"{url}/log?offset={total}&limit=10", headers=headers).json()
    assert beyond["items"] == [] and beyond["total"] == total
    assert set(whole["items"][0]) >= {"tick", "t", "phase", "hr", "er_target", "cue"}


def test_the_api_and_the_cli_offer_exactly_the_registry_controllers() -> None:
    from typing import get_args

    from cardiopace.api.session_schemas import ControllerName
    from cardiopace.cli import _parser
    from cardiopace.science.registry import CONTROLLERS

    assert set(get_args(ControllerName)) == set(CONTROLLERS)
    sub = next(a for a in _parser()._actions if a.dest == "command")
    simulate = sub.choices["simulate"]  # type: ignore[attr-defined]
    choices = next(a.choices for a in simulate._actions if a.dest == "controller")
    assert set(choices) == set(CONTROLLERS)


def test_a_session_can_use_every_registry_controller(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    from cardiopace.runtime.manager import _default_controller_factory
    from cardiopace.science.registry import CONTROLLERS

    for name in CONTROLLERS:
        assert _create(client, clinician_a, subject_a, controller=name)["controller"] == name
        # what the runtime builds for it reports under the same name
        assert _default_controller_factory(name).name == name


def test_a_vo2_target_at_or_above_the_measured_vo2max_is_refused(
    client: TestClient, clinician_a: Account
) -> None:
    # found by an exploratory review: a subject with a measured VO2max of 10 ml/min/kg
    # was accepted for the thesis's VO2 protocols (20 ml/min/kg, then 10)
    body = {**SUBJECT_BODY, "vo2max": 15.0}
    made = client.post("/api/subjects", json=body, headers=clinician_a.headers)
    assert made.status_code == 201, made.text
    sid = made.json()["id"]
    for protocol in ("vo2-sbf", "vo2-control"):
        response = client.post(
            "/api/sessions", json=_body(sid, protocol=protocol), headers=clinician_a.headers
        )
        assert response.status_code == 422, response.text
        assert "targets VO2 20 ml/min/kg, at or above the subject's measured VO2max of 15" in (
            response.text
        )
    # without a measured VO2max (it is estimated after the rest phase) the preset is taken
    plain = client.post("/api/subjects", json=SUBJECT_BODY, headers=clinician_a.headers)
    assert _create(client, clinician_a, plain.json()["id"], protocol="vo2-sbf")["id"] > 0


@pytest.mark.parametrize("age", [5, 9, 101, 110])
def test_every_subject_the_api_stores_can_have_a_session(
    client: TestClient, clinician_a: Account, age: int
) -> None:
    # the API took ages 5 to 110 while HRmax takes 10 to 100: such a subject was stored,
    # and a session for it was a 500; now one range holds, named in the 422
    made = client.post(
        "/api/subjects", json={**SUBJECT_BODY, "age": age}, headers=clinician_a.headers
    )
    assert made.status_code == 422, made.text
    assert made.json()["detail"][0]["loc"] == ["body", "age"]


@pytest.mark.parametrize(
    ("column", "value"), [("age", 105), ("age", 7), ("mass_kg", 280.0), ("height_cm", 240.0)]
)
def test_a_stored_subject_outside_the_formulas_is_a_422_naming_the_field(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session, column: str, value: Any
) -> None:
    # a subject stored outside the ranges (by an older version, or by hand in the database)
    db.execute(
        sa.text(f"UPDATE subjects SET {column} = :v WHERE id = :id"), {"v": value, "id": subject_a}
    )
    db.commit()
    before = _count(db, "sessions")
    response = client.post("/api/sessions", json=_body(subject_a), headers=clinician_a.headers)
    assert response.status_code == 422, response.text
    assert f"{column} must satisfy" in response.json()["detail"][0]["msg"]
    assert _count(db, "sessions") == before


def test_a_device_feeds_one_running_session_at_a_time(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    """Two sessions on one websocket device both started: the device's records went to one
    of them, and the other sat with a missing-HR alarm. The second start is a conflict
    until the first session ends."""
    device_id, _ = _device_token(client, clinician_a)
    first = _create(client, clinician_a, subject_a, device=None, device_id=device_id)["id"]
    second = _create(client, clinician_a, subject_a, device=None, device_id=device_id)["id"]
    h = clinician_a.headers
    assert client.post(f"/api/sessions/{first}/start", headers=h).status_code == 200
    try:
        refused = client.post(f"/api/sessions/{second}/start", headers=h)
        assert refused.status_code == 409, refused.text
        assert f"session {first}" in refused.json()["detail"], refused.text
    finally:
        assert client.post(f"/api/sessions/{first}/stop", headers=h).status_code == 200
    manager = client.app.state.manager  # type: ignore[attr-defined]
    wait_until(lambda: manager.get(first) is None, 10.0, "the first session's runner gone")
    started = client.post(f"/api/sessions/{second}/start", headers=h)
    assert started.status_code == 200, started.text
    assert client.post(f"/api/sessions/{second}/stop", headers=h).status_code == 200
