"""End to end, the exports where a clinician gets them: ``cardiopace serve`` as a
subprocess runs a short simulated session (time_scale 60), then each format is downloaded
from ``GET /api/sessions/{id}/report.html|.pdf|.csv.zip|.tcx`` and written by
``cardiopace report``; another clinician gets 404; every download is in the audit log.

The content of each format is checked in depth by ``tests/reports``; here: the responses'
types and headers, that each holds this session (its subject, its row counts), and that
the CLI writes the same CSV rows as the route.
"""

from __future__ import annotations

import csv
import io
import sqlite3
import subprocess
import sys
import time
import zipfile

import httpx2
import pytest

from tests.e2e.conftest import Server, create_clinician, login

pytestmark = pytest.mark.slow

SUBJECT = "Report Subject"


def test_reports_download_owner_only_and_cli(server: Server) -> None:
    api = login(server)
    subject = api.post(
        "/api/subjects",
        {"name": SUBJECT, "age": 50, "sex": "female", "mass_kg": 62.0, "height_cm": 165.0},
        expect=201,
    )
    created = api.post(
        "/api/sessions",
        {
            "subject_id": subject["id"],
            "exercise": "cycling",
            "protocol": "custom",
            "phases": [
                {"name": "rest", "duration_s": 60, "target_bpm": None},
                {"name": "exercise", "duration_s": 300, "target_bpm": 100},
            ],
            "device": {"kind": "simulated", "subject": "S1", "time_scale": 60},
            "loop_on_at_start": True,
        },
        expect=201,
    )
    sid = created["id"]
    # no report before the session has ended
    r = api.client.get(f"/api/sessions/{sid}/report.html")
    assert r.status_code == 409 and "ended" in r.text
    api.post(f"/api/sessions/{sid}/start")
    deadline = time.monotonic() + 60
    # the runner stores "running" a moment after the start returns: "created" until then
    while api.get(f"/api/sessions/{sid}")["state"] in ("created", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.5)
    assert api.get(f"/api/sessions/{sid}")["state"] == "finished"

    html = api.client.get(f"/api/sessions/{sid}/report.html")
    assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
    csp = html.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "connect-src" not in csp  # nothing is fetched
    assert SUBJECT in html.text and "<script src=" not in html.text  # plotly.js is inline

    pdf = api.client.get(f"/api/sessions/{sid}/report.pdf")
    assert pdf.status_code == 200, pdf.text
    assert pdf.headers["content-type"] == "application/pdf" and pdf.content[:5] == b"%PDF-"

    zipped = api.client.get(f"/api/sessions/{sid}/report.csv.zip")
    assert zipped.status_code == 200
    assert "attachment" in zipped.headers["content-disposition"]
    zf = zipfile.ZipFile(io.BytesIO(zipped.content))
    log_rows = list(csv.reader(io.StringIO(zf.read("control_log.csv").decode())))
    with sqlite3.connect(server.db_file) as db:
        (n_log,) = db.execute(
            "SELECT count(*) FROM control_log WHERE session_id = ?", (sid,)
        ).fetchone()
        (n_hr,) = db.execute(
            "SELECT count(*) FROM hr_samples WHERE session_id = ?", (sid,)
        ).fetchone()
    assert len(log_rows) - 1 == n_log == 36

    tcx = api.client.get(f"/api/sessions/{sid}/report.tcx")
    assert tcx.status_code == 200 and b"<Trackpoint>" in tcx.content
    assert 0 < tcx.content.count(b"<Trackpoint>") <= n_hr + 1

    # another clinician: not found, for every format
    create_clinician(server.data_dir, "other@example.org", "another-password-123")
    other = login(server, "other@example.org", "another-password-123")
    for ext in ("html", "pdf", "csv.zip", "tcx"):
        assert other.client.get(f"/api/sessions/{sid}/report.{ext}").status_code == 404
    # no token at all
    r = httpx2.get(f"{server.base}/api/sessions/{sid}/report.html", timeout=10)
    assert r.status_code == 401

    # every download of the owner is in the audit log, with its format
    with sqlite3.connect(server.db_file) as db:
        formats = [
            row[0]
            for row in db.execute(
                "SELECT json_extract(detail, '$.format') FROM audit_log "
                "WHERE action = 'session.report' AND object_id = ? ORDER BY id",
                (str(sid),),
            )
        ]
    assert formats == ["html", "pdf", "csv", "tcx"]

    # the CLI on the same database writes the same CSV rows
    out = server.data_dir / "export.zip"
    cli = [sys.executable, "-m", "cardiopace.cli", "report"]
    where = ["--out", str(out), "--data-dir", str(server.data_dir)]
    proc = subprocess.run(
        [*cli, str(sid), "--format", "csv", *where],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    cli_rows = list(csv.reader(io.StringIO(zipfile.ZipFile(out).read("control_log.csv").decode())))
    assert cli_rows == log_rows
    proc = subprocess.run(
        [*cli, "999", "--format", "html", *where],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "session 999 does not exist" in proc.stderr
