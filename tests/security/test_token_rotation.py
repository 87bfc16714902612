"""A replaced share or device token stops the sockets already open with it.

The WebSockets check their token at the handshake only. Before api/revocation.py, rotating a
session's share token or a device's ingest token refused new handshakes, but a socket opened
with the old token stayed open: an old ingest socket went on feeding the session and an old
cue screen could still stop it. Now the rotation announces the old token's hash on the bus,
and every socket opened with it closes with 4401 and acts on nothing it sends afterwards.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from cardiopace.api.revocation import TokenWatch, announce_revoked, share_token_topic
from cardiopace.runtime.bus import Bus
from tests.security.conftest import FAST_PHASES, Account, hang_up
from tests.support.waiting import wait_until

_HR = '{"type": "samples", "hr": [[%s, 72]]}'


def _closed_code(ws: Any) -> int:
    """Read until the server closes; its close code (cues may come first)."""
    with pytest.raises(WebSocketDisconnect) as info:
        for _ in range(1000):
            message = ws.receive_json()
            assert message.get("type") != "accepted", message
    return int(info.value.code)


@pytest.fixture
def live(client: TestClient, clinician_a: Account, subject_a: int) -> Iterator[dict[str, Any]]:
    """A running session fed by a registered websocket device."""
    headers = clinician_a.headers
    device = client.post(
        "/api/devices",
        json={"kind": "websocket", "name": "phone", "config": {}},
        headers=headers,
    ).json()
    created = client.post(
        "/api/sessions",
        json={
            "subject_id": subject_a,
            "exercise": "cycling",
            "protocol": "custom",
            "phases": FAST_PHASES,
            "controller": "pi",
            "device_id": device["id"],
        },
        headers=headers,
    )
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    started = client.post(f"/api/sessions/{sid}/start", headers=headers)
    assert started.status_code == 200, started.text
    manager = client.app.state.manager  # type: ignore[attr-defined]
    yield {
        "sid": sid,
        "device_id": device["id"],
        "device_token": device["token"],
        "share_token": created.json()["share_token"],
        "runner": manager.get(sid),
    }
    client.post(f"/api/sessions/{sid}/stop", headers=headers)
    wait_until(lambda: manager.get(sid) is None, 20.0, "the stopped session to leave the manager")


def test_rotating_the_tokens_closes_the_old_sockets(
    client: TestClient, clinician_a: Account, live: dict[str, Any]
) -> None:
    sid, runner, headers = live["sid"], live["runner"], clinician_a.headers
    with (
        client.websocket_connect(f"/ws/ingest?token={live['device_token']}") as ingest,
        client.websocket_connect(f"/ws/cues?token={live['share_token']}") as cues,
    ):
        assert cues.receive_json()["type"] == "hello"
        ingest.send_text(_HR % "1.0")
        assert ingest.receive_json()["type"] == "accepted"  # works before the rotation
        wait_until(lambda: runner.received["hr"] == 1, 20.0, "the first HR sample at the runner")

        rotated = client.post(f"/api/devices/{live['device_id']}/token", headers=headers)
        assert rotated.status_code == 200, rotated.text
        shared = client.post(f"/api/sessions/{sid}/share-token", headers=headers)
        assert shared.status_code == 200, shared.text

        # sent after the rotation, on the old sockets: neither is acted on
        ingest.send_text(_HR % "2.0")
        cues.send_text(json.dumps({"type": "stop"}))
        assert _closed_code(ingest) == 4401
        assert _closed_code(cues) == 4401

    time.sleep(0.3)  # time for a wrongly taken sample or stop to show
    assert runner.received["hr"] == 1
    state = client.get(f"/api/sessions/{sid}", headers=headers).json()["state"]
    assert state == "running"
    # the new tokens work, and are not closed by the old tokens' announcements
    with client.websocket_connect(f"/ws/ingest?token={rotated.json()['token']}") as ingest:
        ingest.send_text(_HR % "3.0")
        assert ingest.receive_json()["type"] == "accepted"
    wait_until(lambda: runner.received["hr"] == 2, 20.0, "the new token's HR sample at the runner")
    with client.websocket_connect(f"/ws/cues?token={shared.json()['share_token']}") as cues:
        assert cues.receive_json()["type"] == "hello"
        hang_up(cues)


def test_deleting_the_device_closes_its_ingest_socket(
    client: TestClient, clinician_a: Account, live: dict[str, Any]
) -> None:
    runner = live["runner"]
    with client.websocket_connect(f"/ws/ingest?token={live['device_token']}") as ingest:
        ingest.send_text(_HR % "1.0")
        assert ingest.receive_json()["type"] == "accepted"
        gone = client.delete(f"/api/devices/{live['device_id']}", headers=clinician_a.headers)
        assert gone.status_code == 204, gone.text
        ingest.send_text(_HR % "2.0")
        assert _closed_code(ingest) == 4401
    time.sleep(0.2)
    assert runner.received["hr"] == 1


def test_a_watch_closes_only_on_its_own_hash_and_rechecks_the_database() -> None:
    async def scenario() -> None:
        bus = Bus()
        topic = share_token_topic(7)
        mine = TokenWatch(bus, topic, "a" * 64)
        announce_revoked(bus, topic, "b" * 64)  # another token's announcement
        assert not mine.revoked
        announce_revoked(bus, topic, "a" * 64)
        assert mine.revoked
        await asyncio.wait_for(mine.wait(), 1.0)
        mine.close()

        # an announcement lost (Redis down): the database re-check closes it
        valid = True

        async def still_valid() -> bool:
            return valid

        lost = TokenWatch(bus, topic, "c" * 64, still_valid=still_valid, recheck_s=0.05)
        waiter = asyncio.ensure_future(lost.wait())
        await asyncio.sleep(0.2)
        assert not waiter.done()
        valid = False
        await asyncio.wait_for(waiter, 1.0)
        assert lost.revoked
        lost.close()

    asyncio.run(scenario())
