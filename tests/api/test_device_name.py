"""The report names a session's registered device even after the device was deleted.

Found by an exploratory review: deleting a device (its row goes; the session keeps its
data and loses the link) turned a past report's "Phone" into "websocket".
"""

from __future__ import annotations

from fastapi.testclient import TestClient

from cardiopace.reports.model import _device
from cardiopace.store import models as m
from tests.api.conftest import Account


def test_a_deleted_device_keeps_its_name_in_the_report(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    headers = clinician_a.headers
    device = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "Phone ✓", "config": {}},
        headers=headers,
    ).json()
    made = client.post(
        "/api/sessions",
        json={
            "subject_id": subject_a,
            "exercise": "cycling",
            "protocol": "hr-thesis",
            "controller": "pi",
            "device_id": device["id"],
        },
        headers=headers,
    )
    assert made.status_code == 201, made.text
    sid = made.json()["id"]
    factory = client.app.state.sessionmaker  # type: ignore[attr-defined]
    with factory() as db:
        row = db.get(m.ExerciseSession, sid)
        assert row is not None
        assert _device(db, row).name == "Phone ✓"
    assert client.delete(f"/api/devices/{device['id']}", headers=headers).status_code == 204
    with factory() as db:
        row = db.get(m.ExerciseSession, sid)
        assert row is not None and row.device_id is None
        info = _device(db, row)
    assert (info.kind, info.name) == ("websocket", "Phone ✓ (deleted since)")
