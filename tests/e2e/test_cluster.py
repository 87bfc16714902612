"""Two real ``cardiopace serve`` processes on one PostgreSQL and one Redis.

A session runs in exactly one process (its Redis lease); a clinician connected to the other
process sees it live, and commands given there reach the owner. After a ``kill -9`` of the
owner, the other process takes the session over within 15 s, resumes it from its last
logged tick, and no sample the dead owner acknowledged is lost.
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Iterator
from pathlib import Path

import httpx2
import pytest
import redis as redis_lib

from cardiopace.bench.servers import RedisServer
from tests.e2e.conftest import Reader, Server, create_clinician, free_port, login
from tests.support.waiting import wait_until

pytestmark = pytest.mark.slow

TAKEOVER_LIMIT_S = 15.0  # the bound


def _lease(r: redis_lib.Redis, sid: int) -> str | None:
    value = r.get(f"cardiopace:lease:{sid}")
    return value.decode() if isinstance(value, bytes) else None


@pytest.fixture
def pair(tmp_path: Path, pg_url: str, redis: RedisServer) -> Iterator[tuple[Server, Server]]:
    env = {
        "CARDIOPACE_REDIS_URL": redis.url,
        "CARDIOPACE_SECRET_KEY": secrets.token_urlsafe(48),
        "CARDIOPACE_LEASE_TTL_S": "8",
    }
    create_clinician(tmp_path / "a", database_url=pg_url)
    servers = [
        Server(tmp_path / name, free_port(), database_url=pg_url, extra_env=dict(env))
        for name in ("a", "b")
    ]
    try:
        for s in servers:
            s.start()
        yield servers[0], servers[1]
    finally:
        for s in servers:
            s.stop()


def test_two_processes_share_sessions_and_take_over_after_kill9(
    pair: tuple[Server, Server], redis: RedisServer
) -> None:
    a, b = pair
    r = redis_lib.Redis.from_url(redis.url)
    api_a = login(a)
    api_b = login(b)  # one database, one key: a token works on either process
    subject = api_a.post(
        "/api/subjects",
        {"name": "Cluster", "age": 45, "sex": "male", "mass_kg": 80.0, "height_cm": 178.0},
        expect=201,
    )
    sid = api_a.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "controller": "adaptive-hinf",
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 20},
        },
        expect=201,
    )["id"]
    live_a = Reader(f"{a.ws_base}/ws/sessions/{sid}/live?token={api_a.token}")
    live_b = Reader(f"{b.ws_base}/ws/sessions/{sid}/live?token={api_b.token}")
    live_a.start()
    live_b.start()
    assert live_a.connected.wait(20) and live_b.connected.wait(20)

    assert api_a.post(f"/api/sessions/{sid}/start")["state"] == "running"
    owner = _lease(r, sid)
    assert owner is not None
    # the session runs in exactly one process: starting it again anywhere is a conflict
    again = api_b.client.post(f"/api/sessions/{sid}/start")
    assert again.status_code == 409, again.text

    # the other process sees it live (through Redis) and forwards commands to the owner
    wait_until(lambda: live_b.of("samples"), 20, "samples on the non-owner's socket", interval=0.05)
    viewed = wait_until(
        lambda: (v := api_b.get(f"/api/sessions/{sid}"))["phase"] == "rest" and v,
        20,
        "the live view on the non-owner",
        interval=0.05,
    )
    assert viewed["state"] == "running"
    assert api_b.post(f"/api/sessions/{sid}/loop-on")["loop_on"] is True
    assert api_a.get(f"/api/sessions/{sid}")["loop_on"] is True
    wait_until(
        lambda: [t for t in live_b.of("tick") if t["t"] >= 100],
        30,
        "ticks on both sockets",
        interval=0.05,
    )
    seen_a = {t["tick"] for t in live_a.of("tick")}
    seen_b = {t["tick"] for t in live_b.of("tick")}
    assert seen_a and seen_b and len(seen_a & seen_b) >= 5

    # kill -9 the owner
    killed = a if owner == _owner_of(a, r, sid) else b
    survivor = b if killed is a else a
    api_s = api_b if survivor is b else api_a
    live_s = live_b if survivor is b else live_a
    live_k = live_a if killed is a else live_b
    acked = [m["acknowledged"] for m in live_k.of("stored")]
    assert acked, "no stored message before the kill"
    ticks_before = max(t["t"] for t in live_s.of("tick"))
    t_kill = time.monotonic()
    killed.kill9()
    live_k.stop_flag.set()

    new_owner = wait_until(
        lambda: (o := _lease(r, sid)) is not None and o != owner and o,
        TAKEOVER_LIMIT_S + 5,
        "the takeover",
        interval=0.05,
    )
    assert new_owner != owner
    wait_until(
        lambda: [t for t in live_s.of("tick") if t["t"] > ticks_before],
        TAKEOVER_LIMIT_S + 5,
        "a tick of the resumed session",
        interval=0.05,
    )
    took = time.monotonic() - t_kill
    print(f"\ntakeover after kill -9: new owner's first tick {took:.1f} s after the kill")
    assert took <= TAKEOVER_LIMIT_S, took

    # everything the dead owner acknowledged is stored
    last = acked[-1]
    for stream, n in last.items():
        [(count,)] = survivor.sql(
            f"SELECT count(*) FROM {stream}_samples WHERE session_id = :sid", sid=sid
        )
        assert count >= n, (stream, count, n)
    assert survivor.sql("SELECT state FROM sessions WHERE id = :sid", sid=sid) == [("running",)]

    stopped = api_s.post(f"/api/sessions/{sid}/stop")
    assert stopped["state"] == "stopped"
    log = api_s.get(f"/api/sessions/{sid}/log?offset=0&limit=5000")["items"]
    ticks = [row["tick"] for row in log]
    assert len(ticks) == len(set(ticks))  # the takeover continued the tick numbers
    # and its timeline says so, where it went on (the report shows markers)
    notes = survivor.sql("SELECT note, author FROM markers WHERE session_id = :sid", sid=sid)
    assert len(notes) == 1 and notes[0][1] == "system", notes
    assert notes[0][0].startswith("Taken over at ") and "by another server process" in notes[0][0]
    assert _lease(r, sid) is None  # released at the end
    with httpx2.Client(timeout=10) as c:
        assert c.get(f"{survivor.base}/api/health").status_code == 200


def _owner_of(server: Server, r: redis_lib.Redis, sid: int) -> str | None:
    """The instance id of ``server`` if it owns ``sid``: instance ids carry the pid."""
    owner = _lease(r, sid)
    assert server.proc is not None
    return owner if owner is not None and f"-{server.proc.pid}-" in owner else None


def test_a_graceful_shutdown_hands_the_sessions_over(
    pair: tuple[Server, Server], redis: RedisServer
) -> None:
    a, b = pair
    r = redis_lib.Redis.from_url(redis.url)
    api_a, api_b = login(a), login(b)
    subject = api_a.post(
        "/api/subjects",
        {"name": "Handover", "age": 60, "sex": "female", "mass_kg": 62.0, "height_cm": 160.0},
        expect=201,
    )
    sid = api_a.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "walking",
            "controller": "pi",
            "device": {"kind": "simulated", "subject": "S2", "time_scale": 20},
        },
        expect=201,
    )["id"]
    api_a.post(f"/api/sessions/{sid}/start")
    owner = _lease(r, sid)
    assert owner is not None and _owner_of(a, r, sid) == owner
    live_b = Reader(f"{b.ws_base}/ws/sessions/{sid}/live?token={api_b.token}")
    live_b.start()
    assert live_b.connected.wait(20)
    wait_until(lambda: live_b.of("tick"), 20, "a tick through the other process", interval=0.05)
    t_stop = time.monotonic()
    a.stop()  # SIGTERM: uvicorn shuts down gracefully
    assert a.proc is not None and a.proc.returncode is not None
    # the lease was released, not left to expire: the next scan (every ttl/4 = 2 s) adopts it
    new_owner = wait_until(lambda: _owner_of(b, r, sid), 10, "the handover", interval=0.05)
    assert new_owner != owner
    assert time.monotonic() - t_stop < 8.0  # sooner than a dead owner's lease expiry
    # never marked interrupted: the session went on, with no end announced to its viewers
    assert b.sql("SELECT state FROM sessions WHERE id = :sid", sid=sid) == [("running",)]
    assert not [m for m in live_b.of("end")]
    last = max(t["t"] for t in live_b.of("tick"))
    wait_until(
        lambda: max(t["t"] for t in live_b.of("tick")) > last,
        20,
        "ticks after the handover",
        interval=0.05,
    )
    assert api_b.post(f"/api/sessions/{sid}/stop")["state"] == "stopped"


def test_a_phone_connected_to_the_other_process_feeds_the_session(
    pair: tuple[Server, Server], redis: RedisServer, pg_url: str
) -> None:
    """A phone behind a load balancer may reach the process that does not run its
    session: that process relays each message to the owner, which answers as a local
    ingest would (accepted counts, errors), and the samples are stored."""
    import sqlalchemy as sa
    from websockets.sync.client import connect

    a, b = pair
    r = redis_lib.Redis.from_url(redis.url)
    api_a = login(a)
    subject = api_a.post(
        "/api/subjects",
        {"name": "Phone", "age": 45, "sex": "male", "mass_kg": 80.0, "height_cm": 178.0},
        expect=201,
    )
    device = api_a.post(
        "/api/devices", {"kind": "websocket", "name": "phone", "config": {}}, expect=201
    )
    sid = api_a.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "controller": "adaptive-hinf",
            "device": None,
            "device_id": device["id"],
        },
        expect=201,
    )["id"]
    assert api_a.post(f"/api/sessions/{sid}/start")["state"] == "running"
    other = b if _owner_of(a, r, sid) is not None else a
    assert _owner_of(other, r, sid) is None  # the phone talks to the non-owner

    n = 8
    replies = []
    with connect(f"{other.ws_base}/ws/ingest?token={device['token']}") as ws:
        for i in range(n):
            t = 1.0 + i
            ws.send(json.dumps({"type": "samples", "hr": [[t, 72 + i]], "rr": [[t, 0.83]]}))
            replies.append(json.loads(ws.recv(timeout=10)))
        # the owner's checks answer through the relay: an invalid sample is refused
        ws.send(json.dumps({"type": "samples", "hr": [[20.0, 720]]}))
        bad = json.loads(ws.recv(timeout=10))
    assert replies == [{"type": "accepted", "accepted": 2, "duplicates": 0, "refused": 0}] * n
    assert bad["type"] == "error" and bad["code"].startswith("invalid-sample"), bad

    engine = sa.create_engine(pg_url)
    try:

        def stored() -> tuple[int, int]:
            with engine.connect() as db:
                hr = db.execute(
                    sa.text("SELECT count(*) FROM hr_samples WHERE session_id = :s"), {"s": sid}
                ).scalar_one()
                rr = db.execute(
                    sa.text("SELECT count(*) FROM rr_samples WHERE session_id = :s"), {"s": sid}
                ).scalar_one()
            return int(hr), int(rr)

        # every accepted record is stored by the owner (the writer flushes every second)
        wait_until(
            lambda: stored()[1] == n, 15, "the relayed R-R records in the store", interval=0.05
        )

        # the closed socket reached the owner as a device fault
        def disconnected() -> bool:
            with engine.connect() as db:
                return bool(
                    db.execute(
                        sa.text(
                            "SELECT count(*) FROM alarms WHERE session_id = :s"
                            " AND kind = 'device_fault' AND message LIKE '%disconnected%'"
                        ),
                        {"s": sid},
                    ).scalar_one()
                )

        wait_until(
            disconnected,
            15,
            "the owner's device_fault alarm for the closed socket",
            interval=0.05,
        )
    finally:
        engine.dispose()
        api_a.post(f"/api/sessions/{sid}/stop")
