"""A ``kill -9`` of the server mid-session, then a restart.

Every raw sample the server announced as stored (its ``stored`` messages are sent after
the commit, with ``synchronous=FULL``) must be in the database after the kill; the
database must pass ``PRAGMA integrity_check``; the restarted server marks the session
interrupted, with its data intact, and it can be resumed and then stopped.
"""

from __future__ import annotations

import sqlite3
import time

import pytest

from tests.e2e.conftest import Reader, Server, login

pytestmark = pytest.mark.slow


def _counts(db_file: object, sid: int) -> dict[str, int]:
    with sqlite3.connect(db_file) as db:  # type: ignore[arg-type]
        return {
            k: db.execute(
                f"SELECT count(*) FROM {k}_samples WHERE session_id = ?", (sid,)
            ).fetchone()[0]
            for k in ("rr", "acc", "resp", "hr", "er")
        }


def test_kill9_loses_nothing_acknowledged_and_session_resumes(server: Server) -> None:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Kill", "age": 50, "sex": "male", "mass_kg": 82.0, "height_cm": 176.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "walking",
            "controller": "adaptive-hinf",
            "device": {"kind": "simulated", "subject": "S2", "time_scale": 60},
            "loop_on_at_start": True,
        },
        expect=201,
    )
    sid = created["id"]
    live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
    live.start()
    assert live.connected.wait(20)
    api.post(f"/api/sessions/{sid}/start")
    # run into the warm-up (t > 300 s), past the first control ticks
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        ticks = live.of("tick")
        if ticks and ticks[-1]["t"] >= 400:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the session did not reach t = 400 s")
    server.kill9()
    live.stop_flag.set()
    live.join(5)
    acked = [m["acknowledged"] for m in live.of("stored")]
    assert acked, "no stored message before the kill"
    last = acked[-1]
    counts = _counts(server.db_file, sid)
    for stream, n in last.items():
        assert counts[stream] >= n, (stream, counts[stream], n)
    with sqlite3.connect(server.db_file) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        rows = db.execute(
            "SELECT count(*), max(t) FROM control_log WHERE session_id = ?", (sid,)
        ).fetchone()
    # a tick is published as it is computed and committed just after: the one seen last
    # (t >= 400 s) may not be in the file yet, the one before it is
    assert rows[0] >= 39 and rows[1] >= 390

    server.start()
    api = login(server)
    state = api.get(f"/api/sessions/{sid}")
    assert state["state"] == "interrupted"
    assert state["hr_rest"] is not None
    assert _counts(server.db_file, sid) == counts  # nothing touched by the restart
    resumed = api.post(f"/api/sessions/{sid}/resume")
    assert resumed["state"] == "running"
    time.sleep(1.5)  # 90 session seconds at time_scale 60
    stopped = api.post(f"/api/sessions/{sid}/stop")
    assert stopped["state"] == "stopped"
    log = api.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")["items"]
    ticks = [r["tick"] for r in log]
    assert len(ticks) == len(set(ticks))  # the resumed run continued the tick numbers
    assert max(r["t"] for r in log) > rows[1]
    # a stop while running is audited with who stopped it
    with sqlite3.connect(server.db_file) as db:
        who = db.execute(
            "SELECT who FROM audit_log WHERE action = 'session.stop' AND object_id = ?",
            (str(sid),),
        ).fetchall()
    assert who and who[-1][0].startswith("clinician:")
