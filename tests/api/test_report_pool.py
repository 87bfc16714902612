"""Reports are built by a bounded pool of worker processes (api/report_pool.py)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import sys
import time
from typing import Any

import psutil
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.api.report_pool import ReportBusy, ReportPool
from tests.api.conftest import Account, audit_rows


def _ended_session(client: TestClient, account: Account, subject_id: int, db: Session) -> int:
    body: dict[str, Any] = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "device": {"kind": "simulated", "subject": "S1"},
    }
    r = client.post("/api/sessions", json=body, headers=account.headers)
    assert r.status_code == 201, r.text
    sid = int(r.json()["id"])
    db.execute(sa.text("UPDATE sessions SET state = 'stopped' WHERE id = :id"), {"id": sid})
    db.commit()
    return sid


def test_a_report_beyond_the_queue_is_503_with_retry_after_and_not_audited(
    client: TestClient, clinician_a: Account, subject_a: int, db: Session
) -> None:
    sid = _ended_session(client, clinician_a, subject_a, db)
    pool = ReportPool(str(client.app.state.settings.database_url), workers=1, queue=0)  # type: ignore[attr-defined]
    client.app.state.report_pool = pool  # type: ignore[attr-defined]
    pool.in_hand = pool.capacity  # every worker busy, nothing may wait
    for ext in ("html", "pdf", "csv.zip", "tcx"):
        r = client.get(f"/api/sessions/{sid}/report.{ext}", headers=clinician_a.headers)
        assert r.status_code == 503, (ext, r.text)
        assert r.headers["retry-after"] == "5"
    assert audit_rows(db, "session.report") == []
    pool.in_hand = 0
    r = client.get(f"/api/sessions/{sid}/report.tcx", headers=clinician_a.headers)
    assert r.status_code in (200, 409), r.text  # built (or no data to build from), not busy
    pool.close()


def test_the_report_is_built_in_another_process(tmp_path: Any) -> None:
    # the worker answers with its own pid: not the server's
    pool = ReportPool(f"sqlite:///{tmp_path / 'x.db'}", workers=1, queue=0)
    try:
        future = pool._pool().submit(os.getpid)
        assert future.result(timeout=120) != os.getpid()
    finally:
        pool.close()


def test_a_full_pool_refuses_at_once() -> None:
    pool = ReportPool("sqlite:///unused.db", workers=2, queue=1)
    pool.in_hand = 3
    with pytest.raises(ReportBusy, match="3 reports are being made"):
        asyncio.run(pool.build(1, "html"))
    assert pool.in_hand == 3 and pool._executor is None  # nothing was started


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [({"workers": 0}, "workers"), ({"workers": 9}, "workers"), ({"queue": -1}, "queue")],
)
def test_pool_sizes_are_checked(kwargs: dict[str, int], word: str) -> None:
    with pytest.raises(ValueError, match=word):
        ReportPool("sqlite:///unused.db", **kwargs)


def test_a_worker_ends_when_its_server_is_killed(tmp_path: Any) -> None:
    # a report worker of a server stopped by kill -9 lingered as an orphan
    script = (
        "import os, sys, time\n"
        "from cardiopace.api.report_pool import ReportPool\n"
        f"pool = ReportPool('sqlite:///{tmp_path / 'x.db'}', workers=1, queue=0)\n"
        "print(pool._pool().submit(os.getpid).result(timeout=120), flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        assert psutil.pid_exists(worker)
    finally:
        proc.kill()
        proc.wait(10)
    deadline = time.monotonic() + 10
    while psutil.pid_exists(worker) and time.monotonic() < deadline:
        with contextlib.suppress(psutil.Error):
            if psutil.Process(worker).status() == psutil.STATUS_ZOMBIE:
                break
        time.sleep(0.2)
    alive = psutil.pid_exists(worker) and psutil.Process(worker).status() != psutil.STATUS_ZOMBIE
    assert not alive
