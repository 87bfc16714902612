"""After a ``kill -9`` and a resume, every record a live device was told was accepted is
stored, on SQLite and on PostgreSQL.

Two ways lost them. The answer came before the commit, so the records of the last half
second before a kill had been answered ``accepted`` and were never stored. And a resumed
session's clock starts again from its last logged tick, before the last samples the killed
run stored: the skip of samples up to those (meant for the simulator, which replays from
the tick) also dropped a live websocket device's new records there, and the control ticks
acted on them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import pytest
from websockets.sync.client import connect

from tests.e2e.conftest import Api, Server, login

pytestmark = pytest.mark.slow

RATE_HZ = 2.0  # HR records per second, as a chest belt's app would send them


def _send_hr(
    server: Server, token: str, t0: float, seconds: float, then: Callable[[], None] = lambda: None
) -> tuple[int, float]:
    """Send HR at RATE_HZ for ``seconds`` of wall time, stamped on a device clock that
    reads ``t0`` at the start, as a belt's app would: each message carries the records
    due since the one before (one, unless an answer took longer than a beat). Then call
    ``then`` with the socket still open. The number of records answered accepted, and the
    next stamp."""
    accepted = 0
    t = t0
    with connect(f"{server.ws_base}/ws/ingest?token={token}", open_timeout=20) as ws:
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds:
            due = []
            while t <= t0 + elapsed:
                due.append([round(t, 3), 70 + (t % 7)])
                t += 1.0 / RATE_HZ
            if due:
                ws.send(json.dumps({"type": "samples", "hr": due}))
                reply = json.loads(ws.recv(timeout=20))
                assert reply["type"] == "accepted", reply
                assert (reply["duplicates"], reply["refused"]) == (0, 0), reply
                accepted += int(reply["accepted"])
            if t - t0 >= seconds:
                break  # at once to ``then``, the last answer just in
            time.sleep(max(0.0, t - t0 - (time.monotonic() - start)))
        then()
    return accepted, t


def _hr_rows(server: Server, sid: int) -> int:
    return int(server.sql("SELECT count(*) FROM hr_samples WHERE session_id = :s", s=sid)[0][0])


def _wait_stored(server: Server, sid: int, n: int, timeout: float = 20.0) -> int:
    deadline = time.monotonic() + timeout
    while (rows := _hr_rows(server, sid)) < n and time.monotonic() < deadline:
        time.sleep(0.2)
    return rows


def test_every_accepted_record_is_stored_after_a_kill_and_a_resume(
    any_db_server: Server,
) -> None:
    server = any_db_server
    api: Api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Belt", "age": 50, "sex": "female", "mass_kg": 64.0, "height_cm": 166.0},
        expect=201,
    )
    device: dict[str, Any] = api.post(
        "/api/devices", {"name": "phone", "kind": "websocket"}, expect=201
    )
    sid = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "controller": "pi",
            "device_id": device["id"],
        },
        expect=201,
    )["id"]
    token = device["token"]
    assert api.post(f"/api/sessions/{sid}/start")["state"] == "running"

    # the first run: past its first tick (t = 10 s), then killed the moment the last record
    # is answered, with samples stored past the tick
    first, t = _send_hr(server, token, 0.0, 14.0, then=server.kill9)
    assert _hr_rows(server, sid) == first
    ticks = server.sql("SELECT max(t) FROM control_log WHERE session_id = :s", s=sid)
    last_tick = float(ticks[0][0])
    last_sample = float(
        server.sql("SELECT max(t) FROM hr_samples WHERE session_id = :s", s=sid)[0][0]
    )
    assert last_sample > last_tick + 2, (last_tick, last_sample)

    server.start()
    assert api.post(f"/api/sessions/{sid}/resume")["state"] == "running"
    # the resumed clock starts at the last tick: these records fall before and after the
    # killed run's last stored sample, and every one of them is new
    second, _ = _send_hr(server, token, t, 8.0)
    assert _wait_stored(server, sid, first + second) == first + second
    resumed = server.sql(
        "SELECT count(*) FROM hr_samples WHERE session_id = :s AND t <= :t",
        s=sid,
        t=last_sample,
    )[0][0]
    assert resumed > first  # the overlap was stored, not skipped
    assert api.post(f"/api/sessions/{sid}/stop")["state"] == "stopped"
    assert _hr_rows(server, sid) == first + second
