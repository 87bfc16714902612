"""Session reports: ``GET /api/sessions/{id}/report.html|.pdf|.csv.zip|.tcx``.

The owner clinician only (another clinician's session is a 404, as every session route
answers); each download is written to the audit log. A live or never started session has
no report yet (409). The HTML report carries its own plotly.js and figure data inline, so
it is served with a Content-Security-Policy that lets it run its inline scripts and
fetch nothing.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import TYPE_CHECKING

from fastapi import APIRouter, HTTPException, Response
from fastapi.concurrency import run_in_threadpool

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath, audit, owned_session

if TYPE_CHECKING:
    from cardiopace.reports import Report

__all__ = ["REPORT_CSP", "router"]

router = APIRouter(prefix="/api/sessions", tags=["reports"])

REPORT_CSP = (
    "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
    "img-src data: blob:; font-src data:; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)
"""The HTML report's policy: its inline scripts and styles run, nothing is fetched."""

_READY = ("finished", "stopped", "interrupted")


def _reports() -> ModuleType:
    # imported at the first report, not at the server's start: plotly's figure classes
    # take about a second to import, which every start (and every restart after a crash)
    # would otherwise pay
    return importlib.import_module("cardiopace.reports")


def _report(db: DbSession, me: CurrentClinician, session_id: int, fmt: str) -> Report:
    row = owned_session(db, me, session_id)
    if row.state not in _READY:
        raise HTTPException(
            409, f"session {session_id} is {row.state}: a report is made once it has ended"
        )
    rep = _reports()
    try:
        report: Report = rep.build_report(db, session_id)
    except rep.ReportError as exc:
        raise HTTPException(409, str(exc)) from exc
    audit(db, me, "session.report", "session", session_id, {"format": fmt})
    db.commit()
    return report


def _disposition(session_id: int, ext: str, inline: bool) -> dict[str, str]:
    kind = "inline" if inline else "attachment"
    return {"Content-Disposition": f'{kind}; filename="cardiopace-session-{session_id}.{ext}"'}


@router.get("/{session_id}/report.html", response_class=Response)
def get_report_html(session_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """The self-contained HTML report (figures, metrics, timeline, protocol)."""
    html = _reports().report_html(_report(db, me, session_id, "html"))
    headers = {**_disposition(session_id, "html", True), "Content-Security-Policy": REPORT_CSP}
    return Response(html, media_type="text/html; charset=utf-8", headers=headers)


@router.get("/{session_id}/report.pdf", response_class=Response)
async def get_report_pdf(session_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """The report on A4 pages (rendered by the system chromium); 503 without one."""
    report = _report(db, me, session_id, "pdf")
    rep = _reports()
    try:
        # Playwright's sync API must not run on the event loop's thread
        pdf = await run_in_threadpool(rep.report_pdf, report)
    except rep.ReportError as exc:
        raise HTTPException(503, f"cannot render the PDF here: {exc}") from exc
    return Response(
        pdf, media_type="application/pdf", headers=_disposition(session_id, "pdf", True)
    )


@router.get("/{session_id}/report.csv.zip", response_class=Response)
def get_report_csv(session_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """A zip of the 10-s control log and of each raw stream, with a README.txt."""
    _report(db, me, session_id, "csv")
    data = _reports().session_csv_zip(db, session_id)
    return Response(
        data, media_type="application/zip", headers=_disposition(session_id, "csv.zip", False)
    )


@router.get("/{session_id}/report.tcx", response_class=Response)
def get_report_tcx(session_id: IdPath, db: DbSession, me: CurrentClinician) -> Response:
    """Training Center XML v2: HR and cadence per second, for training apps."""
    report = _report(db, me, session_id, "tcx")
    rep = _reports()
    try:
        data = rep.report_tcx(report)
    except rep.ReportError as exc:
        raise HTTPException(409, str(exc)) from exc
    return Response(
        data,
        media_type="application/vnd.garmin.tcx+xml",
        headers=_disposition(session_id, "tcx", False),
    )
