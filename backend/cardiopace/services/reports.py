"""Session reports: who may download one, when, and the audit of each download.

The report itself is built in a worker process (:mod:`cardiopace.api.report_pool`), off the
store session of the request; :func:`download_report` reads and writes the store on a
worker thread, so that none of it runs on the event loop.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from anyio import to_thread
from sqlalchemy.orm import Session

from cardiopace.services.access import owned_session
from cardiopace.services.audit import audit
from cardiopace.services.errors import Conflict
from cardiopace.store.models import Clinician

__all__ = ["READY_STATES", "download_report"]

READY_STATES = ("finished", "stopped", "interrupted")
"""The states of a session that has a report: it has ended."""


def _check_ready(db: Session, me: Clinician, session_id: int) -> None:
    """The clinician's session has ended; Conflict while it is live or never started."""
    row = owned_session(db, me, session_id)
    if row.state not in READY_STATES:
        raise Conflict(f"session {session_id} is {row.state}: a report is made once it has ended")


def _record(db: Session, me: Clinician, session_id: int, fmt: str) -> None:
    """Audit the download (``session.report`` with its format)."""
    audit(db, me, "session.report", "session", session_id, {"format": fmt})
    db.commit()


async def download_report(
    db: Session,
    me: Clinician,
    session_id: int,
    fmt: str,
    build: Callable[[int], Awaitable[bytes]],
) -> bytes:
    """The report of one of the clinician's ended sessions, audited once it is built.

    Parameters
    ----------
    build : callable
        ``await build(session_id)`` builds the report in format ``fmt``; it raises a
        domain error when it cannot (every worker busy, no PDF renderer).
    """
    await to_thread.run_sync(_check_ready, db, me, session_id)
    data = await build(session_id)
    await to_thread.run_sync(_record, db, me, session_id, fmt)
    return data
