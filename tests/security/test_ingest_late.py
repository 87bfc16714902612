"""Records a phone buffered across a lost connection are stored, not dropped.

Found by an exploratory review: direct HR records sent after a gap were answered
``accepted``, then dropped by the pipeline as out of order (their seconds' 1-Hz HR had gone
out already) and never stored, with an alarm about backward time stamps.
"""

from __future__ import annotations

import time
from typing import Any

import sqlalchemy as sa
from fastapi.testclient import TestClient

from tests.security.conftest import Account
from tests.security.test_token_rotation import live  # noqa: F401 (the fixture)
from tests.support.waiting import wait_until

_HR = '{"type": "samples", "hr": [%s]}'


def test_hr_sent_late_after_a_gap_is_stored(
    client: TestClient,
    clinician_a: Account,
    live: dict[str, Any],  # noqa: F811
) -> None:
    runner = live["runner"]
    with client.websocket_connect(f"/ws/ingest?token={live['device_token']}") as ingest:
        ingest.send_text(_HR % "[100.0, 70]")
        assert ingest.receive_json() == {
            "type": "accepted",
            "accepted": 1,
            "duplicates": 0,
            "refused": 0,
        }
        time.sleep(5.0)  # the seconds after it go out as missing meanwhile
        ingest.send_text(_HR % ", ".join(f"[{100.0 + k}, {70 + k}]" for k in (1, 2, 3)))
        assert ingest.receive_json()["accepted"] == 3
    wait_until(lambda: runner.acknowledged["hr"] == 4, 30.0, "the four HR records stored")
    assert runner.rejected == {}
    assert runner.snapshot()["late_hr"] >= 1
    factory = client.app.state.sessionmaker  # type: ignore[attr-defined]
    with factory() as db:
        stored = db.scalars(
            sa.text("SELECT bpm FROM hr_samples WHERE session_id = :s ORDER BY t"),
            {"s": live["sid"]},
        ).all()
    assert stored == [70.0, 71.0, 72.0, 73.0]
