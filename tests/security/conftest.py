"""Fixtures of the security tests: the API fixtures, and a world of real objects.

The fixtures of ``tests/api/conftest.py`` (a real service app on a real SQLite file in
``tmp_path``, the TestClient with its lifespan, clinicians A and B, subject A) are imported
here so that the security tests use the same set-up as the API tests.

:func:`make_world` creates, through the API, one object of every kind a path id can name:
a subject, a registered websocket device, a *recorded* session (really run by the
simulator at 1000 times real time, then stopped, so that it has a control log and its
reports can be made), an alarm of that session, and a session that was only created. It
works with any client with ``post``/``get`` (the TestClient, or schemathesis' in-process
ASGI client).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker
from starlette.websockets import WebSocketDisconnect

from cardiopace.store.models import Alarm, AuditLogEntry
from tests.api import conftest as _api
from tests.api.conftest import SUBJECT_BODY, Account, bearer
from tests.support.waiting import wait_until

__all__ = ["SUBJECT_BODY", "Account", "World", "bearer", "make_world"]

# The fixtures of tests/api/conftest.py, found by pytest as attributes of this module.
_clean_env = _api._clean_env
secret_key = _api.secret_key
settings = _api.settings
app = _api.app
client = _api.client
db = _api.db
clinician_a = _api.clinician_a
clinician_b = _api.clinician_b
subject_a = _api.subject_a

# Rest (the 60 s minimum), then a phase that does not end before the session is stopped:
# at 1000 times real time a 10-s control tick takes 10 ms of wall time.
FAST_PHASES: list[dict[str, Any]] = [
    {"name": "rest", "duration_s": 60, "target_bpm": None},
    {"name": "exercise", "duration_s": 3600, "target_bpm": 105},
]


class HttpClient(Protocol):
    """What :func:`make_world` needs of a client (httpx2's TestClient and requests both fit)."""

    def post(self, url: str, **kwargs: Any) -> Any: ...

    def get(self, url: str, **kwargs: Any) -> Any: ...


@dataclass(frozen=True)
class World:
    """The objects of one clinician, by the path parameter that names each."""

    subject_id: int
    device_id: int
    device_token: str
    session_id: int  # recorded: ran, then stopped; has a control log and reports
    created_session_id: int  # created, never started
    share_token: str  # of the recorded session
    alarm_id: int  # of the recorded session

    def session_ids(self) -> list[int]:
        """The recorded session, then the created one."""
        return [self.session_id, self.created_session_id]

    def path_ids(self) -> dict[str, int]:
        """A value for every path parameter the API's routes take."""
        return {
            "subject_id": self.subject_id,
            "device_id": self.device_id,
            "session_id": self.session_id,
            "alarm_id": self.alarm_id,
        }


def _ok(response: Any, status: int = 200) -> Any:
    assert response.status_code == status, response.text
    return response.json()


def make_world(
    client: HttpClient, headers: dict[str, str], factory: sessionmaker[Session]
) -> World:
    """Create one object of each kind for the clinician of ``headers`` (see the module doc)."""
    subject_id = _ok(client.post("/api/subjects", json=SUBJECT_BODY, headers=headers), 201)["id"]
    device = _ok(
        client.post(
            "/api/devices",
            json={"kind": "websocket", "name": "phone", "config": {}},
            headers=headers,
        ),
        201,
    )
    body = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "custom",
        "phases": FAST_PHASES,
        "controller": "adaptive-hinf",
        "time_scale": 100,  # at 1000 a 3.7-s stall of a loaded machine ended the 61-min protocol
        "device": {"kind": "simulated", "subject": "S1"},
    }
    recorded = _ok(client.post("/api/sessions", json=body, headers=headers), 201)
    sid = recorded["id"]
    _ok(client.post(f"/api/sessions/{sid}/start", headers=headers))
    wait_until(
        lambda: _ok(client.get(f"/api/sessions/{sid}/log", headers=headers))["total"] >= 3,
        30.0,
        "three control-log rows",
    )
    _ok(client.post(f"/api/sessions/{sid}/stop", headers=headers))
    # short, so that a fuzzer that starts it does not record an hour of data
    short = {**body, "phases": [{**FAST_PHASES[0]}, {**FAST_PHASES[1], "duration_s": 60}]}
    created = _ok(client.post("/api/sessions", json=short, headers=headers), 201)
    with factory() as db:
        alarm = Alarm(session_id=sid, t=12.0, priority="high", kind="hr-ceiling", message="HR")
        db.add(alarm)
        db.commit()
        alarm_id = alarm.id
    return World(
        subject_id=subject_id,
        device_id=device["id"],
        device_token=device["token"],
        session_id=sid,
        created_session_id=created["id"],
        share_token=recorded["share_token"],
        alarm_id=alarm_id,
    )


AuditKey = tuple[int, str, str, str | None, str | None, int | None, str]


def audit_snapshot(factory: sessionmaker[Session]) -> dict[int, AuditKey]:
    """Every audit row by id: (id, who, action, object type, object id, clinician, time)."""
    with factory() as db:
        rows = db.scalars(sa.select(AuditLogEntry).order_by(AuditLogEntry.id)).all()
        return {
            r.id: (
                r.id,
                r.who,
                r.action,
                r.object_type,
                r.object_id,
                r.clinician_id,
                r.at.isoformat(),
            )
            for r in rows
        }


def refused(client: TestClient, url: str, **kwargs: Any) -> tuple[int, str]:
    """The close code and reason of a handshake the server must refuse.

    The server closes a refused handshake before ``accept``, so nothing of the session can
    have been sent; the TestClient reports that as :class:`WebSocketDisconnect` on
    connecting. An accepted socket fails the test, after its first message is read so that
    the failure says what was let through.
    """
    try:
        with client.websocket_connect(url, **kwargs) as ws:
            first = ws.receive_text()
            hang_up(ws)
    except WebSocketDisconnect as exc:
        return exc.code, str(exc.reason)
    pytest.fail(f"{url[:80]}: accepted, the first message was {first[:120]!r}")


def hang_up(ws: Any) -> None:
    """Close from the client and wait for the server's close, as a browser would."""
    ws.close(1000)
    while ws.receive()["type"] != "websocket.close":
        pass
