"""Exercise sessions once created: read them, steer them, note on them, attach VO2.

Every function reaches only the clinician's own sessions (another clinician's is
:class:`~cardiopace.services.errors.NotFound`, as a missing one) and audits what it read or
did. A live session is run by the :class:`~cardiopace.runtime.manager.SessionManager`,
whose refusals (:class:`~cardiopace.runtime.manager.SessionError`) become domain errors.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import sqlalchemy as sa
from sqlalchemy.orm import Session

from cardiopace.api.publish import publish_from_route
from cardiopace.api.revocation import announce_revoked, share_token_topic
from cardiopace.api.security import new_share_token
from cardiopace.runtime.bus import Bus, live_topic, marker_message
from cardiopace.runtime.manager import SessionError, SessionManager
from cardiopace.runtime.measurements import (
    GasImportError,
    attach_gas_analyser,
    measured_vo2_grid,
    vo2_comparison,
)
from cardiopace.services.access import owned_session
from cardiopace.services.audit import actor_name, audit
from cardiopace.services.errors import Conflict, DomainError, Invalid, NotFound
from cardiopace.store import models as m

__all__ = [
    "LOG_COLUMNS",
    "Action",
    "LogPage",
    "Vo2Grid",
    "ack_alarm",
    "act",
    "add_marker",
    "alarms_of",
    "import_vo2",
    "list_sessions",
    "markers_of",
    "read_log",
    "read_session",
    "read_vo2",
    "renew_share_token",
]

_log = logging.getLogger(__name__)

LOG_COLUMNS = (
    "tick",
    "t",
    "phase",
    "hr",
    "d_hr",
    "hr_target",
    "er_target",
    "er_est",
    "resp_rate",
    "cue",
    "delivered",
    "sent",
    "reason",
    "a1",
    "a2",
    "b1",
    "b2",
    "p11",
    "p22",
    "p33",
    "p44",
    "controller_num",
    "controller_den",
    "gamma",
    "vo2_est",
    "vo2_target",
    "prbs_bit",
)
"""The control log's columns a page of the log (and the live socket's backfill) carries."""

MAX_SESSIONS_LISTED = 500
"""Most sessions :func:`list_sessions` returns."""

Action = Literal["start", "resume", "stop", "loop-on", "loop-off"]
"""What a clinician can tell a session to do."""

_SESSION_ERRORS: dict[str, type[DomainError]] = {
    "not_found": NotFound,
    "conflict": Conflict,
    "invalid": Invalid,
}


@dataclass(frozen=True)
class LogPage:
    """One page of the control log: rows as dicts (non-finite numbers as None)."""

    items: list[dict[str, Any]]
    total: int
    offset: int
    limit: int


@dataclass(frozen=True)
class Vo2Grid:
    """The attached VO2 on the session's 10-s ticks (None where no breath), and its
    comparison with the logged VO2_est."""

    t: list[float]
    vo2: list[float | None]
    comparison: Any


def list_sessions(db: Session, me: m.Clinician) -> Sequence[m.ExerciseSession]:
    """The clinician's sessions, newest first (:data:`MAX_SESSIONS_LISTED` at most)."""
    rows = db.scalars(
        sa.select(m.ExerciseSession)
        .where(m.ExerciseSession.owner_id == me.id)
        .order_by(m.ExerciseSession.id.desc())
        .limit(MAX_SESSIONS_LISTED)
    ).all()
    audit(db, me, "session.list", "session", None, {"count": len(rows)})
    db.commit()
    return rows


def read_session(db: Session, me: m.Clinician, session_id: int) -> m.ExerciseSession:
    """One of the clinician's sessions."""
    row = owned_session(db, me, session_id)
    audit(db, me, "session.read", "session", session_id)
    db.commit()
    return row


def alarms_of(db: Session, session_id: int) -> Sequence[m.Alarm]:
    """The session's alarms, in the order they were raised."""
    return db.scalars(
        sa.select(m.Alarm).where(m.Alarm.session_id == session_id).order_by(m.Alarm.id)
    ).all()


def markers_of(db: Session, session_id: int) -> Sequence[m.Marker]:
    """The notes on the session's timeline, in time order."""
    return db.scalars(m.Marker.timeline(session_id)).all()


def _finite(row: Sequence[Any]) -> dict[str, Any]:
    """A log row as a dict, a non-finite float as None (JSON has no NaN)."""
    item = dict(zip(LOG_COLUMNS, row, strict=True))
    for k, v in item.items():
        if isinstance(v, float) and not math.isfinite(v):
            item[k] = None
    return item


def read_log(db: Session, me: m.Clinician, session_id: int, offset: int, limit: int) -> LogPage:
    """The 10-s control log, in tick order, one page."""
    owned_session(db, me, session_id)
    cols = [getattr(m.ControlLogEntry, c) for c in LOG_COLUMNS]
    where = m.ControlLogEntry.session_id == session_id
    total = db.scalar(sa.select(sa.func.count()).select_from(m.ControlLogEntry).where(where))
    rows = db.execute(
        sa.select(*cols).where(where).order_by(m.ControlLogEntry.tick).offset(offset).limit(limit)
    ).all()
    items = [_finite(r) for r in rows]
    audit(db, me, "session.log.read", "session", session_id, {"offset": offset, "limit": limit})
    db.commit()
    return LogPage(items=items, total=int(total or 0), offset=offset, limit=limit)


async def _tell(manager: SessionManager, session_id: int, action: Action, who: str) -> None:
    """Have the manager carry ``action`` out; its refusal as a domain error."""
    try:
        if action == "start":
            await manager.start(session_id)
        elif action == "resume":
            await manager.start(session_id, resume=True)
        elif action == "stop":
            await manager.stop(session_id, who)
        else:
            await manager.loop(session_id, action == "loop-on", who)
    except SessionError as exc:
        raise _SESSION_ERRORS.get(exc.code, DomainError)(str(exc)) from exc


async def act(
    db: Session, me: m.Clinician, manager: SessionManager, session_id: int, action: Action
) -> m.ExerciseSession:
    """Start, resume, stop, or turn the loop on or off; the session as it is then.

    Raises
    ------
    NotFound, Conflict, Invalid
        Not the clinician's session, or not in a state that allows ``action``.
    """
    owned_session(db, me, session_id)
    await _tell(manager, session_id, action, actor_name(me))
    audit(db, me, f"session.{action}", "session", session_id)
    db.commit()
    db.expire_all()
    row = db.get(m.ExerciseSession, session_id)
    if row is None:  # pragma: no cover - deleted meanwhile
        raise NotFound.of("session")
    return row


def add_marker(
    db: Session, me: m.Clinician, manager: SessionManager, session_id: int, note: str
) -> m.Marker:
    """Put a note on the session's timeline (at the session's time when it runs, else 0),
    and announce it to every page open on the session."""
    owned_session(db, me, session_id)
    view = manager.live_view(session_id)
    t = view.now if view is not None else 0.0
    marker = m.Marker(session_id=session_id, t=t, note=note, author=actor_name(me))
    db.add(marker)
    db.flush()
    audit(db, me, "session.marker", "session", session_id, {"marker_id": marker.id})
    db.commit()
    # every page open on the session adds it (this clinician's other tabs, or the
    # process's that runs the session, through the bus). It is stored: a page that
    # misses the message has it from its next backfill, and the answer is not an error
    try:
        publish_from_route(
            manager.bus,
            live_topic(session_id),
            marker_message(marker.id, t, marker.note, marker.author),
        )
    except Exception:
        _log.exception("session %s: marker %s stored but not announced", session_id, marker.id)
    return marker


def ack_alarm(db: Session, me: m.Clinician, session_id: int, alarm_id: int) -> m.Alarm:
    """Acknowledge one of the session's alarms (the first acknowledgement is kept)."""
    owned_session(db, me, session_id)
    alarm = db.get(m.Alarm, alarm_id)
    if alarm is None or alarm.session_id != session_id:
        raise NotFound.of("alarm")
    if alarm.acknowledged_at is None:
        alarm.acknowledged_by = me.id
        alarm.acknowledged_at = dt.datetime.now(dt.UTC)
    audit(db, me, "alarm.ack", "alarm", alarm_id, {"session_id": session_id})
    db.commit()
    return alarm


def renew_share_token(db: Session, me: m.Clinician, bus: Bus | None, session_id: int) -> str:
    """A new share token for the subject screen; screens open with the old one close."""
    row = owned_session(db, me, session_id)
    old_hash = row.share_token_hash
    token, token_hash = new_share_token()
    row.share_token_hash = token_hash
    audit(db, me, "session.share_token", "session", session_id)
    db.commit()
    announce_revoked(bus, share_token_topic(session_id), old_hash)
    return token


def import_vo2(
    db: Session, me: m.Clinician, session_id: int, raw: bytes, t_offset_s: float
) -> dict[str, Any]:
    """Attach a gas analyser's breath-by-breath export (replacing an earlier one); the
    comparison of its 10-s averages with the logged VO2_est.

    Raises
    ------
    Invalid
        The file is not UTF-8, or does not parse (the message names the line).
    """
    row = owned_session(db, me, session_id)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise Invalid(f"the file is not UTF-8 text ({exc})") from exc
    try:
        summary = attach_gas_analyser(db, row, text, t_offset_s=t_offset_s)
    except GasImportError as exc:
        db.rollback()
        raise Invalid(str(exc)) from exc
    detail = {"breaths": summary["breaths"], "t_offset_s": t_offset_s}
    audit(db, me, "session.vo2.import", "session", session_id, detail)
    db.commit()
    return summary


def read_vo2(db: Session, me: m.Clinician, session_id: int) -> Vo2Grid:
    """The attached VO2 on the session's 10-s ticks and its comparison with VO2_est."""
    owned_session(db, me, session_id)
    t, vo2 = measured_vo2_grid(db, session_id)
    out = Vo2Grid(
        t=[float(x) for x in t],
        vo2=[float(x) if math.isfinite(x) else None for x in vo2],
        comparison=vo2_comparison(db, session_id),
    )
    audit(db, me, "session.vo2.read", "session", session_id)
    db.commit()
    return out
