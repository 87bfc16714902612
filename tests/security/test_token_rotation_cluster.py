"""A rotation in one server process closes the old sockets open on another (Redis bus).

Two real ``cardiopace serve`` processes on one PostgreSQL and one Redis, as in
``tests/e2e/test_cluster.py``: the phone and the cue screen talk to the process that does not
run the session, and the tokens are rotated through the one that does.
"""

from __future__ import annotations

import json
import time

import pytest
import redis as redis_lib
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from cardiopace.bench.servers import RedisServer
from tests.e2e.conftest import Server, login
from tests.e2e.test_cluster import _owner_of
from tests.e2e.test_cluster import pair as pair  # the two-process fixture

pytestmark = pytest.mark.slow


def _close_code(ws: object) -> int:
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            message = json.loads(ws.recv(timeout=15))  # type: ignore[attr-defined]
        except ConnectionClosed as exc:
            assert exc.rcvd is not None
            return int(exc.rcvd.code)
        assert message.get("type") != "accepted", message
    pytest.fail("the old socket stayed open")


def test_rotation_on_one_process_closes_the_sockets_on_the_other(
    pair: tuple[Server, Server], redis: RedisServer
) -> None:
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
    created = api_a.post(
        "/api/sessions",
        {"subject_id": subject["id"], "exercise": "cycling", "device_id": device["id"]},
        expect=201,
    )
    sid = created["id"]
    assert api_a.post(f"/api/sessions/{sid}/start")["state"] == "running"
    owner, other = (a, b) if _owner_of(a, r, sid) is not None else (b, a)
    api_owner = login(owner)
    try:
        with (
            connect(f"{other.ws_base}/ws/ingest?token={device['token']}") as ingest,
            connect(f"{other.ws_base}/ws/cues?token={created['share_token']}") as cues,
        ):
            assert json.loads(cues.recv(timeout=10))["type"] == "hello"
            ingest.send(json.dumps({"type": "samples", "hr": [[1.0, 72]]}))
            assert json.loads(ingest.recv(timeout=10))["type"] == "accepted"
            api_owner.post(f"/api/devices/{device['id']}/token")
            api_owner.post(f"/api/sessions/{sid}/share-token")
            assert _close_code(ingest) == 4401
            assert _close_code(cues) == 4401
        assert api_owner.get(f"/api/sessions/{sid}")["state"] == "running"
    finally:
        api_owner.post(f"/api/sessions/{sid}/stop")
