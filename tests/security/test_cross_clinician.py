"""Every route and socket that names an object, tried with another clinician's token (#8).

The routes are enumerated from ``app.routes`` (through FastAPI's route contexts, so routes
of included routers count), and each route with a path parameter must have an entry in
:data:`ID_ROUTES`, :data:`PUBLIC_PAGES` or :data:`WS_ROUTES`: a new route makes
:func:`test_every_route_with_a_parameter_is_covered` fail until it is added here.

For each HTTP route, clinician A's real objects (:func:`tests.security.conftest.make_world`)
are named in the path, with a body that passes validation so that the request reaches the
ownership check, and the request is sent:

- with clinician B's token: a 404 ``"<object> not found"``, the same answer as for an id
  that does not exist, and nothing of A's in it;
- with no token: a 401;
- then with A's token, to prove that the ids were A's real objects (no 404, no 401).

Neither B's attempts nor the anonymous ones may change a row or write an audit row (the
service audits only what a clinician did to their own objects). The sockets are refused
before ``accept`` with the codes of :mod:`cardiopace.api.ws`: 4404 for B's token on A's live
view, 4401 for B's tokens on the share- and device-token sockets, 4404 for B's device
token while A's session ingests from A's device.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.routing import APIRoute, APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.routing import Mount

from cardiopace.api.security import create_access_token
from cardiopace.settings import Settings
from tests.security.conftest import (
    Account,
    World,
    audit_snapshot,
    hang_up,
    make_world,
    refused,
)
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow

GAS_CSV = b"t_s,vo2_ml_min_kg\n130,12.0\n133,12.5\n136,13.0\n"


@dataclass(frozen=True)
class Call:
    """How to call one route on A's objects, and what it names."""

    what: str  # the 404's object: "subject", "device", "session"
    json: dict[str, Any] | None = None
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)


_SESSION = Call("session")
ID_ROUTES: dict[tuple[str, str], Call] = {
    ("GET", "/api/subjects/{subject_id}"): Call("subject"),
    ("PATCH", "/api/subjects/{subject_id}"): Call("subject", json={"name": "Renamed by B"}),
    ("DELETE", "/api/subjects/{subject_id}"): Call("subject"),
    ("GET", "/api/subjects/{subject_id}/sessions"): Call("subject"),
    ("GET", "/api/subjects/{subject_id}/models"): Call("subject"),
    ("GET", "/api/devices/{device_id}"): Call("device"),
    ("PATCH", "/api/devices/{device_id}"): Call("device", json={"name": "Renamed by B"}),
    ("DELETE", "/api/devices/{device_id}"): Call("device"),
    ("POST", "/api/devices/{device_id}/token"): Call("device"),
    ("GET", "/api/sessions/{session_id}"): _SESSION,
    ("GET", "/api/sessions/{session_id}/log"): _SESSION,
    ("POST", "/api/sessions/{session_id}/start"): _SESSION,
    ("POST", "/api/sessions/{session_id}/resume"): _SESSION,
    ("POST", "/api/sessions/{session_id}/stop"): _SESSION,
    ("POST", "/api/sessions/{session_id}/loop-on"): _SESSION,
    ("POST", "/api/sessions/{session_id}/loop-off"): _SESSION,
    ("POST", "/api/sessions/{session_id}/markers"): Call("session", json={"note": "B was here"}),
    ("POST", "/api/sessions/{session_id}/alarms/{alarm_id}/ack"): _SESSION,
    ("POST", "/api/sessions/{session_id}/share-token"): _SESSION,
    ("POST", "/api/sessions/{session_id}/vo2-measurements"): Call(
        "session", content=GAS_CSV, headers={"Content-Type": "text/csv"}
    ),
    ("GET", "/api/sessions/{session_id}/vo2-measurements"): _SESSION,
    ("POST", "/api/sessions/{session_id}/identify"): _SESSION,
    ("GET", "/api/sessions/{session_id}/report.html"): _SESSION,
    ("GET", "/api/sessions/{session_id}/report.pdf"): _SESSION,
    ("GET", "/api/sessions/{session_id}/report.csv.zip"): _SESSION,
    ("GET", "/api/sessions/{session_id}/report.tcx"): _SESSION,
}
"""Every HTTP API route with a path id, and how to reach its ownership check."""

PUBLIC_PAGES = {
    # api/pages.py: static HTML that carries no data (each page fetches through the API
    # with its own credentials), the same bytes for any id or token and for anyone
    ("GET", "/sessions/{session_id}"),
    ("GET", "/cue/{token}"),
    ("GET", "/sensor/{token}"),
}
STATIC_MOUNTS = {"/static"}  # the frontend's files (CSS, ES modules): public, no data

WS_ROUTES = {
    "/ws/sessions/{session_id}/live",
    "/ws/sessions/{session_id}/cues",
    "/ws/cues",
    "/ws/ingest",
}
"""Every WebSocket route (each takes a token; tested in test_sockets_refuse_...)."""

# Tables that B's and anonymous attempts must leave as they were.
TABLES = (
    "clinicians",
    "subjects",
    "devices",
    "sessions",
    "alarms",
    "markers",
    "control_log",
    "hr_samples",
    "personal_models",
    "vo2_measurements",
)


def _route_table(app: FastAPI) -> tuple[set[tuple[str, str]], set[str], set[str]]:
    """(method, path) of HTTP routes with a path parameter, mounts, and WebSocket paths."""
    http: set[tuple[str, str]] = set()
    mounts: set[str] = set()
    sockets: set[str] = set()
    for ctx in iter_route_contexts(app.routes):
        route = ctx.original_route
        path = ctx.path_format or ctx.path or ""
        if isinstance(route, APIWebSocketRoute):
            sockets.add(path)
        elif isinstance(route, Mount):
            mounts.add(ctx.path or "")
        elif isinstance(route, APIRoute):
            if "{" in path:
                http |= {(m, path) for m in route.methods}
        else:
            # a plain Starlette route (the docs): must have no parameters
            assert "{" not in path, f"unexpected route {route!r}"
    return http, mounts, sockets


def test_every_route_with_a_parameter_is_covered(app: FastAPI) -> None:
    http, mounts, sockets = _route_table(app)
    assert http == set(ID_ROUTES) | PUBLIC_PAGES, "a route with a parameter is not covered"
    assert mounts == STATIC_MOUNTS
    assert sockets == WS_ROUTES
    assert len(http) >= 25  # the enumeration really found the included routers


def _url(path: str, world: World, **change: int) -> str:
    ids = {**world.path_ids(), **change}
    return path.format(**ids)


def _rows(db: Session) -> dict[str, list[tuple[Any, ...]]]:
    db.expire_all()
    return {
        t: [tuple(r) for r in db.execute(sa.text(f"SELECT * FROM {t} ORDER BY id"))] for t in TABLES
    }


def _send(client: TestClient, method: str, url: str, call: Call, headers: dict[str, str]) -> Any:
    return client.request(
        method,
        url,
        json=call.json,
        content=call.content,
        headers={**call.headers, **headers},
    )


def _json(response: Any) -> Any:
    """The JSON body, or the start of the text of a body that is not JSON."""
    try:
        return response.json()
    except ValueError:
        return response.text[:200]


@pytest.fixture
def world(client: TestClient, clinician_a: Account, clinician_b: Account, app: FastAPI) -> World:
    # B owns objects too, so that a mix-up of ids between clinicians would show
    make_world(client, clinician_b.headers, app.state.sessionmaker)
    mine = make_world(client, clinician_a.headers, app.state.sessionmaker)
    # A's data that must never appear in an answer to B
    response = client.patch(
        f"/api/subjects/{mine.subject_id}",
        json={"name": SECRET_NAME},
        headers=clinician_a.headers,
    )
    assert response.status_code == 200, response.text
    response = client.post(
        f"/api/sessions/{mine.session_id}/markers",
        json={"note": SECRET_NOTE},
        headers=clinician_a.headers,
    )
    assert response.status_code == 201, response.text
    return mine


SECRET_NAME = "Zelda Quixotic-Secretname"
SECRET_NOTE = "confidential marker of clinician A"


def test_another_clinicians_ids_are_404_and_no_token_is_401_on_every_route(
    client: TestClient,
    app: FastAPI,
    world: World,
    clinician_a: Account,
    clinician_b: Account,
    db: Session,
) -> None:
    before, audit_before = _rows(db), audit_snapshot(app.state.sessionmaker)
    secrets_of_a = (SECRET_NAME, SECRET_NOTE, world.share_token, world.device_token)
    failures: list[tuple[str, str, Any]] = []
    # deletions last: A's own confirmation calls below must not remove what others need
    routes = sorted(ID_ROUTES.items(), key=lambda item: item[0][0] == "DELETE")
    for (method, path), call in routes:
        url = _url(path, world)
        as_b = _send(client, method, url, call, clinician_b.headers)
        expected = {"detail": f"{call.what} not found"}
        if (as_b.status_code, _json(as_b)) != (404, expected):
            failures.append((method, path, ("as B", as_b.status_code, as_b.text[:200])))
        if any(s in as_b.text for s in secrets_of_a):
            failures.append((method, path, "B's answer holds A's data"))
        # an id that exists nowhere gives B exactly the same answer
        missing = _url(path, world, **{k: v + 10_000 for k, v in world.path_ids().items()})
        as_b_missing = _send(client, method, missing, call, clinician_b.headers)
        if (as_b_missing.status_code, _json(as_b_missing)) != (404, expected):
            failures.append((method, path, ("missing", as_b_missing.status_code)))
        anonymous = _send(client, method, url, call, {})
        if anonymous.status_code != 401 or any(s in anonymous.text for s in secrets_of_a):
            failures.append((method, path, ("no token", anonymous.status_code)))
    assert failures == []
    assert _rows(db) == before, "B's or an anonymous attempt changed a row"
    assert audit_snapshot(app.state.sessionmaker) == audit_before, (
        "B's or an anonymous attempt was written to the audit log"
    )

    # the same requests with A's token reach A's objects: the ids above were real
    for (method, path), call in routes:
        as_a = _send(client, method, _url(path, world), call, clinician_a.headers)
        if as_a.status_code in (401, 404):
            failures.append((method, path, ("as A", as_a.status_code, as_a.text[:200])))
    assert failures == []


def test_ids_in_a_body_are_checked_too(
    client: TestClient, world: World, clinician_b: Account, db: Session
) -> None:
    before = _rows(db)
    body = {
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "device": {"kind": "simulated", "subject": "S1"},
    }
    mine = client.post("/api/subjects", json={**_SUBJECT_B}, headers=clinician_b.headers)
    assert mine.status_code == 201, mine.text
    cases = [
        ({**body, "subject_id": world.subject_id}, "subject"),
        (
            {
                "exercise": "cycling",
                "subject_id": mine.json()["id"],
                "device_id": world.device_id,
            },
            "device",
        ),
    ]
    for payload, what in cases:
        response = client.post("/api/sessions", json=payload, headers=clinician_b.headers)
        assert (response.status_code, response.json()) == (404, {"detail": f"{what} not found"})
    after = _rows(db)
    assert after["sessions"] == before["sessions"]


_SUBJECT_B = {"name": "B's subject", "age": 50, "sex": "male", "mass_kg": 80, "height_cm": 180}


def test_public_pages_carry_no_data_and_ignore_the_id(
    client: TestClient, world: World, clinician_b: Account
) -> None:
    for _, path in sorted(PUBLIC_PAGES):
        own = path.format(session_id=world.session_id, token=world.share_token)
        other = path.format(session_id=world.session_id + 10_000, token="cps_nothing")
        answers = [
            client.get(own, headers=clinician_b.headers),
            client.get(own),
            client.get(other),
        ]
        assert {a.status_code for a in answers} == {200}, path
        assert len({a.content for a in answers}) == 1, f"{path}: the page depends on the id"
        for secret in (SECRET_NAME, SECRET_NOTE, world.device_token):
            assert secret not in answers[0].text, path


def test_sockets_refuse_another_clinicians_tokens(
    client: TestClient,
    settings: Settings,
    world: World,
    clinician_a: Account,
    clinician_b: Account,
    app: FastAPI,
    db: Session,
) -> None:
    b_world = make_world(client, clinician_b.headers, app.state.sessionmaker)
    token_a = create_access_token(settings, clinician_a.id)
    token_b = create_access_token(settings, clinician_b.id)
    sid = world.session_id
    before, audit_before = _rows(db), audit_snapshot(app.state.sessionmaker)
    cases: dict[str, tuple[str, int]] = {
        "live, B's token": (f"/ws/sessions/{sid}/live?token={token_b}", 4404),
        "live, no token": (f"/ws/sessions/{sid}/live", 4401),
        "cues, B's clinician token": (f"/ws/sessions/{sid}/cues?token={token_b}", 4401),
        "cues, B's share token": (f"/ws/sessions/{sid}/cues?token={b_world.share_token}", 4401),
        "cues, no token": (f"/ws/sessions/{sid}/cues", 4401),
        "cues by token, B's clinician token": (f"/ws/cues?token={token_b}", 4401),
        "cues by token, no token": ("/ws/cues", 4401),
        "ingest, B's clinician token": (f"/ws/ingest?token={token_b}", 4401),
        "ingest, no token": ("/ws/ingest", 4401),
    }
    failures = []
    for name, (url, code) in cases.items():
        got, reason = refused(client, url)
        if got != code or not reason:
            failures.append((name, got, reason))
    assert failures == []
    assert _rows(db) == before
    assert audit_snapshot(app.state.sessionmaker) == audit_before
    # and the owner's credentials open them (the urls above named real objects)
    with client.websocket_connect(f"/ws/sessions/{sid}/live?token={token_a}") as ws:
        first = ws.receive_json()
        hang_up(ws)
    assert first["type"] == "backfill" and first["log"], "A's live view holds A's log"
    with client.websocket_connect(f"/ws/sessions/{sid}/cues?token={world.share_token}") as ws:
        assert ws.receive_json() == {"type": "hello", "session_id": sid}
        hang_up(ws)


def test_another_clinicians_device_cannot_feed_a_live_session(
    client: TestClient, clinician_a: Account, clinician_b: Account, app: FastAPI, db: Session
) -> None:
    """While A's session ingests from A's device, B's device token is refused (4404: no live
    session uses B's device) and A's token for the device is the only way in."""
    factory = app.state.sessionmaker
    b_world = make_world(client, clinician_b.headers, factory)
    a_world = make_world(client, clinician_a.headers, factory)
    body = {
        "subject_id": a_world.subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "device_id": a_world.device_id,
    }
    response = client.post("/api/sessions", json=body, headers=clinician_a.headers)
    assert response.status_code == 201, response.text
    sid = response.json()["id"]
    assert client.post(f"/api/sessions/{sid}/start", headers=clinician_a.headers).is_success
    manager = app.state.manager
    try:
        wait_until(lambda: manager.get(sid) is not None, 30.0, "A's session to run")
        hr_before = _rows(db)["hr_samples"]
        forged = f"cpd_{secrets.token_urlsafe(32)}"
        for token, code in ((b_world.device_token, 4404), (forged, 4401)):
            got, _ = refused(client, f"/ws/ingest?token={token}")
            assert got == code
        assert _rows(db)["hr_samples"] == hr_before
        with client.websocket_connect(f"/ws/ingest?token={a_world.device_token}") as ws:
            ws.send_text('{"type": "samples", "hr": [[1.0, 72]]}')
            assert ws.receive_json() == {
                "type": "accepted",
                "accepted": 1,
                "duplicates": 0,
                "refused": 0,
            }
            # (ingest answers a client's close by returning, without a close of its own)
    finally:
        response = client.post(f"/api/sessions/{sid}/stop", headers=clinician_a.headers)
        assert response.status_code == 200, response.text
        wait_until(lambda: manager.get(sid) is None, 30.0, "A's session to stop")
