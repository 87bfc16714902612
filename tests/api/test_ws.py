"""Tests of the WebSockets (api/ws.py) on the whole service: who may open each socket, the
close code that says why a handshake is refused, and what malformed messages get."""

from __future__ import annotations

import contextlib
import json
import secrets
from collections.abc import Iterator
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session
from starlette.websockets import WebSocketDisconnect

from cardiopace.api.security import create_access_token
from cardiopace.api.ws import MAX_CLIENT_MESSAGE_BYTES
from cardiopace.devices.websocket import MAX_MESSAGE_BYTES
from cardiopace.runtime.bus import live_topic
from cardiopace.settings import Settings
from cardiopace.store.models import Marker
from tests.api.conftest import Account, audit_rows
from tests.support.waiting import wait_until

EVIL_ORIGIN = "https://evil.example"

# Tables a refused socket or a refused message must leave as they were.
_TABLES = ("sessions", "hr_samples", "rr_samples", "control_log", "markers", "alarms")


def _session(client: TestClient, account: Account, subject_id: int, **change: Any) -> Any:
    body = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "controller": "adaptive-hinf",
        "device": {"kind": "simulated", "subject": "S1", "time_scale": 60},
        **change,
    }
    response = client.post("/api/sessions", json=body, headers=account.headers)
    assert response.status_code == 201, response.text
    return response.json()


def _device(client: TestClient, account: Account) -> tuple[int, str]:
    response = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "phone", "config": {}},
        headers=account.headers,
    )
    assert response.status_code == 201, response.text
    return response.json()["id"], response.json()["token"]


@contextlib.contextmanager
def _live_device_session(
    client: TestClient, account: Account, subject_id: int
) -> Iterator[tuple[int, str, Any]]:
    """A started session fed by a new websocket device: ``(session id, device token, the
    session manager)``; stopped, and its runner gone, on the way out."""
    device_id, device_token = _device(client, account)
    sid = _session(client, account, subject_id, device=None, device_id=device_id)["id"]
    response = client.post(f"/api/sessions/{sid}/start", headers=account.headers)
    assert response.status_code == 200, response.text
    manager = client.app.state.manager  # type: ignore[attr-defined]
    try:
        yield sid, device_token, manager
    finally:
        response = client.post(f"/api/sessions/{sid}/stop", headers=account.headers)
        assert response.status_code == 200, response.text
        wait_until(
            lambda: manager.get(sid) is None, 10.0, "the stopped session to leave the manager"
        )


def _token(settings: Settings, account: Account) -> str:
    return create_access_token(settings, account.id)


def _refused(client: TestClient, url: str, **kwargs: Any) -> tuple[int, str]:
    """The close code and reason of a handshake the server must refuse."""
    try:
        with client.websocket_connect(url, **kwargs) as ws:
            first = ws.receive_text()
            _hang_up(ws)
    except WebSocketDisconnect as exc:
        return exc.code, str(exc.reason)
    pytest.fail(f"{url[:80]}: accepted, the first message was {first[:80]!r}")


def _hang_up(ws: Any) -> None:
    """Close from the client and wait for the server's close, as a browser would.

    Leaving ``websocket_connect`` while the endpoint still serves makes the TestClient
    cancel it, and that cancellation escapes the endpoint's ``_serve`` as a CancelledError.
    """
    ws.close(1000)
    while ws.receive()["type"] != "websocket.close":
        pass


def _snapshot(db: Session) -> dict[str, list[tuple[Any, ...]]]:
    db.expire_all()
    return {
        t: [tuple(r) for r in db.execute(sa.text(f"SELECT * FROM {t} ORDER BY id"))]
        for t in _TABLES
    }


@pytest.fixture
def setup(
    client: TestClient,
    settings: Settings,
    clinician_a: Account,
    clinician_b: Account,
    subject_a: int,
) -> dict[str, Any]:
    """Two sessions of clinician A (not started), a device of A, and every kind of token."""
    first = _session(client, clinician_a, subject_a)
    second = _session(client, clinician_a, subject_a)
    _, device_token = _device(client, clinician_a)
    return {
        "sid": first["id"],
        "share": first["share_token"],
        "other_share": second["share_token"],
        "device": device_token,
        "a": _token(settings, clinician_a),
        "b": _token(settings, clinician_b),
    }


# --- /ws/sessions/{id}/live ------------------------------------------------------------------


def test_live_refuses_every_token_but_the_owners(
    client: TestClient, setup: dict[str, Any], db: Session
) -> None:
    sid = setup["sid"]
    url = f"/ws/sessions/{sid}/live"
    before = _snapshot(db)
    audit_before = len(audit_rows(db))
    cases = {
        "no token": (url, 4401),
        "empty token": (f"{url}?token=", 4401),
        "garbage token": (f"{url}?token=garbage", 4401),
        "huge token": (f"{url}?token={'e' * 5000}", 4401),
        "share token": (f"{url}?token={setup['share']}", 4401),
        "device token": (f"{url}?token={setup['device']}", 4401),
        "forged share token": (f"{url}?token=cps_{secrets.token_urlsafe(32)}", 4401),
        "another clinician": (f"{url}?token={setup['b']}", 4404),
        "a missing session": (f"/ws/sessions/{sid + 1000}/live?token={setup['a']}", 4404),
    }
    failures = []
    for name, (target, code) in cases.items():
        got, reason = _refused(client, target)
        if got != code or not reason:
            failures.append((name, got, reason))
    assert failures == []
    assert _snapshot(db) == before
    assert len(audit_rows(db)) == audit_before  # a refused socket reads nothing


def test_live_refuses_a_foreign_origin_even_with_the_owners_token(
    client: TestClient, setup: dict[str, Any], settings: Settings
) -> None:
    url = f"/ws/sessions/{setup['sid']}/live?token={setup['a']}"
    code, reason = _refused(client, url, headers={"Origin": EVIL_ORIGIN})
    assert (code, reason) == (4403, "origin not allowed")
    for origin in ("null", settings.allowed_origins[0] + ".evil.example"):
        assert _refused(client, url, headers={"Origin": origin})[0] == 4403, origin
    # The same token from an allowed origin is accepted.
    with client.websocket_connect(url, headers={"Origin": settings.allowed_origins[0]}) as ws:
        assert ws.receive_json()["type"] == "backfill"
        _hang_up(ws)


def test_live_accepts_the_owner_with_a_backfill_first(
    client: TestClient, setup: dict[str, Any], db: Session, clinician_a: Account
) -> None:
    sid = setup["sid"]
    with client.websocket_connect(f"/ws/sessions/{sid}/live?token={setup['a']}") as ws:
        first = ws.receive_json()
        _hang_up(ws)
    assert first["type"] == "backfill"
    assert first["state"] == "created" and first["log"] == [] and first["markers"] == []
    assert first["session"] is None  # not running: no live snapshot
    (row,) = audit_rows(db, "session.live")
    assert (row.who, row.object_id) == (clinician_a.who, str(sid))


def test_live_carries_each_marker_once_it_is_stored(
    client: TestClient, setup: dict[str, Any], clinician_a: Account, db: Session
) -> None:
    """A page open on the session adds a marker put there by another tab (or, on a
    resume, by the runtime: ``tests/runtime/test_resume.py``) without a reload."""
    sid = setup["sid"]
    bus = client.app.state.manager.bus  # type: ignore[attr-defined]
    assert client.portal is not None
    # a subscription of the test's own, on the app's event loop: without the message the
    # test fails here, rather than wait for ever on the socket below
    sub = client.portal.call(bus.subscribe, live_topic(sid))
    with client.websocket_connect(f"/ws/sessions/{sid}/live?token={setup['a']}") as ws:
        assert ws.receive_json()["type"] == "backfill"
        response = client.post(
            f"/api/sessions/{sid}/markers", json={"note": "cramp"}, headers=clinician_a.headers
        )
        assert response.status_code == 201, response.text
        # published before the answer
        queued = client.portal.call(
            lambda: [sub.queue.get_nowait() for _ in range(sub.queue.qsize())]
        )
        client.portal.call(sub.close)
        assert [q["type"] for q in queued] == ["marker"], queued
        got = ws.receive_json()
        _hang_up(ws)
    posted = response.json()
    assert got == {"type": "marker", **posted}
    stored = db.scalars(sa.select(Marker).where(Marker.id == posted["id"])).one()
    assert (stored.session_id, stored.note, stored.author) == (sid, "cramp", clinician_a.who)
    # a socket opened later (a page that reconnects, after a resume say) has every marker
    # in its backfill, the runtime's too
    db.add(Marker(session_id=sid, t=-1.0, note="Resumed at 0:00", author="system"))
    db.commit()
    system = db.scalars(sa.select(Marker).where(Marker.author == "system")).one()
    with client.websocket_connect(f"/ws/sessions/{sid}/live?token={setup['a']}") as ws:
        backfill = ws.receive_json()
        _hang_up(ws)
    assert backfill["type"] == "backfill"
    assert backfill["markers"] == [
        {
            "type": "marker",
            "id": system.id,
            "t": -1.0,
            "note": "Resumed at 0:00",
            "author": "system",
        },
        got,
    ]


def test_live_closes_on_a_message_too_large(client: TestClient, setup: dict[str, Any]) -> None:
    with client.websocket_connect(f"/ws/sessions/{setup['sid']}/live?token={setup['a']}") as ws:
        assert ws.receive_json()["type"] == "backfill"
        ws.send_text("x" * MAX_CLIENT_MESSAGE_BYTES)  # the limit itself is fine (ignored)
        ws.send_text("x" * (MAX_CLIENT_MESSAGE_BYTES + 1))
        with pytest.raises(WebSocketDisconnect) as info:
            ws.receive_text()
    assert info.value.code == 1009


# --- /ws/sessions/{id}/cues ------------------------------------------------------------------


def test_cues_refuses_every_token_but_the_sessions_share_token(
    client: TestClient, setup: dict[str, Any], db: Session
) -> None:
    sid = setup["sid"]
    url = f"/ws/sessions/{sid}/cues"
    before = _snapshot(db)
    cases = {
        "no token": url,
        "garbage token": f"{url}?token=garbage",
        "huge share-shaped token": f"{url}?token=cps_{'e' * 5000}",
        "forged share token": f"{url}?token=cps_{secrets.token_urlsafe(32)}",
        "the owner's clinician token": f"{url}?token={setup['a']}",
        "another clinician's token": f"{url}?token={setup['b']}",
        "device token": f"{url}?token={setup['device']}",
        "another session's share token": f"{url}?token={setup['other_share']}",
        "a missing session": f"/ws/sessions/{sid + 1000}/cues?token={setup['share']}",
    }
    failures = []
    for name, target in cases.items():
        code, reason = _refused(client, target)
        if code != 4401 or "share token" not in reason:
            failures.append((name, code, reason))
    assert failures == []
    code, reason = _refused(
        client, f"{url}?token={setup['share']}", headers={"Origin": EVIL_ORIGIN}
    )
    assert (code, reason) == (4403, "origin not allowed")
    assert _snapshot(db) == before


def test_cues_accepts_the_share_token_with_a_hello_first(
    client: TestClient, setup: dict[str, Any]
) -> None:
    sid = setup["sid"]
    with client.websocket_connect(f"/ws/sessions/{sid}/cues?token={setup['share']}") as ws:
        first = ws.receive_json()
        _hang_up(ws)
    assert first == {"type": "hello", "session_id": sid}  # not running: no state yet


def test_cues_answers_malformed_commands_and_closes_on_a_huge_one(
    client: TestClient, setup: dict[str, Any], db: Session
) -> None:
    before = _snapshot(db)
    url = f"/ws/sessions/{setup['sid']}/cues?token={setup['share']}"
    with client.websocket_connect(url) as ws:
        assert ws.receive_json()["type"] == "hello"
        ws.send_text("this is not JSON")
        assert ws.receive_json() == {"type": "error", "message": "messages must be JSON"}
        for command in ('{"type": "faster"}', "[1, 2]", '"stop"', "null", '{"type": 5}'):
            ws.send_text(command)
            reply = ws.receive_json()
            assert reply["type"] == "error", command
            assert "the only command is" in reply["message"], command
        # Still open after all that: a stop of a session that does not run changes nothing.
        ws.send_text(json.dumps({"type": "stop"}))
        assert ws.receive_json() == {"type": "stopped"}
        ws.send_text("x" * 5000)
        with pytest.raises(WebSocketDisconnect) as info:
            ws.receive_text()
    assert info.value.code == 1009
    assert _snapshot(db) == before


# --- /ws/ingest ------------------------------------------------------------------------------


def test_ingest_refuses_every_token_but_a_device_token(
    client: TestClient, setup: dict[str, Any], db: Session
) -> None:
    before = _snapshot(db)
    cases = {
        "no token": "/ws/ingest",
        "garbage token": "/ws/ingest?token=garbage",
        "forged device token": f"/ws/ingest?token=cpd_{secrets.token_urlsafe(32)}",
        "huge device-shaped token": f"/ws/ingest?token=cpd_{'e' * 5000}",
        "clinician token": f"/ws/ingest?token={setup['a']}",
        "share token": f"/ws/ingest?token={setup['share']}",
    }
    failures = []
    for name, target in cases.items():
        code, reason = _refused(client, target)
        if code != 4401 or "device token" not in reason:
            failures.append((name, code, reason))
    assert failures == []
    code, reason = _refused(client, f"/ws/ingest?token={setup['device']}")
    assert (code, reason) == (4404, "no live session uses this device")
    code, _ = _refused(
        client, f"/ws/ingest?token={setup['device']}", headers={"Origin": EVIL_ORIGIN}
    )
    assert code == 4403
    assert _snapshot(db) == before


def test_ingest_a_resent_message_is_taken_once_and_raises_no_fault(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    """The phone resends a message whose answer was lost, with newer records added: the
    session receives each record once, and the resend is no device fault (it used to be
    dropped as out of order, with a ``device_fault`` alarm)."""
    # (no direct HR: a value stamped before the session's clock mapping is late by
    # itself, whatever the resend)
    acc = "[1.0, 0.1, -9.8, 0.4], [1.02, 0.2, -9.7, 0.3]"
    first = '{"type": "samples", "rr": [[1.0, 0.8], [1.8, 0.8]], "acc": [' + acc + "]}"
    resent = (
        '{"type": "samples", "rr": [[1.0, 0.8], [1.8, 0.8], [2.6, 0.8]],'
        ' "acc": [' + acc + ", [1.04, 0.1, -9.8, 0.4]]}"
    )
    with (
        _live_device_session(client, clinician_a, subject_a) as (sid, device_token, manager),
        client.websocket_connect(f"/ws/ingest?token={device_token}") as ws,
    ):
        ws.send_text(first)
        assert ws.receive_json() == {
            "type": "accepted",
            "accepted": 4,
            "duplicates": 0,
            "refused": 0,
        }
        ws.send_text(resent)
        assert ws.receive_json() == {
            "type": "accepted",
            "accepted": 2,
            "duplicates": 4,
            "refused": 0,
        }
        runner = manager.get(sid)
        assert runner is not None
        wait_until(
            lambda: runner.received["rr"] + runner.received["acc"] == 6,
            10.0,
            "the 6 R-R and ACC records at the runner",
        )
        assert (runner.received["rr"], runner.received["acc"]) == (3, 3)
        assert runner.rejected == {} and runner.faults == 0


def test_ingest_answers_accepted_only_for_records_already_committed(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    """The answer comes after the commit: the records it counts as accepted are in the
    database the moment it arrives (a server killed right after it loses none of them).
    Records the session refuses (here R-R beats stamped before the stream's last one)
    are counted as refused, not accepted, and are not stored."""
    n_rr = 0

    def stored(table: str) -> int:
        db.expire_all()
        return int(db.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one())

    with (
        _live_device_session(client, clinician_a, subject_a) as (_sid, device_token, _manager),
        client.websocket_connect(f"/ws/ingest?token={device_token}") as ws,
    ):
        rr_before, er_before = stored("rr_samples"), stored("er_samples")
        for k in range(5):
            beats = ", ".join(f"[{1.0 + 10 * k + 0.8 * i:.1f}, 0.8]" for i in range(10))
            ws.send_text(f'{{"type": "samples", "rr": [{beats}], "cadence": [[{k}, 1.2]]}}')
            reply = ws.receive_json()
            assert reply == {"type": "accepted", "accepted": 11, "duplicates": 0, "refused": 0}
            n_rr += 10
            # the cadence record is stored as ER at once, not at the next pipeline step
            assert (stored("rr_samples"), stored("er_samples")) == (
                rr_before + n_rr,
                er_before + k + 1,
            )
        # two beats behind the last one, one after it
        ws.send_text('{"type": "samples", "rr": [[2.0, 0.8], [3.0, 0.8], [60.0, 0.8]]}')
        reply = ws.receive_json()
        assert reply == {"type": "accepted", "accepted": 1, "duplicates": 0, "refused": 2}
        assert stored("rr_samples") == rr_before + n_rr + 1


def test_ingest_into_a_live_session_refuses_malformed_messages(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    with _live_device_session(client, clinician_a, subject_a) as (_sid, device_token, _manager):
        hr_before = len(_snapshot(db)["hr_samples"])
        with client.websocket_connect(f"/ws/ingest?token={device_token}") as ws:
            bad: list[tuple[str, str]] = [
                ("not JSON", "invalid-json"),
                ("[1, 2, 3]", "invalid-message"),
                ('{"type": "samples", "hr": [[1.0, "72"]]}', "invalid-message"),
                ('{"type": "samples", "hr": [[1.0, 720]]}', "invalid-sample"),
                ('{"type": "samples", "hr": [[-1.0, 72]]}', "invalid-sample"),
                ('{"type": "samples", "hr": [[1.0, NaN]]}', "invalid"),
                ('{"type": "samples", "watts": [[1.0, 90]]}', "invalid-message"),
                ('{"type": "samples", "hr": [[1.0, 72]], "x": ' + "1" * 5000 + "}", "invalid"),
                (
                    '{"type": "samples", "hr": [' + "[1.0, 72]," * 6000 + "[1.0, 72]]}",
                    "too-many-records",
                ),
                ("x" * (MAX_MESSAGE_BYTES + 1), "too-large"),
            ]
            for text, code in bad:
                ws.send_text(text)
                reply = ws.receive_json()
                assert reply["type"] == "error", (text[:60], reply)
                assert reply["code"].startswith(code), (text[:60], reply)
                assert reply["message"], text[:60]
            # A good message after all those is still accepted.
            ws.send_text('{"type": "samples", "hr": [[1.0, 72]], "rr": [[1.0, 0.83]]}')
            assert ws.receive_json() == {
                "type": "accepted",
                "accepted": 2,
                "duplicates": 0,
                "refused": 0,
            }
            # Repeated abuse closes the socket: after the 20th refused message in a row.
            refused = 0
            with pytest.raises(WebSocketDisconnect) as info:
                for _ in range(40):
                    ws.send_text("{")
                    assert ws.receive_json()["type"] == "error"
                    refused += 1
            assert (info.value.code, refused) == (1008, 20)
    # Stopped, so flushed: of all those messages only the good one's single HR value can
    # have been stored (the refused ones held thousands of records).
    assert len(_snapshot(db)["hr_samples"]) - hr_before <= 1


# --- binary frames ---------------------------------------------------------------------------


def test_live_and_cues_refuse_a_binary_frame_with_1003(
    client: TestClient, setup: dict[str, Any]
) -> None:
    for url, first in (
        (f"/ws/sessions/{setup['sid']}/live?token={setup['a']}", "backfill"),
        (f"/ws/sessions/{setup['sid']}/cues?token={setup['share']}", "hello"),
    ):
        with client.websocket_connect(url) as ws:
            assert ws.receive_json()["type"] == first
            ws.send_bytes(b"\x00\x01binary")
            reply = ws.receive_json()
            assert (reply["type"], reply["code"]) == ("error", "binary"), url
            with pytest.raises(WebSocketDisconnect) as info:
                ws.receive_text()
        assert info.value.code == 1003, url


def test_ingest_answers_a_binary_frame_and_closes_with_1003(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    # a binary frame crashed the handler (KeyError: 'text'): the socket dropped with 1006
    # and no reply
    with _live_device_session(client, clinician_a, subject_a) as (sid, device_token, _manager):
        with client.websocket_connect(f"/ws/ingest?token={device_token}") as ws:
            ws.send_text('{"type": "samples", "hr": [[1.0, 72]]}')
            assert ws.receive_json() == {
                "type": "accepted",
                "accepted": 1,
                "duplicates": 0,
                "refused": 0,
            }
            ws.send_bytes(b'{"type": "samples", "hr": [[2.0, 72]]}')
            reply = ws.receive_json()
            assert (reply["type"], reply["code"]) == ("error", "binary")
            assert "JSON text" in reply["message"]
            with pytest.raises(WebSocketDisconnect) as info:
                ws.receive_text()
            assert info.value.code == 1003
        # the device is gone for the session: a technical alarm says so
        wait_until(
            lambda: bool(
                db.execute(
                    sa.text(
                        "SELECT count(*) FROM alarms"
                        " WHERE session_id = :s AND kind = 'device_fault'"
                    ),
                    {"s": sid},
                ).scalar()
            ),
            10.0,
            "the device_fault alarm",
        )


def test_live_with_an_id_beyond_the_store_is_missing_not_a_server_error(
    client: TestClient, setup: dict[str, Any]
) -> None:
    # an id of 2^63 overflowed SQLite's INTEGER inside the handshake: an HTTP 500
    for sid in (2**53, 2**63, 2**64 + 1):
        code, _ = _refused(client, f"/ws/sessions/{sid}/live?token={setup['a']}")
        assert code == 4404, sid


def test_ingest_closes_with_4404_once_its_session_has_ended(
    client: TestClient, clinician_a: Account, subject_a: int
) -> None:
    """An ingest socket whose session was stopped answered every further message
    ``closed`` and stayed open until 20 of them; it now answers the first and closes."""
    device_id, device_token = _device(client, clinician_a)
    sid = _session(client, clinician_a, subject_a, device=None, device_id=device_id)["id"]
    assert client.post(f"/api/sessions/{sid}/start", headers=clinician_a.headers).status_code == 200
    manager = client.app.state.manager  # type: ignore[attr-defined]
    with client.websocket_connect(f"/ws/ingest?token={device_token}") as ws:
        ws.send_text('{"type": "samples", "rr": [[1.0, 0.8]]}')
        assert ws.receive_json()["type"] == "accepted"
        stop = client.post(f"/api/sessions/{sid}/stop", headers=clinician_a.headers)
        assert stop.status_code == 200, stop.text
        wait_until(lambda: manager.get(sid) is None, 10.0, "the stopped session's runner gone")
        ws.send_text('{"type": "samples", "rr": [[2.0, 0.8]]}')
        reply = ws.receive_json()
        assert (reply["type"], reply["code"]) == ("error", "closed"), reply
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_text()
        assert closed.value.code == 4404
