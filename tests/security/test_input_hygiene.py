"""Text that no store takes is refused at the door, with a 422 naming the field.

The schemathesis campaign found a device name of one NUL character answered with a 500:
it passed validation, and SQLite's ``length()`` (which stops at a NUL) then failed the
name's CHECK constraint; PostgreSQL refuses a NUL in any text. Names now refuse control
characters and notes refuse NUL, on every backend alike.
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
