"""Session reports: ``GET /api/sessions/{id}/report.html|.pdf|.csv.zip|.tcx``.

The owner clinician only (another clinician's session is a 404, as every session route
answers); each download is written to the audit log. A live or never started session has
no report yet (409). The HTML report carries its own plotly.js and figure data inline, so
it is served with a Content-Security-Policy that lets it run its inline scripts and
fetch nothing. Reports are built in worker processes, a few at a time
(:mod:`cardiopace.api.report_pool`): a request beyond those is a 503 with ``Retry-After``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from cardiopace.api.deps import CurrentClinician, DbSession, IdPath
from cardiopace.api.openapi import conflict, error
from cardiopace.api.report_pool import Format, ReportBusy, ReportFailed, ReportPool
from cardiopace.services.errors import Conflict, Unavailable
from cardiopace.services.reports import download_report

__all__ = ["REPORT_CSP", "router"]

router = APIRouter(prefix="/api/sessions", tags=["reports"])

REPORT_CSP = (
    "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
    "img-src data: blob:; font-src data:; base-uri 'none'; form-action 'none'; "
    "frame-ancestors 'none'"
)
"""The HTML report's policy: its inline scripts and styles run, nothing is fetched."""


def _pool(request: Request) -> ReportPool:
    # made at the first report, so that a start (or a restart after a crash) spawns no
    # worker; the service's shut-down closes it
    pool: ReportPool | None = getattr(request.app.state, "report_pool", None)
    if pool is None:
        settings = request.app.state.settings
        pool = ReportPool(
            settings.database_url, workers=settings.report_workers, queue=settings.report_queue
        )
        request.app.state.report_pool = pool
    return pool


async def _build(
    request: Request, db: DbSession, me: CurrentClinician, session_id: int, fmt: Format
) -> bytes:
    """The report, built in the pool's worker process once the service has authorised it
    (the owner, an ended session); the pool's refusals as domain errors."""

    async def build(sid: int) -> bytes:
        try:
            return await _pool(request).build(sid, fmt)
        except ReportBusy as exc:
            raise Unavailable(str(exc), retry_after=5) from exc
        except ReportFailed as exc:
            if fmt == "pdf":
                raise Unavailable(f"cannot render the PDF here: {exc}") from exc
            raise Conflict(str(exc)) from exc

    return await download_report(db, me, session_id, fmt, build)


def _disposition(session_id: int, ext: str, inline: bool) -> dict[str, str]:
    kind = "inline" if inline else "attachment"
    return {"Content-Disposition": f'{kind}; filename="cardiopace-session-{session_id}.{ext}"'}


_RESPONSES: dict[int | str, dict[str, Any]] = {
    **conflict("The session has not ended: a report is made once it has"),
    503: error(
        "Every report worker is busy (Retry-After), no PDF renderer, or the database is busy",
        retry_after=True,
    ),
}


@router.get("/{session_id}/report.html", response_class=Response, responses=_RESPONSES)
async def get_report_html(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """The self-contained HTML report (figures, metrics, timeline, protocol)."""
    html = await _build(request, db, me, session_id, "html")
    headers = {**_disposition(session_id, "html", True), "Content-Security-Policy": REPORT_CSP}
    return Response(html, media_type="text/html; charset=utf-8", headers=headers)


@router.get("/{session_id}/report.pdf", response_class=Response, responses=_RESPONSES)
async def get_report_pdf(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """The report on A4 pages (rendered by the system chromium); 503 without one."""
    pdf = await _build(request, db, me, session_id, "pdf")
    return Response(
        pdf, media_type="application/pdf", headers=_disposition(session_id, "pdf", True)
    )


@router.get("/{session_id}/report.csv.zip", response_class=Response, responses=_RESPONSES)
async def get_report_csv(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """A zip of the 10-s control log and of each raw stream, with a README.txt."""
    data = await _build(request, db, me, session_id, "csv")
    return Response(
        data, media_type="application/zip", headers=_disposition(session_id, "csv.zip", False)
    )


@router.get("/{session_id}/report.tcx", response_class=Response, responses=_RESPONSES)
async def get_report_tcx(
    session_id: IdPath, request: Request, db: DbSession, me: CurrentClinician
) -> Response:
    """Training Center XML v2: HR and cadence per second, for training apps."""
    data = await _build(request, db, me, session_id, "tcx")
    return Response(
        data,
        media_type="application/vnd.garmin.tcx+xml",
        headers=_disposition(session_id, "tcx", False),
    )
