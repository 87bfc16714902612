"""Text that no store takes is refused at the door, with a 422 naming the field.

The schemathesis campaign found a device name of one NUL character answered with a 500:
it passed validation, and SQLite's ``length()`` (which stops at a NUL) then failed the
name's CHECK constraint; PostgreSQL refuses a NUL in any text. Names, protocol and phase
names, e-mails and every string of a device config now refuse control characters, and notes
every control character but tab and line breaks, on every backend alike.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.security.conftest import SUBJECT_BODY, Account


@pytest.mark.parametrize("name", ["\x00", "a\x00b", "tab\there", "bell\x07", "del\x7f"])
def test_names_with_control_characters_are_422(
    client: TestClient, clinician_a: Account, name: str
) -> None:
    r = client.post(
        "/api/subjects", json={**SUBJECT_BODY, "name": name}, headers=clinician_a.headers
    )
    assert r.status_code == 422, r.text
    assert "control characters" in r.json()["detail"][0]["msg"]
    device = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "phone", "config": {}},
        headers=clinician_a.headers,
    ).json()
    r = client.patch(
        f"/api/devices/{device['id']}", json={"name": name}, headers=clinician_a.headers
    )
    assert r.status_code == 422, r.text
    assert (
        client.get(f"/api/devices/{device['id']}", headers=clinician_a.headers).json()["name"]
        == "phone"
    )


def test_a_note_refuses_nul_but_keeps_line_breaks(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    sid = client.post(
        "/api/sessions",
        json={"subject_id": subject_a, "exercise": "cycling", "controller": "pi"},
        headers=clinician_a.headers,
    ).json()["id"]
    r = client.post(
        f"/api/sessions/{sid}/markers", json={"note": "a\x00b"}, headers=clinician_a.headers
    )
    assert r.status_code == 422 and "NUL" in r.json()["detail"][0]["msg"], r.text
    r = client.post(
        f"/api/sessions/{sid}/markers",
        json={"note": "felt dizzy\n\tstopped"},
        headers=clinician_a.headers,
    )
    assert r.status_code == 201 and r.json()["note"] == "felt dizzy\n\tstopped", r.text


# A NUL in a device config used to be stored (JSON), then quoted in a device alarm that
# PostgreSQL refused to store: the device_lost alarm was lost. Every string of a device
# config, keys included and at any depth, now refuses the C0 controls (tab too) and DEL.
_CONFIGS = [
    ({"url": "/dev/ttyUSB0\x00"}, "config.url"),
    ({"address": "AA:BB\tCC"}, "config.address"),
    ({"options": {"labels": ["ok", "bad\x1b[31m"]}}, "config.options.labels[1]"),
    ({"bad\x00key": 1}, "config has a key"),
    ({"x": "del\x7f"}, "config.x"),
]


@pytest.mark.parametrize(("config", "where"), _CONFIGS)
def test_a_device_config_with_a_control_character_is_422(
    client: TestClient, clinician_a: Account, config: dict[str, object], where: str
) -> None:
    h = clinician_a.headers
    r = client.post(
        "/api/devices", json={"kind": "ble", "name": "belt", "config": config}, headers=h
    )
    assert r.status_code == 422, r.text
    msg = r.json()["detail"][0]["msg"]
    assert msg.startswith("config: ") and where in msg and "control characters" in msg, msg
    device = client.post(
        "/api/devices", json={"kind": "ble", "name": "belt", "config": {}}, headers=h
    ).json()
    r = client.patch(f"/api/devices/{device['id']}", json={"config": config}, headers=h)
    assert r.status_code == 422 and where in r.json()["detail"][0]["msg"], r.text
    assert client.get(f"/api/devices/{device['id']}", headers=h).json()["config"] == {}


@pytest.mark.parametrize(("config", "where"), _CONFIGS)
def test_a_session_device_with_a_control_character_is_422(
    client: TestClient,
    clinician_a: Account,
    subject_a: int,
    config: dict[str, object],
    where: str,
) -> None:
    body = {
        "subject_id": subject_a,
        "exercise": "cycling",
        "device": {"kind": "simulated", **config},
    }
    r = client.post("/api/sessions", json=body, headers=clinician_a.headers)
    assert r.status_code == 422, r.text
    msg = r.json()["detail"][0]["msg"]
    assert where.replace("config", "device") in msg and "control characters" in msg, msg


def test_protocol_and_phase_names_and_emails_refuse_control_characters(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    phases = [
        {"name": "rest", "duration_s": 60},
        {"name": "ex\x00ercise", "duration_s": 600, "target_bpm": 100},
    ]
    good = {**phases[1], "name": "exercise"}
    body = {"subject_id": subject_a, "exercise": "cycling", "protocol": "custom"}
    r = client.post("/api/sessions", json={**body, "phases": phases}, headers=clinician_a.headers)
    assert r.status_code == 422 and "phases.1.name" in r.json()["detail"][0]["msg"], r.text
    r = client.post(
        "/api/sessions",
        json={**body, "protocol": "my\x00protocol", "phases": [phases[0], good]},
        headers=clinician_a.headers,
    )
    assert r.status_code == 422 and "protocol" in r.json()["detail"][0]["msg"], r.text
    # a failed login's e-mail goes into the audit log (JSON, which PostgreSQL's jsonb refuses
    # a NUL in): a 422 before that
    r = client.post("/api/auth/login", json={"email": "a\x00@b.org", "password": "x"})
    assert r.status_code == 422 and "email" in r.json()["detail"][0]["msg"], r.text


@pytest.mark.parametrize("note", ["esc\x1b[2J", "bell\x07", "del\x7f", "v\x0bt"])
def test_a_note_refuses_the_other_control_characters(
    client: TestClient, clinician_a: Account, subject_a: int, note: str
) -> None:
    sid = client.post(
        "/api/sessions",
        json={"subject_id": subject_a, "exercise": "cycling", "controller": "pi"},
        headers=clinician_a.headers,
    ).json()["id"]
    r = client.post(
        f"/api/sessions/{sid}/markers", json={"note": note}, headers=clinician_a.headers
    )
    assert r.status_code == 422, r.text
    assert "control characters other than tab and line breaks" in r.json()["detail"][0]["msg"]
