"""The kill campaign: ``kill -9`` of the server at 20 random moments of a simulated session,
10 on SQLite and 10 on PostgreSQL (each backend its own seeded moments).

On each backend a simulated session (time_scale 60) is started, and the server is killed at
a random moment; it is restarted, the session resumed, and the server killed again, 10
times, from the first seconds of rest into the controlled phases. After every kill:

- every raw sample the server announced as stored (its ``stored`` messages are sent after
  the commit, with ``synchronous=FULL`` on SQLite) is in the database;
- the database passes :func:`~cardiopace.store.db.check_integrity` (SQLite's
  ``integrity_check`` / PostgreSQL's ``amcheck``, and every foreign key);
- the restarted server marks the session interrupted and touches none of its data, and the
  session resumes.

At the end the session is stopped: its 10-s log has no tick twice, and the stop is audited
with who stopped it. The moments come from a fixed seed (printed), so a failure replays.
"""

from __future__ import annotations

import random
import time

import pytest

from cardiopace.store.db import check_integrity, make_engine
from tests.e2e.conftest import Reader, Server, login

pytestmark = pytest.mark.slow

KILLS = 10  # per backend: 20 moments in all
SEEDS = {"sqlite": 20261213, "postgresql": 20261214}
STREAMS = ("rr", "acc", "resp", "hr", "er")


def _counts(server: Server, sid: int) -> dict[str, int]:
    return {
        k: server.sql(f"SELECT count(*) FROM {k}_samples WHERE session_id = :sid", sid=sid)[0][0]
        for k in STREAMS
    }


def _integrity(server: Server) -> list[str]:
    engine = make_engine(server.db_url)
    try:
        return check_integrity(engine)
    finally:
        engine.dispose()


def test_kill9_at_random_moments_loses_nothing_acknowledged(any_db_server: Server) -> None:
    server = any_db_server
    seed = SEEDS["sqlite" if server.database_url is None else "postgresql"]
    rng = random.Random(seed)
    # wall seconds of running before each kill: the first ones fall before the first
    # flush (0.5 s) and before the first tick; at time_scale 60 the whole campaign runs
    # a quarter of the 35-min protocol and more
    moments = [rng.uniform(0.1, 4.0) for _ in range(KILLS)]
    print(f"\nkill campaign seed {seed}: moments (wall s) {[round(x, 2) for x in moments]}")
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": "Kill", "age": 50, "sex": "male", "mass_kg": 82.0, "height_cm": 176.0},
        expect=201,
    )
    sid = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "walking",
            # PI: the campaign is about the data; the H∞ path's resume and takeover are
            # covered by tests/e2e/test_cluster.py (and its worker would cost a second of
            # CPU at every one of the 20 restarts)
            "controller": "pi",
            "device": {"kind": "simulated", "subject": "S2", "time_scale": 60},
            "loop_on_at_start": True,
        },
        expect=201,
    )["id"]
    checked = 0
    max_t = 0.0
    for i, moment in enumerate(moments):
        live = Reader(f"{server.ws_base}/ws/sessions/{sid}/live?token={api.token}")
        live.start()
        assert live.connected.wait(20)
        action = "start" if i == 0 else "resume"
        assert api.post(f"/api/sessions/{sid}/{action}")["state"] == "running"
        time.sleep(moment)
        server.kill9()
        live.stop_flag.set()
        live.join(5)

        acked = [m["acknowledged"] for m in live.of("stored")]
        counts = _counts(server, sid)
        if acked:
            checked += 1
            for stream, n in acked[-1].items():
                assert counts[stream] >= n, (i, stream, counts[stream], n)
        assert _integrity(server) == [], i
        ticks = server.sql("SELECT max(t) FROM control_log WHERE session_id = :sid", sid=sid)
        max_t = max(max_t, float(ticks[0][0] or 0.0))

        server.start()
        # the token outlives the restart (one database, one key): no new login each time
        state = api.get(f"/api/sessions/{sid}")
        assert state["state"] == "interrupted", (i, state["state"])
        assert _counts(server, sid) == counts, i  # nothing touched by the restart

    # kills before a run's first acknowledged batch check integrity and the restart only;
    # half of them at least came later; the campaign got past the rest phase into the
    # controlled phases (how far depends on how fast the machine restarts the server)
    assert checked >= KILLS // 2, checked
    assert max_t > 300, max_t
    assert api.post(f"/api/sessions/{sid}/resume")["state"] == "running"
    time.sleep(1.0)
    assert api.post(f"/api/sessions/{sid}/stop")["state"] == "stopped"
    log = api.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")["items"]
    ticks = [r["tick"] for r in log]
    assert len(ticks) == len(set(ticks))  # every resumed run continued the tick numbers
    times = [r["t"] for r in log]
    assert times == sorted(times)
    # every resumed run went on from the cue in force: across each kill too, a cue rose
    # by at most 0.1 Hz a tick and fell by at most 0.5 Hz, unless HR went missing (rule 3
    # brings ER_T to the band's midpoint at once). The rest cues no cadence: the first cue
    # after it is the climb from rest, and free
    prev: float | None = None
    for r in log:
        if r["er_target"] is None:
            if r["reason"] != "tick_missed":  # a missed tick cues nothing and keeps the last
                prev = None
            continue
        if prev is not None:
            assert r["er_target"] <= prev + 0.1 + 1e-9, (r["t"], prev, r["er_target"])
            if r["reason"] != "hr_missing":
                assert r["er_target"] >= prev - 0.5 - 1e-9, (r["t"], prev, r["er_target"])
        prev = r["er_target"]
    # each resumed run replays from its last logged tick but stores no sample twice: one
    # row per stream and time, however many runs stored samples past their last tick
    for stream in STREAMS:
        twins = server.sql(
            f"SELECT t, count(*) FROM {stream}_samples WHERE session_id = :sid "
            "GROUP BY t HAVING count(*) > 1",
            sid=sid,
        )
        assert twins == [], (stream, twins[:5])
    who = server.sql(
        "SELECT who FROM audit_log WHERE action = 'session.stop' AND object_id = :sid",
        sid=str(sid),
    )
    assert who and who[-1][0].startswith("clinician:")
