"""After a ``kill -9`` and a resume, every record a live device was told was accepted is
stored, on SQLite and on PostgreSQL.

A resumed session's clock starts again from its last logged tick, before the last samples
the killed run stored. The skip of samples up to those (meant for the simulator, which
replays from the tick) also dropped a live websocket device's new records there: they were
answered ``accepted``, never stored, and the control ticks acted on them.
"""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
from websockets.sync.client import connect

from tests.e2e.conftest import Api, Server, login

pytestmark = pytest.mark.slow

RATE_HZ = 2.0  # HR records per second, as a chest belt's app would send them


def _send_hr(server: Server, token: str, t0: float, seconds: float) -> tuple[int, float]:
    """Send HR at RATE_HZ, stamped on the device's clock from ``t0``, in real time; the
    number of records answered accepted, and the next stamp."""
    accepted = 0
    t = t0
    with connect(f"{server.ws_base}/ws/ingest?token={token}", open_timeout=20) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ws.send(json.dumps({"type": "samples", "hr": [[round(t, 3), 70 + (t % 7)]]}))
            while True:  # the answer, past any "stored" notice
                reply = json.loads(ws.recv(timeout=20))
                if reply["type"] != "stored":
                    break
            assert reply["type"] == "accepted", reply
            assert reply["duplicates"] == 0, reply
            accepted += int(reply["accepted"])
            t += 1.0 / RATE_HZ
            time.sleep(1.0 / RATE_HZ)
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

    # the first run: past its first tick (t = 10 s), then killed with samples stored past it
    first, t = _send_hr(server, token, 0.0, 14.0)
    assert _wait_stored(server, sid, first) == first
    ticks = server.sql("SELECT max(t) FROM control_log WHERE session_id = :s", s=sid)
    last_tick = float(ticks[0][0])
    last_sample = float(
        server.sql("SELECT max(t) FROM hr_samples WHERE session_id = :s", s=sid)[0][0]
    )
    assert last_sample > last_tick + 2, (last_tick, last_sample)
    server.kill9()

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
