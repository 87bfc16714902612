"""The audit log (#8): each read and export is recorded with its actor and object, and no
route can change the log (the run of test_schemathesis.py also checks that no row of it
was deleted or changed by ~1000 generated requests)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from cardiopace.store.models import AuditLogEntry
from tests.api.conftest import audit_rows
from tests.security.conftest import Account, World, audit_snapshot, make_world

pytestmark = pytest.mark.slow

CHROMIUM = os.environ.get("CARDIOPACE_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"

# (url under /api/, the audit action, the object type, the id it names, detail expected)
READS: list[tuple[str, str, str, str, dict[str, Any] | None]] = [
    ("/api/subjects/{subject_id}", "subject.read", "subject", "subject_id", None),
    ("/api/subjects/{subject_id}/sessions", "subject.sessions.list", "subject", "subject_id", None),
    ("/api/sessions/{session_id}", "session.read", "session", "session_id", None),
    (
        "/api/sessions/{session_id}/log?offset=1&limit=2",
        "session.log.read",
        "session",
        "session_id",
        {"offset": 1, "limit": 2},
    ),
    (
        "/api/sessions/{session_id}/report.html",
        "session.report",
        "session",
        "session_id",
        {"format": "html"},
    ),
    (
        "/api/sessions/{session_id}/report.csv.zip",
        "session.report",
        "session",
        "session_id",
        {"format": "csv"},
    ),
    (
        "/api/sessions/{session_id}/report.tcx",
        "session.report",
        "session",
        "session_id",
        {"format": "tcx"},
    ),
]


def _new_rows(db: Session, since: int) -> list[AuditLogEntry]:
    return [r for r in audit_rows(db) if r.id > since]


def _last_id(db: Session) -> int:
    rows = audit_rows(db)
    return rows[-1].id if rows else 0


@pytest.fixture
def world(client: TestClient, clinician_a: Account, app: FastAPI) -> World:
    return make_world(client, clinician_a.headers, app.state.sessionmaker)


def _check_read(
    client: TestClient,
    db: Session,
    account: Account,
    world: World,
    read: tuple[str, str, str, str, dict[str, Any] | None],
) -> None:
    url, action, object_type, key, detail = read
    object_id = world.path_ids()[key]
    since = _last_id(db)
    response = client.get(url.format(**world.path_ids()), headers=account.headers)
    assert response.status_code == 200, (url, response.text[:200])
    rows = _new_rows(db, since)
    assert [(r.who, r.clinician_id, r.action, r.object_type, r.object_id) for r in rows] == [
        (account.who, account.id, action, object_type, str(object_id))
    ], url
    if detail is not None:
        assert rows[0].detail is not None and detail.items() <= rows[0].detail.items(), url


def test_each_read_and_export_is_audited_with_actor_and_object(
    client: TestClient, db: Session, clinician_a: Account, world: World
) -> None:
    for read in READS:
        _check_read(client, db, clinician_a, world, read)


def test_the_pdf_export_is_audited(
    client: TestClient, db: Session, clinician_a: Account, world: World
) -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM}: the PDF report cannot be made here")
    read = (
        "/api/sessions/{session_id}/report.pdf",
        "session.report",
        "session",
        "session_id",
        {"format": "pdf"},
    )
    _check_read(client, db, clinician_a, world, read)


@pytest.mark.parametrize(
    "read",
    [
        (
            "/api/sessions/{session_id}/vo2-measurements",
            "session.vo2.read",
            "session",
            "session_id",
            None,
        ),
        ("/api/subjects/{subject_id}/models", "subject.models.read", "subject", "subject_id", None),
    ],
    ids=["vo2-measurements", "personal-models"],
)
def test_health_data_reads_are_audited(
    client: TestClient,
    db: Session,
    clinician_a: Account,
    world: World,
    read: tuple[str, str, str, str, dict[str, Any] | None],
) -> None:
    # these two were found unaudited by this campaign (the VO2 measured on a subject and the
    # subject's personal models are health data too)
    url, action, object_type, key, _ = read
    since = _last_id(db)
    response = client.get(url.format(**world.path_ids()), headers=clinician_a.headers)
    assert response.status_code == 200, response.text
    rows = _new_rows(db, since)
    assert [(r.who, r.action, r.object_type, r.object_id) for r in rows] == [
        (clinician_a.who, action, object_type, str(world.path_ids()[key]))
    ]


PLAUSIBLE_AUDIT_PATHS = [
    "/api/audit",
    "/api/audit/1",
    "/api/audit-log",
    "/api/audit-log/1",
    "/api/audit_log",
    "/api/audit_log/1",
    "/api/audit/entries/1",
    "/api/admin/audit",
    "/api/sessions/{session_id}/audit",
    "/api/subjects/{subject_id}/audit",
    "/audit",
]


def test_no_route_can_change_the_audit_log(
    client: TestClient, app: FastAPI, clinician_a: Account, world: World
) -> None:
    audit_routes = [
        (ctx.path or "", sorted(getattr(ctx.original_route, "methods", None) or {"WEBSOCKET"}))
        for ctx in iter_route_contexts(app.routes)
        if "audit" in (ctx.path or "").lower()
    ]
    for path, methods in audit_routes:
        assert set(methods) <= {"GET", "HEAD"}, f"{path} can {methods} the audit log"
    before = audit_snapshot(app.state.sessionmaker)
    for path, _ in audit_routes:  # a GET on the log, if one is ever added, only reads it
        response = client.get(path.format(**world.path_ids()), headers=clinician_a.headers)
        assert response.status_code < 500, path
    for template in PLAUSIBLE_AUDIT_PATHS:
        url = template.format(**world.path_ids())
        for method in ("POST", "PUT", "PATCH", "DELETE"):
            response = client.request(
                method, url, json={"action": "forged", "who": "nobody"}, headers=clinician_a.headers
            )
            assert response.status_code in (404, 405), (method, url, response.status_code)
    after = audit_snapshot(app.state.sessionmaker)
    assert {k: after.get(k) for k in before} == before  # no row deleted or changed
    assert not any(row[2] == "forged" for row in after.values())
